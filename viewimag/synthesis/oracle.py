"""The oracle: the simulator's own render of the true scene at the target viewpoints.

It is the upper bound of what any synthesizer can give, and the reference in every comparison.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from viewimag.envs.cameras import Viewpoint
from viewimag.envs.render import StateRenderer
from viewimag.synthesis.base import Scene, Synthesizer, register


@register("oracle")
class OracleSynthesizer(Synthesizer):
    cache_size = 4  # episodes' models kept loaded
    option_names = ()

    def __init__(self, config, device="cpu"):
        super().__init__(config, device)
        self._renderers: OrderedDict[tuple[str, int, int], StateRenderer] = OrderedDict()

    def _renderer(self, xml: str, height: int, width: int) -> StateRenderer:
        key = (xml, height, width)
        if key in self._renderers:
            self._renderers.move_to_end(key)
        else:
            self._renderers[key] = StateRenderer(xml, height, width)
            if len(self._renderers) > self.cache_size:
                self._renderers.popitem(last=False)[1].close()
        return self._renderers[key]

    def synthesize(self, scene: Scene, targets: list[Viewpoint]) -> torch.Tensor:
        if scene.states is None or scene.model_xml is None:
            raise ValueError("the oracle needs the simulator states and model XML of the scene")
        height, width = scene.images.shape[2:4]
        out = np.stack([self._renderer(xml, height, width).render(state, targets)
                        for state, xml in zip(scene.states, scene.model_xml, strict=True)])
        return torch.from_numpy(out).to(self.device)
