"""Why the NeRF pads its occupied samples to a multiple of ROW_QUANTUM rows (results/bench/vi.md).

1. A bare MLP of the field's size under bf16 autocast, fed 200 random row counts as imagining feeds it:
   unpadded, and padded to multiples of 2048 and 4096; seconds and resident-memory growth, and whether
   the padded rows kept equal the unpadded ones bit for bit.
2. The shipped Lift NeRF in one process, alternating ROW_QUANTUM = 1 (no padding) and 2048 over the
   states of recorded episodes: seconds per imagined view (one view, and per view of a 22-candidate pool).

    OMP_NUM_THREADS=1 python scripts/row_padding_probe.py --checkpoint models/nerf-lift/nerf.pt \
        --episodes runs/fig1-lift-cpu/lift-vi-learn-22-cpu/seed0/episodes
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from viewimag.synthesis.base import Scene, SynthesisConfig
from viewimag.synthesis.nerf import NerfSynthesizer, field


def rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096 / 2**20


@torch.no_grad()
def bare_mlp() -> None:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(120, 128), torch.nn.ReLU(), torch.nn.Linear(128, 128), torch.nn.ReLU(),
                              torch.nn.Linear(128, 1))
    counts = torch.randint(15000, 30000, (200,)).tolist()
    with torch.autocast("cpu", torch.bfloat16):
        xs = [torch.randn(m, 120) for m in counts[:20]]
        for q in (2048, 4096):
            same = all(torch.equal(net(F.pad(x, (0, 0, 0, -len(x) % q)))[:len(x)], net(x)) for x in xs)
            print(f"rows padded to a multiple of {q}: the rows kept are bit-identical: {same}")
        for q in (1, 2048, 4096):
            r0, t0 = rss_mb(), time.perf_counter()
            for m in counts:
                net(torch.randn(m + 7 + (-(m + 7) % q), 120))
            print(f"quantum {q}: {time.perf_counter() - t0:.2f} s for 200 counts, RSS +{rss_mb() - r0:.0f} MB")


def nerf_ab(checkpoint: str, episodes: Path) -> None:
    synth = NerfSynthesizer(SynthesisConfig("nerf", checkpoint), "cpu")
    cands = [v for v in synth.meta.viewpoints if v.name.startswith("v22")]
    K = torch.tensor(synth._known["front"][1]).float()[None, None]
    eps = [np.load(p) for p in sorted(episodes.glob("episode-*.npz"))[:160:40]]

    def scene(z, t):
        return Scene(torch.from_numpy(z["images"][t:t + 1, :1]), torch.from_numpy(z["c2w"][t:t + 1, :1]), K)

    synth.synthesize(scene(eps[0], 0), cands)  # rays and room segments cached
    times: dict[int, tuple[list, list]] = {1: ([], []), 2048: ([], [])}
    for k in range(2 * len(eps)):
        z = eps[k // 2]
        for q in (1, 2048) if k % 2 else (2048, 1):
            field.ROW_QUANTUM = q
            t0 = time.perf_counter()
            for t in range(3, 100, 8):
                synth.synthesize(scene(z, t), [cands[t % 22]])
            t1 = time.perf_counter()
            for t in (11, 51):
                synth.synthesize(scene(z, t), cands)
            times[q][0].append((t1 - t0) / 13)
            times[q][1].append((time.perf_counter() - t1) / 44)
            print(f"quantum {q}: one view {times[q][0][-1]:.4f} s, pool view {times[q][1][-1]:.4f} s, "
                  f"RSS {rss_mb():.0f} MB", flush=True)
    for q, (one, pool) in times.items():
        print(f"quantum {q}: medians one view {statistics.median(one):.4f} s, "
              f"pool view {statistics.median(pool):.4f} s")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=Path, required=True, help="a vi run's episodes/ folder")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bare_mlp()
    nerf_ab(args.checkpoint, args.episodes)
