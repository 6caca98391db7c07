"""Does compiling the world model's loss pay in fp32 here? (docs/benchmarks.md, "Compiling")

One process, under ``train``'s allocator: the first compiled world-model update (the compile itself; cold
or warm as inductor's cache directory is), then eager and compiled world-model updates alternating, with
the `-cpu` preset's agent for ``--views`` views per step (1: single-front, 2: vi-learn) on the bench's
random batch. Prints the medians and their ratio.

    TORCHINDUCTOR_CACHE_DIR=/tmp/cold OMP_NUM_THREADS=1 python scripts/compile_probe.py --views 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from viewimag.agent.dreamer import Dreamer
from viewimag.benchmarks.agent import random_batch
from viewimag.device import compiled
from viewimag.run.presets import preset
from viewimag.run.process import tune_glibc_for_training


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=1)
    parser.add_argument("--preset", default="lift-single-front-cpu")
    parser.add_argument("--pairs", type=int, default=8, help="eager/compiled pairs, alternating in order")
    parser.add_argument("--precision", default="fp32")
    args = parser.parse_args()
    tune_glibc_for_training()
    cfg = preset(args.preset)
    cfg.agent.precision, cfg.agent.compile = args.precision, False
    torch.manual_seed(0)
    agent = Dreamer(args.views, 7, cfg.agent)
    batch = agent.to_device(random_batch(cfg.batch_size, cfg.batch_length, args.views, 7))
    losses = {"eager": agent.wm.loss, "compiled": compiled(agent.wm.loss, "the world model's loss")}
    agent.update(batch, behavior=False)  # the allocator's and the kernels' warm-up
    agent.model_loss = losses["compiled"]
    t0 = time.perf_counter()
    agent.update(batch, behavior=False)
    first = time.perf_counter() - t0
    print(f"{args.views} view(s), {agent.precision}: first compiled update {first:.1f} s", flush=True)
    seconds: dict[str, list[float]] = {"eager": [], "compiled": []}
    for i in range(args.pairs):
        for name in ("eager", "compiled") if i % 2 == 0 else ("compiled", "eager"):
            agent.model_loss = losses[name]
            metrics, _ = agent.update(batch, behavior=False)
            seconds[name].append(metrics["time/model_s"])
    for name, values in seconds.items():
        print(f"  {name}: world-model update median {statistics.median(values):.3f} s "
              f"(min {min(values):.3f}, max {max(values):.3f})")
    gain = statistics.median(seconds["eager"]) / statistics.median(seconds["compiled"])
    print(f"  compiled: {gain:.2f}x the eager update")


if __name__ == "__main__":
    main()
