"""A latent-conditioned dynamic-scene NeRF (the paper's Appendix B), in rooms:

- ``config.py``: :class:`NerfConfig`, the architecture and sampling settings.
- ``encoder.py``: Ω, the views (and proprioception) of a step → z; the pixel encoder's feature maps.
- ``field.py``: :class:`NerfField`, z → tri-plane → (colour, density) at points, the static room grid,
  the occupancy grid that lets rendering skip empty space.
- ``rendering.py``: rays, stratified samples, :func:`composite` (the compositing every renderer uses).
- ``model.py``: :class:`ViewNeRF`, the field with its fast renderer and the naive reference renderer.
- ``checkpoint.py``: :class:`NerfCheckpoint` and :func:`load_model`.
- ``synthesizer.py``: :class:`NerfSynthesizer`, registered as the ``nerf`` synthesizer.

Training lives in ``viewimag/run/train_nerf.py``, held-out evaluation in ``viewimag/analysis/nerf_eval.py``.
"""

from viewimag.synthesis.nerf.checkpoint import NerfCheckpoint, load_model
from viewimag.synthesis.nerf.config import NerfConfig
from viewimag.synthesis.nerf.encoder import PixelEncoder
from viewimag.synthesis.nerf.field import Latent, NerfField, cell_index
from viewimag.synthesis.nerf.model import ViewNeRF
from viewimag.synthesis.nerf.rendering import (
    RoomSegments,
    composite,
    full_image_rays,
    ray_box,
    stratified,
    to_uint8,
)
from viewimag.synthesis.nerf.synthesizer import NerfSynthesizer

__all__ = ["Latent", "NerfCheckpoint", "NerfConfig", "NerfField", "NerfSynthesizer", "PixelEncoder", "RoomSegments",
           "ViewNeRF", "cell_index", "composite", "full_image_rays", "load_model", "ray_box", "stratified", "to_uint8"]
