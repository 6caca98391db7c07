"""View-imagination benchmark, all in one process: seconds per environment step of a vi-learn-22 run
(oracle, and the NeRF when a checkpoint is given) split into environment, acting, the imagined view,
the value-learning pool and the updates, beside a single-front run's; and seconds per CPU-preset update
with and without value learning, for N = 3 and N = 22 candidates."""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np
import torch

from viewimag.benchmarks.agent import random_batch, time_updates, update_flops
from viewimag.config import apply_overrides
from viewimag.device import cpu_name, resolve_device, resolve_precision
from viewimag.envs.tasks import EnvConfig, ViewEnv
from viewimag.errors import UserError
from viewimag.run.checkpoint import build_agent
from viewimag.run.episode import run_episode
from viewimag.run.presets import preset
from viewimag.run.process import allocator, tune_glibc_for_training
from viewimag.synthesis.base import SynthesisConfig


def update_times(task: str, n: int, updates: int, overrides: tuple[str, ...] = ()) -> tuple[float, float, float]:
    """(update without, value learning alone, batch pool lookup) seconds at the CPU preset with N candidates
    (and ``overrides`` over it)."""
    cfg = apply_overrides(preset(f"{task.lower()}-vi-learn-{n}-cpu"), list(overrides))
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


class _Timed:
    """Seconds spent in chosen methods of given objects, by label (the methods wrapped in place)."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, obj, method: str, label: str) -> None:
        inner = getattr(obj, method)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - t0

        setattr(obj, method, timed)


def episode_costs(preset_name: str, synthesis: SynthesisConfig | None,
                  overrides: tuple[str, ...] = ()) -> dict[str, float]:
    """Seconds per environment step of one exploring episode of a CPU preset (the pool included for
    view-imagination): environment, acting (actor, and the viewpoint policy), the imagined view, the pool."""
    cfg = apply_overrides(preset(preset_name), list(overrides))
    if synthesis is not None:
        cfg.synthesis = synthesis
    env = ViewEnv(cfg.env)
    try:
        agent, imaginer = build_agent(cfg, env)
        timed = _Timed()
        timed.wrap(env, "step", "env")
        for method in ("act", "prior"):
            timed.wrap(agent, method, "acting")
        if imaginer is not None:
            timed.wrap(imaginer, "choose", "acting")
            timed.wrap(imaginer, "imagine", "imagined view")  # the pool's imagine calls too: taken out below
            timed.wrap(imaginer, "pool", "pool")
        episode = run_episode(env, agent, 0, "explore", np.random.default_rng(0), imaginer, pool=imaginer is not None)
    finally:
        env.close()
    seconds = dict(timed.seconds)
    if imaginer is not None:
        seconds["imagined view"] -= seconds["pool"]
    env_steps = (len(episode["reward"]) - 1) * cfg.env.action_repeat
    return {k: v / env_steps for k, v in seconds.items()}


def per_step_table(task: str, checkpoint: str | None, updates: int, overrides: tuple[str, ...] = ()) -> str:
    """Seconds per environment step of single-front and of vi-learn-22 (oracle, and the NeRF with a
    checkpoint) at the CPU presets, updates included (train_steps per train_every), and their ratio; with
    ``overrides``, one more column: the oracle arm with them."""
    single = preset(f"{task.lower()}-single-front-cpu")
    per_step = single.train_steps / single.train_every
    precision = resolve_precision("auto", resolve_device("auto"))
    columns = {"single-front": episode_costs(f"{task.lower()}-single-front-cpu", None)}
    columns["single-front"]["updates"] = per_step * time_updates(f"{task.lower()}-single-front-cpu", precision,
                                                                  updates, compile=single.agent.compile)["total"]
    model, value, lookup = update_times(task, 22, updates)
    synths = [("oracle", SynthesisConfig("oracle"))] + ([("nerf", SynthesisConfig("nerf", checkpoint))]
                                                       if checkpoint else [])
    for name, synthesis in synths:
        costs = episode_costs(f"{task.lower()}-vi-learn-22-cpu", synthesis)
        costs["updates"] = per_step * (model + value + lookup)
        columns[f"vi-learn-22, {name}"] = costs
    if overrides:
        costs = episode_costs(f"{task.lower()}-vi-learn-22-cpu", SynthesisConfig("oracle"), overrides)
        costs["updates"] = per_step * sum(update_times(task, 22, updates, overrides))
        columns["vi-learn-22, oracle, " + " ".join(overrides)] = costs
    parts = ("env", "acting", "imagined view", "pool", "updates")
    lines = ["| seconds per env step | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for part in parts:
        lines.append(f"| {part} | " + " | ".join(f"{c.get(part, 0.0):.4f}" for c in columns.values()) + " |")
    totals = [sum(c.get(p, 0.0) for p in parts) for c in columns.values()]
    lines.append("| total | " + " | ".join(f"{t:.4f}" for t in totals) + " |")
    lines.append("| vs single-front | " + " | ".join(f"{t / totals[0]:.2f}x" for t in totals) + " |")
    return "\n".join(lines)


def check_overrides(task: str, overrides: tuple[str, ...]) -> None:
    """Bad settings for the oracle arm fail here, before the first timing (a clear error, not one minutes in)."""
    cfg = apply_overrides(preset(f"{task.lower()}-vi-learn-22-cpu"), list(overrides))
    cfg.synthesis = SynthesisConfig("oracle")  # the arm the settings are timed on
    cfg.validate()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``viewimag bench vi``'s options."""
    parser.add_argument("--updates", type=int, default=5, help="CPU-size updates timed per candidate set")
    parser.add_argument("--checkpoint", help="nerf.pt of a train-nerf run (else the oracle alone)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="a column more: the oracle arm with these settings over its preset, e.g. "
                             "agent.model.pose_film=decoder")


def main(args: argparse.Namespace) -> None:
    tune_glibc_for_training()  # it times what train does, under train's allocator
    task = "Lift"
    if args.checkpoint:
        from viewimag.synthesis.nerf import load_model

        task = load_model(args.checkpoint)[1].task
    if args.updates <= 0:
        raise UserError("--updates must be positive")
    check_overrides(task, tuple(args.overrides))
    device = resolve_device("auto")
    where = cpu_name() if device.type == "cpu" else torch.cuda.get_device_name(device)
    print(f"View-imagination on {task}, CPU presets, on {where}; {allocator()}")
    print(f"\nOne exploring episode of each, seconds per environment step (updates: {args.updates} timed, "
          "times train_steps / train_every; the pool: all N candidates at every pool_stride-th step)")
    print(per_step_table(task, args.checkpoint, args.updates, tuple(args.overrides)), flush=True)
    print("\n| N | update without value learning (s) | value learning (s) | pool lookup (s) | added |")
    print("|---|---|---|---|---|")
    for n in (3, 22):
        model, value, lookup = update_times(task, n, args.updates)
        print(f"| {n} | {model:.3f} | {value:.3f} | {lookup:.4f} | {(value + lookup) / model:+.0%} |", flush=True)
    one, two = (update_flops(f"{task.lower()}-single-front-cpu", views)["total"] for views in (1, 2))
    print(f"\nWork of a CPU-preset update (matrix products and convolutions; FlopCounterMode): one view "
          f"{one / 1e9:.1f} GFLOP, two views (the real and the imagined) {two / 1e9:.1f} GFLOP, {two / one:.2f}x: "
          "at the same rate, the least a two-view run's updates cost against a one-view run's")
