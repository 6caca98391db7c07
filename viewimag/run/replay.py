"""The agent's episode replay buffer: one ``.npz`` file per finished episode in the run directory
(written atomically, so a killed run keeps every finished episode), all held in memory, and
uniformly sampled sequences of fixed length.

Each step t of an episode stores its observation (``images`` (V, H, W, 3) uint8, ``c2w`` (V, 4, 4))
with the action that led to it and the reward received on the way (zeros at t = 0), DreamerV1's
convention; other per-step keys (the viewpoint chosen ...) are stored and sampled alike. Keys that
start with ``pool_`` belong to the episode as a whole (value learning's pool) and are not sliced.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from viewimag.errors import UserError

POOL = "pool_"


class EpisodeReplay:
    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.names: list[str] = []
        self.episodes: list[dict[str, np.ndarray]] = []

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def steps(self) -> int:
        return sum(len(e["reward"]) for e in self.episodes)

    @property
    def megabytes(self) -> float:
        """What the episodes held in memory take (their arrays' bytes, pools included)."""
        return sum(a.nbytes for e in self.episodes for a in e.values()) / 2 ** 20

    def add(self, episode: dict[str, np.ndarray]) -> str:
        lengths = {k: len(v) for k, v in episode.items() if not k.startswith(POOL)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode arrays of different lengths: {lengths}")
        name = f"episode-{len(self.names):06d}.npz"
        tmp = self.dir / f".{name}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **episode)
        os.replace(tmp, self.dir / name)
        self.names.append(name)
        self.episodes.append(episode)
        return name

    def restore(self, names: list[str]) -> None:
        """Load the episodes a checkpoint knew of; files written after it (and stale temporaries) go."""
        for path in self.dir.iterdir():
            if path.name not in names:
                path.unlink()
        self.names, self.episodes = [], []
        for name in names:
            path = self.dir / name
            try:
                with np.load(path) as f:
                    self.episodes.append({k: f[k] for k in f.files})
            except (OSError, ValueError, EOFError) as e:
                raise UserError(f"{path}: replay episode missing or unreadable ({e})") from None
            self.names.append(name)

    def sample(self, batch: int, length: int, rng: np.random.Generator,
               kept: tuple[int, int] = (0, 0)) -> dict[str, np.ndarray]:
        """``batch`` sequences of ``length`` steps: a uniform episode (of those long enough), a uniform
        start. ``kept`` = (k, n): the last n sequences from the first k episodes instead (the prefill's, say).
        ``_episode`` and ``_start`` say where each sequence came from."""
        usable = [i for i, e in enumerate(self.episodes) if len(e["reward"]) >= length]
        if not usable:
            raise UserError(f"no episode in the replay buffer has {length} steps (batch_length too long?)")
        picks = np.asarray(usable)[rng.integers(len(usable), size=batch)]
        first, n = kept
        if n:
            early = np.asarray([i for i in usable if i < first])
            if len(early):
                picks[batch - n:] = early[rng.integers(len(early), size=n)]
        # the arrays every picked episode has (a replay written by an older viewimag may lack newer ones)
        keys = [k for k in self.episodes[picks[0]] if not k.startswith(POOL)
                and all(k in self.episodes[i] for i in picks)]
        out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        starts = []
        for i in picks:
            e = self.episodes[i]
            t = int(rng.integers(len(e["reward"]) - length + 1))
            starts.append(t)
            for k in keys:
                out[k].append(e[k][t:t + length])
        return {k: np.stack(v) for k, v in out.items()} | {"_episode": picks, "_start": np.asarray(starts)}
