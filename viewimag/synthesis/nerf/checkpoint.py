"""A trained NeRF on disk: its weights and what it needs at run time (config, training cameras, task)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from viewimag.envs.cameras import Viewpoint
from viewimag.errors import UserError
from viewimag.synthesis.nerf.config import NerfConfig
from viewimag.synthesis.nerf.model import ViewNeRF


@dataclass
class NerfCheckpoint:
    """Everything a trained NeRF needs at run time, saved beside its weights."""

    config: NerfConfig
    image_size: int
    task: str
    viewpoints: list[Viewpoint]  # the training viewpoints (named cameras resolved via c2w/K below)
    c2w: np.ndarray  # (V, 4, 4)
    K: np.ndarray  # (V, 3, 3)
    mean_images: np.ndarray  # (V, H, W, 3) uint8, the mean training image per viewpoint
    extra: dict = field(default_factory=dict)
    proprio_dim: int = 0  # the proprio vector's size, for a model with config.proprio

    def to_dict(self) -> dict:
        d = asdict(self)
        d["config"] = asdict(self.config)
        return d

    @staticmethod
    def from_dict(d: dict) -> NerfCheckpoint:
        cfg = NerfConfig(**{k: tuple(map(tuple, v)) if k in ("workspace", "room") else
                            tuple(v) if isinstance(v, list) else v for k, v in d["config"].items()})
        vps = [Viewpoint(**{**v, "lookat": tuple(v["lookat"])}) for v in d["viewpoints"]]
        return NerfCheckpoint(cfg, d["image_size"], d["task"], vps, d["c2w"], d["K"], d["mean_images"],
                              d.get("extra", {}), d.get("proprio_dim", 0))


def load_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[ViewNeRF, NerfCheckpoint]:
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such NeRF checkpoint")
    try:
        blob = torch.load(path, map_location=device, weights_only=False)
        meta = NerfCheckpoint.from_dict(blob["meta"])
    except Exception as e:
        raise UserError(f"{path}: not a readable viewimag NeRF checkpoint ({type(e).__name__}: {e})") from None
    model = ViewNeRF(meta.config, meta.image_size, meta.proprio_dim).to(device)
    try:
        model.load_state_dict(blob["model"])
    except RuntimeError as e:
        detail = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        detail = detail if len(detail) <= 160 else detail[:157] + "..."
        raise UserError(f"{path}: weights do not fit this architecture ({detail}); a NeRF trained by another "
                        "version of viewimag must be retrained") from None
    model.eval()
    return model, meta



def export_half(path: str | Path, out: str | Path) -> Path:
    """A trained NeRF with its floating-point weights stored as fp16 (half the size, for shipping):
    ``load_model`` casts them back to fp32, so it renders as the original does up to fp16 rounding."""
    if Path(out).is_dir():
        raise UserError(f"--out {out}: a directory; name the file to write ({Path(out) / 'nerf.pt'})")
    if Path(out).resolve() == Path(path).resolve():
        raise UserError(f"--out {out} is the checkpoint itself: the fp32 weights would be lost")
    load_model(path)  # a clear error for anything that is not a loadable NeRF
    blob = torch.load(path, map_location="cpu", weights_only=False)
    blob["model"] = {k: v.half() if v.is_floating_point() else v for k, v in blob["model"].items()}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, out)
    return out
