"""The one interface every view synthesizer implements, and the registry that names them.

A third-party synthesizer is one class: subclass :class:`Synthesizer`, implement ``synthesize``,
and name it in the config either by a registered name (``@register("mine")``) or by its import
path (``name="mypackage.module:MyClass"``). Nothing else changes. Its ``synthesis.options`` reach it as
``config.options``; with ``option_names`` declared, any other key is a clear error before it is built.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
import torch

from viewimag.envs.cameras import Viewpoint
from viewimag.errors import UserError


@dataclass
class Scene:
    """What a synthesizer is given of B time steps: the real views and their cameras.

    ``states`` and ``model_xml`` (the simulator's state of each step and its episode's MJCF) are
    there for the oracle; learned synthesizers must not use them. ``proprio`` is the robot's
    proprioception at each step, which the environment gives beside the camera (robosuite's robot0_proprio-state).
    """

    images: torch.Tensor  # (B, V, H, W, 3) uint8
    c2w: torch.Tensor  # (B, V, 4, 4)
    K: torch.Tensor  # (B, V, 3, 3)
    states: np.ndarray | None = None  # (B, S)
    model_xml: list[str] | None = None  # (B,)
    proprio: torch.Tensor | None = None  # (B, P)

    def __post_init__(self) -> None:
        B, V = self.images.shape[:2]
        if self.images.ndim != 5 or self.images.shape[-1] != 3:
            raise ValueError(f"images must be (B, V, H, W, 3), got {tuple(self.images.shape)}")
        if tuple(self.c2w.shape) != (B, V, 4, 4) or tuple(self.K.shape) != (B, V, 3, 3):
            raise ValueError(f"{V} views per step need c2w (B, V, 4, 4) and K (B, V, 3, 3); got "
                             f"{tuple(self.c2w.shape)} and {tuple(self.K.shape)} for images {tuple(self.images.shape)}")


@dataclass
class SynthesisConfig:
    name: str = "nerf"  # a registered name (nerf, oracle) or "package.module:Class"
    checkpoint: str = ""  # the trained model, for learned synthesizers
    options: dict = field(default_factory=dict)  # passed to the synthesizer's constructor


class Synthesizer(ABC):
    """Imagines views at target viewpoints, batched over steps and viewpoints, on CPU or CUDA."""

    option_names: tuple[str, ...] | None = None  # the keys of config.options it reads (None: not checked)

    def __init__(self, config: SynthesisConfig, device: torch.device | str = "cpu"):
        self.config, self.device = config, torch.device(device)

    @abstractmethod
    def synthesize(self, scene: Scene, targets: list[Viewpoint]) -> torch.Tensor:
        """Images (B, N, H, W, 3) uint8 on ``self.device``, one per step and target viewpoint."""

    def check(self, task: str, targets: list[Viewpoint]) -> None:
        """Raise a UserError if this synthesizer cannot imagine ``targets`` in ``task`` (learned ones:
        another task or viewpoints it was not trained on). Called once before a run starts."""
        return None


SYNTHESIZERS: dict[str, type[Synthesizer]] = {}


def register(name: str):
    def add(cls: type[Synthesizer]) -> type[Synthesizer]:
        SYNTHESIZERS[name] = cls
        return cls

    return add


def _builtin() -> None:
    import viewimag.synthesis.nerf  # noqa: F401
    import viewimag.synthesis.oracle  # noqa: F401


def make_synthesizer(config: SynthesisConfig, device: torch.device | str = "cpu") -> Synthesizer:
    _builtin()
    if ":" in config.name:
        module, _, attr = config.name.partition(":")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise UserError(f"synthesizer '{config.name}' cannot be imported: {e}") from None
        if not (isinstance(cls, type) and issubclass(cls, Synthesizer)):
            raise UserError(f"synthesizer '{config.name}' is not a subclass of viewimag.synthesis.Synthesizer")
    elif config.name in SYNTHESIZERS:
        cls = SYNTHESIZERS[config.name]
    else:
        raise UserError(f"unknown synthesizer '{config.name}'; valid: {', '.join(sorted(SYNTHESIZERS))} "
                        "or 'package.module:Class'")
    unknown = sorted(set(config.options) - set(cls.option_names)) if cls.option_names is not None else []
    if unknown:
        raise UserError(f"synthesizer '{config.name}' has no option {', '.join(unknown)}; valid: "
                        f"{', '.join(cls.option_names) or 'none'}")
    return cls(config, device)
