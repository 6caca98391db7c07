"""The ``nerf`` synthesizer: imagines views of the current step with a trained :class:`ViewNeRF`."""

from __future__ import annotations

import warnings

import numpy as np
import torch

from viewimag.device import autocast, resolve_precision
from viewimag.envs.cameras import Viewpoint, free_c2w, intrinsics
from viewimag.errors import UserError
from viewimag.synthesis.base import Scene, Synthesizer, register
from viewimag.synthesis.nerf.checkpoint import load_model
from viewimag.synthesis.nerf.rendering import RENDER_CHUNK, RoomSegments, full_image_rays, to_uint8

RAY_CACHE = 256  # viewpoints whose rays NerfSynthesizer keeps (0.3 MB each at 64x64)


@register("nerf")
class NerfSynthesizer(Synthesizer):
    """Imagines views with a trained :class:`ViewNeRF` (``config.checkpoint``)."""

    option_names = ("precision", "samples", "chunk")

    def __init__(self, config, device="cpu"):
        super().__init__(config, device)
        if not config.checkpoint:
            raise UserError("the nerf synthesizer needs a checkpoint (synthesis.checkpoint=PATH)")
        self.precision = resolve_precision(str(config.options.get("precision", "auto")), self.device,
                                           "synthesis.options.precision")
        self.model, self.meta = load_model(config.checkpoint, self.device)
        self.samples = self._int_option("samples", self.model.inference_samples, 2, "workspace samples per ray")
        self.chunk = self._int_option("chunk", RENDER_CHUNK, 1, "rays of one step per inference pass")
        self._known = {v.name: (c, k) for v, c, k in zip(self.meta.viewpoints, self.meta.c2w, self.meta.K,
                                                       strict=True)}
        self._rays: dict[Viewpoint, tuple] = {}  # viewpoint → its rays and their room segments (see rays)

    def _int_option(self, name: str, default: int, minimum: int, what: str) -> int:
        value = self.config.options.get(name, default)
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise UserError(f"synthesis.options.{name}={value!r}: {what}, an integer >= {minimum}")
        return value

    def check(self, task: str, targets: list[Viewpoint]) -> None:
        path = self.config.checkpoint
        if self.meta.task != task:
            raise UserError(f"{path}: the NeRF was trained on {self.meta.task}, not {task}")
        trained = [v.name for v in self.meta.viewpoints]
        missing = [v.name for v in targets if v.name not in trained]
        if missing:
            known = ", ".join(trained[:4]) + (f" ... {trained[-1]}" if len(trained) > 4 else "")
            raise UserError(f"{path}: the NeRF was not trained on the candidate viewpoints {', '.join(missing[:5])}"
                            f"{' ...' if len(missing) > 5 else ''} (it knows {len(trained)} views: {known}); "
                            "choose candidates among those (agent.viewpoint.candidates=NAME,NAME,...) or train a NeRF "
                            "on data with these views")

    def target_cameras(self, targets: list[Viewpoint]) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.meta.image_size
        c2w, K = [], []
        for vp in targets:
            if vp.is_free:
                self._check_range(vp)
                c2w.append(free_c2w(vp.lookat, vp.distance, vp.azimuth, vp.elevation))
                K.append(intrinsics(vp.fovy, size, size))
            elif vp.name in self._known:
                c2w.append(self._known[vp.name][0])
                K.append(self._known[vp.name][1])
            else:
                raise UserError(f"camera '{vp.camera}' was not among the NeRF's training views; "
                                "give free viewpoints or named cameras it was trained on")
        as_t = lambda a: torch.tensor(np.array(a), dtype=torch.float32, device=self.device)  # noqa: E731
        return as_t(c2w), as_t(K)

    def _check_range(self, vp: Viewpoint) -> None:
        free = [v for v in self.meta.viewpoints if v.is_free]
        if not free:
            return
        dist = [v.distance for v in free]
        elev = [v.elevation for v in free]
        lo, hi = self.meta.config.workspace
        inside = all(lo[i] <= vp.lookat[i] <= hi[i] for i in range(3))
        if not (min(dist) * 0.8 <= vp.distance <= max(dist) * 1.25 and min(elev) - 10 <= vp.elevation <= max(elev) + 10
                and inside):
            warnings.warn(f"viewpoint '{vp.name}' lies outside the range the NeRF was trained on "
                          f"(distance {min(dist):.2f}-{max(dist):.2f}, elevation {min(elev):.0f}-{max(elev):.0f}); "
                          "expect a poor image", stacklevel=3)

    @torch.no_grad()
    def synthesize(self, scene: Scene, targets: list[Viewpoint]) -> torch.Tensor:
        size = self.meta.image_size
        if tuple(scene.images.shape[2:4]) != (size, size):
            raise ValueError(f"the NeRF was trained on {size}x{size} images, got {tuple(scene.images.shape[2:4])}")
        o, d, room = self.rays(targets)
        with autocast(self.device, self.precision):
            latent = self.model.encode(scene.images.to(self.device), scene.c2w.to(self.device),
                                       scene.K.to(self.device), None,
                                       None if scene.proprio is None else scene.proprio.to(self.device))
            colours = self.model.render_views(latent, o, d, room, self.chunk, self.samples)
        B, N = latent.planes.shape[0], len(targets)
        return to_uint8(colours.view(B, N, size, size, 3))

    def rays(self, targets: list[Viewpoint]):
        """Rays through every pixel of the targets (1, N·H·W, 3) and their room segments. Both depend on
        the viewpoint alone: each is computed once (the agent asks for one view per step, a different
        one each time, and for all N of the candidate set) and kept for up to ``RAY_CACHE`` viewpoints."""
        new = [vp for vp in dict.fromkeys(targets) if vp not in self._rays]
        if new:
            size = self.meta.image_size
            c2w, K = self.target_cameras(new)
            o, d = full_image_rays(c2w, K, size, size)
            segs = self.model.room_segments(o, d)
            for i, vp in enumerate(new):
                self._rays[vp] = (o[i:i + 1], d[i:i + 1], RoomSegments(*(x[i:i + 1] for x in segs)))
        parts = [self._rays[vp] for vp in targets]
        for vp in list(self._rays)[:max(0, len(self._rays) - RAY_CACHE)]:  # the first computed go first
            del self._rays[vp]
        if len(parts) == 1:
            return parts[0]
        return (torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1),
                RoomSegments.cat([p[2] for p in parts]))
