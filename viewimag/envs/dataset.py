"""The multi-view HDF5 dataset: the contract between data collection and the view synthesizer.

File attributes: ``format`` ("viewimag-multiview"), ``version``, ``task``, ``viewpoint_names``,
``viewpoints`` (JSON), ``image_size`` (H, W), ``camera_convention``, ``state_layout`` (JSON list of
[component, size]), ``env_config`` (JSON), ``policy``, ``seed``, for expert and mixed data ``noise``, and
for data with depth ``depth_views`` (JSON list of the names of the viewpoints whose depth is recorded),
and for data that records every k-th step only (``collect --every k``, k > 1) ``frame_every`` (k).

One group ``episode_<k>`` per episode (T agent steps, V viewpoints, P proprio, S state size):
``images`` (T+1, V, H, W, 3) uint8 for observations 0..T, ``actions`` (T, A), ``rewards`` (T,),
``success`` (T,), ``proprio`` (T+1, P), ``states`` (T+1, S), ``c2w`` (V, 4, 4), ``intrinsics``
(V, 3, 3); with ``depth_views``, ``depth`` (T+1, D, H, W) float16, metres along each camera's optical
axis, for the D viewpoints named there; attributes ``model_xml`` and ``seed``. With ``frame_every``,
``frames`` (N,) int32 holds the agent step (0..T, increasing) of each recorded observation, and
``images``, ``proprio``, ``states`` and ``depth`` have N rows instead of T+1.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from viewimag.envs.cameras import Viewpoint
from viewimag.errors import UserError

FORMAT = "viewimag-multiview"
VERSION = 1
FILE_ATTRS = ("format", "version", "task", "viewpoint_names", "viewpoints", "image_size",
              "camera_convention", "state_layout", "env_config", "policy", "seed")
JSON_ATTRS = ("viewpoints", "state_layout", "env_config", "depth_views")
OPTIONAL_ATTRS = ("noise", "depth_views", "frame_every")
EPISODE_FIELDS = ("images", "actions", "rewards", "success", "proprio", "states", "c2w", "intrinsics")


@dataclass
class Episode:
    images: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    success: np.ndarray
    proprio: np.ndarray
    states: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray
    model_xml: str
    seed: int
    depth: np.ndarray | None = None
    frames: np.ndarray | None = None  # (N,) agent step of each observation row; None: every step 0..T


def episode_key(k: int) -> str:
    return f"episode_{k}"


def write_attrs(f: h5py.File, attrs: dict) -> None:
    for key in FILE_ATTRS + tuple(k for k in OPTIONAL_ATTRS if k in attrs):
        value = attrs[key]
        f.attrs[key] = json.dumps(value) if key in JSON_ATTRS else value


def read_attrs(f: h5py.File) -> dict:
    """File attributes as plain Python values (lists, str, int), JSON attributes decoded."""

    def plain(v):
        if isinstance(v, np.ndarray):
            return [plain(x) for x in v]
        if isinstance(v, bytes):
            return v.decode()
        return v.item() if isinstance(v, np.generic) else v

    return {k: json.loads(v) if k in JSON_ATTRS else plain(v) for k, v in f.attrs.items()}


def write_episode_file(path: Path, k: int, episode: Episode, attrs: dict) -> None:
    """Write one episode to its own file atomically: it is either whole or absent."""
    tmp = path.with_name(f".{path.name}.tmp")
    with h5py.File(tmp, "w") as f:
        write_attrs(f, attrs)
        g = f.create_group(episode_key(k))
        optional = tuple(n for n in ("depth", "frames") if getattr(episode, n) is not None)
        for name in EPISODE_FIELDS + optional:
            value = getattr(episode, name)
            if name in ("images", "depth"):
                g.create_dataset(name, data=value, chunks=(1, *value.shape[1:]), compression="gzip", compression_opts=4)
            else:
                g.create_dataset(name, data=value, compression="gzip" if value.ndim > 1 else None)
        g.attrs["model_xml"] = episode.model_xml
        g.attrs["seed"] = episode.seed
    os.replace(tmp, path)


def pack(out: Path, parts: list[Path], attrs: dict) -> None:
    """Build ``out`` from an existing ``out`` (if any) plus episode files, atomically."""
    tmp = out.with_name(f".{out.name}.tmp")
    with h5py.File(tmp, "w") as dst:
        write_attrs(dst, attrs)
        sources = ([out] if out.exists() else []) + parts
        for src_path in sources:
            with h5py.File(src_path, "r") as src:
                for key in src:
                    src.copy(src[key], dst, name=key)
    os.replace(tmp, out)


def _fail(path, problem: str) -> UserError:
    return UserError(f"{path}: {problem}")


class MultiViewDataset:
    """A validated, read-only multi-view dataset. Opening checks the whole file's structure."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise _fail(self.path, "no such file")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as e:
            raise _fail(self.path, f"not a readable HDF5 file (truncated or corrupt?): {e}") from None
        try:
            self._validate()
        except UserError:
            self._file.close()
            raise
        except (OSError, KeyError, ValueError) as e:
            self._file.close()
            raise _fail(self.path, f"unreadable content (truncated or corrupt?): {e}") from None

    def _validate(self) -> None:
        a = read_attrs(self._file)
        if a.get("format") != FORMAT:
            raise _fail(self.path, f"not a viewimag multi-view dataset (attribute format={a.get('format')!r}, "
                                   f"expected {FORMAT!r})")
        missing = [k for k in FILE_ATTRS if k not in a]
        if missing:
            raise _fail(self.path, f"missing file attributes {missing}")
        if int(a["version"]) != VERSION:
            raise _fail(self.path, f"format version {a['version']} is not supported (this is {VERSION})")
        self.task = str(a["task"])
        self.viewpoint_names = [str(n) for n in a["viewpoint_names"]]
        self.viewpoints = [Viewpoint(**{**v, "lookat": tuple(v["lookat"])}) for v in a["viewpoints"]]
        self.image_size = tuple(a["image_size"])
        self.state_layout = [(n, s) for n, s in a["state_layout"]]
        self.env_config = a["env_config"]
        depth_names = [str(n) for n in a.get("depth_views", [])]
        unknown = [n for n in depth_names if n not in self.viewpoint_names]
        if unknown:
            raise _fail(self.path, f"depth_views names viewpoints {unknown} that the dataset does not have")
        self.depth_views = [self.viewpoint_names.index(n) for n in depth_names]  # indices into the viewpoints
        self.frame_every = int(a.get("frame_every", 1))
        self.keys = sorted((k for k in self._file if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not self.keys:
            raise _fail(self.path, "contains no episodes")
        V, (H, W), S = len(self.viewpoint_names), self.image_size, sum(s for _, s in self.state_layout)
        for key in self.keys:
            g = self._file[key]
            fields = EPISODE_FIELDS + (("depth",) if self.depth_views else ()) \
                + (("frames",) if self.frame_every > 1 else ())
            missing = [n for n in fields if n not in g] + [n for n in ("model_xml", "seed") if n not in g.attrs]
            if missing:
                raise _fail(self.path, f"{key}: missing {missing}")
            T = g["actions"].shape[0]
            N = self._check_frames(key, g["frames"][()], T) if self.frame_every > 1 else T + 1
            expect = {"images": (N, V, H, W, 3), "rewards": (T,), "success": (T,), "states": (N, S),
                      "c2w": (V, 4, 4), "intrinsics": (V, 3, 3)}
            if self.depth_views:
                expect["depth"] = (N, len(self.depth_views), H, W)
            for name, shape in expect.items():
                if g[name].shape != shape:
                    raise _fail(self.path, f"{key}/{name} has shape {g[name].shape}, expected {shape} "
                                           f"(T={T}, {N} observations, {V} viewpoints, {H}x{W} images, state size {S})")
            if g["proprio"].shape[0] != N:
                raise _fail(self.path, f"{key}/proprio has {g['proprio'].shape[0]} rows, expected {N}")
            if g["images"].dtype != np.uint8:
                raise _fail(self.path, f"{key}/images has dtype {g['images'].dtype}, expected uint8")

    def _check_frames(self, key: str, frames: np.ndarray, T: int) -> int:
        """The number of observation rows of an episode with ``frames``, after checking them."""
        if frames.ndim != 1 or len(frames) == 0 or frames[0] < 0 or frames[-1] > T or np.any(np.diff(frames) <= 0):
            raise _fail(self.path, f"{key}/frames must be increasing agent steps in 0..{T} (got {frames[:8]}...)")
        return len(frames)

    def __len__(self) -> int:
        return len(self.keys)

    def episode(self, i: int) -> Episode:
        g = self._file[self.keys[i]]
        return Episode(**{n: g[n][()] for n in EPISODE_FIELDS}, model_xml=str(g.attrs["model_xml"]),
                       seed=int(g.attrs["seed"]), depth=g["depth"][()] if self.depth_views else None,
                       frames=g["frames"][()] if self.frame_every > 1 else None)

    def group(self, i: int) -> h5py.Group:
        """Lazy access to one episode's datasets (images are read chunk by chunk)."""
        return self._file[self.keys[i]]

    def row(self, i: int, step: int) -> int:
        """The observation row of agent step ``step`` of episode ``i``; a step not recorded is a UserError."""
        g = self._file[self.keys[i]]
        frames = g["frames"][()] if self.frame_every > 1 else np.arange(g["images"].shape[0])
        where = np.flatnonzero(frames == step)
        if not len(where):
            every = f", one in {self.frame_every}" if self.frame_every > 1 else ""
            raise _fail(self.path, f"{self.keys[i]}: step {step} was not recorded "
                                   f"(steps {frames[0]}..{frames[-1]}{every})")
        return int(where[0])

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> MultiViewDataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
