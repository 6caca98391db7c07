"""View-imagination benchmark: seconds per environment step with synthesis (oracle, and the NeRF
when a checkpoint is given) beside the step alone, and seconds per CPU-preset update with and
without value learning, for N = 3 and N = 22 candidates, all in one process."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from viewimag.benchmarks.agent import random_batch
from viewimag.envs.tasks import EnvConfig, ViewEnv
from viewimag.errors import UserError
from viewimag.run.train import build_agent, preset
from viewimag.synthesis.base import SynthesisConfig


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def update_times(task: str, n: int, updates: int) -> tuple[float, float, float]:
    """(update without, value learning alone, batch pool lookup) seconds at the CPU preset with N candidates."""
    cfg = preset(f"{task.lower()}-vi-learn-{n}-cpu")
    cfg.synthesis = SynthesisConfig("oracle")
    env = ViewEnv(EnvConfig(task=task, views="front", horizon=cfg.env.horizon))
    try:
        agent, imaginer = build_agent(cfg, env)
    finally:
        env.close()
    batch = agent.to_device(random_batch(cfg.batch_size, cfg.batch_length, 2, env.action_dim))
    # the replay's pool: every pool_stride-th step of each episode has all N candidates imagined
    L, stride = cfg.batch_length, cfg.agent.viewpoint.pool_stride
    episodes = [{"reward": np.zeros(cfg.env.horizon // 2 + 1), "pool_t": np.arange(1, cfg.env.horizon // 2, stride),
                 "pool_images": np.random.default_rng(0).integers(
                     0, 256, (len(range(1, cfg.env.horizon // 2, stride)), n, 64, 64, 3), dtype=np.uint8)}]
    sample = {"_episode": np.zeros(cfg.batch_size, int), "_start": np.arange(cfg.batch_size) * 7 % (250 - L)}
    rng = np.random.default_rng(0)
    agent.update(batch)
    model = value = lookup = 0.0
    for _ in range(updates):
        m, post = agent.update(batch)
        model += m["time/model_s"] + m["time/behavior_s"]
        t0 = time.perf_counter()
        pool = imaginer.pool_of_batch(sample, episodes, L)
        t1 = time.perf_counter()
        imaginer.value_learning(batch, post, pool, rng)
        lookup, value = lookup + t1 - t0, value + time.perf_counter() - t1
    return model / updates, value / updates, lookup / updates


def step_times(task: str, checkpoint: str | None, repeats: int) -> dict[str, float]:
    """Seconds for one environment step, and for imagining one view / all N of a step."""
    env = ViewEnv(EnvConfig(task=task, views="front"))
    out = {}
    try:
        obs, _ = env.reset(seed=0)
        rng = np.random.default_rng(0)
        out["env step (1 real view)"] = _median_time(lambda: env.step(rng.uniform(-1, 1, env.action_dim)), repeats)
        cfg = preset(f"{task.lower()}-vi-learn-22-cpu")
        synths = [("oracle", SynthesisConfig("oracle"))]
        if checkpoint:
            synths.append(("nerf", SynthesisConfig("nerf", checkpoint)))
        for name, synthesis in synths:
            cfg.synthesis = synthesis
            _, imaginer = build_agent(cfg, env)
            real, (c2w, K) = env.render(), env.cameras()
            state, xml = env.state()[None], env.episode_xml()
            for targets, label in (([0], "1 view"), (list(range(imaginer.n)), f"all {imaginer.n} views")):
                def imagine(im=imaginer, args=(real, c2w, K, state, xml, targets, obs["proprio"][None])):
                    return im.imagine(*args)

                imagine()  # warm-up: caches, model load
                out[f"{name}: {label}"] = _median_time(imagine, repeats)
    finally:
        env.close()
    return out


def main(args: argparse.Namespace) -> None:
    task = "Lift"
    if args.checkpoint:
        from viewimag.synthesis.nerf import load_model

        task = load_model(args.checkpoint)[1].task
    if args.updates <= 0:
        raise UserError("--updates must be positive")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    print(f"View-imagination on {task}, CPU presets, device {device}")
    steps = step_times(task, args.checkpoint, repeats=5)
    print("\n| per environment step | seconds | vs env step |\n|---|---|---|")
    base = steps["env step (1 real view)"]
    for name, sec in steps.items():
        print(f"| {name} | {sec:.4f} | {sec / base:.2f}x |")
    print("\n| N | update without value learning (s) | value learning (s) | pool lookup (s) | added |")
    print("|---|---|---|---|---|")
    for n in (3, 22):
        model, value, lookup = update_times(task, n, args.updates)
        print(f"| {n} | {model:.3f} | {value:.3f} | {lookup:.4f} | {(value + lookup) / model:+.0%} |", flush=True)
    print("\nThe pool (all N candidates at every pool_stride-th step) is imagined once per collected episode; "
          "its cost per environment step is the 'all N views' row divided by pool_stride.")
