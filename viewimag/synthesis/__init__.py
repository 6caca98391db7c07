"""View synthesizers: given the real view(s) of a step, imagine the scene from other viewpoints."""

from viewimag.synthesis.base import SYNTHESIZERS, Scene, Synthesizer, make_synthesizer, register

__all__ = ["SYNTHESIZERS", "Scene", "Synthesizer", "make_synthesizer", "register"]
