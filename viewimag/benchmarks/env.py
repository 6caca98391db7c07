"""Environment benchmark: our wrapper and renderer beside raw robosuite, in one process.

Prints control steps per second with no camera, 1 view and 4 views (robosuite's own rendering
beside ours), milliseconds per view for the 22 free viewpoints, and parallel collection with 1
and 2 workers. Ratios are what to read: these machines are shared and noisy.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from viewimag.envs.tasks import EnvConfig, ViewEnv, controller_config, import_robosuite, viewpoint_set
from viewimag.run.collect import CollectConfig, collect

FOUR = ["frontview", "sideview", "birdview", "agentview"]


def _paired_rates(step_a, step_b, steps: int, rounds: int = 10, warmup: int = 5) -> tuple[float, float]:
    """Median steps per second of two step functions over alternating blocks, so load hits both alike."""
    for _ in range(warmup):  # numba compiles robosuite's kernels on the first steps
        step_a()
        step_b()
    n = max(1, steps // rounds)
    rates: list[list[float]] = [[], []]
    for _ in range(rounds):
        for i, step in enumerate((step_a, step_b)):
            start = time.perf_counter()
            for _ in range(n):
                step()
            rates[i].append(n / (time.perf_counter() - start))
    return float(np.median(rates[0])), float(np.median(rates[1]))


def robosuite_env(task: str, cameras: list[str], size: int = 64):
    suite = import_robosuite()
    env = suite.make(task, robots="Panda", controller_configs=controller_config("OSC_POSE"),
                     has_renderer=False, has_offscreen_renderer=bool(cameras), use_camera_obs=bool(cameras),
                     camera_names=cameras or "frontview", camera_heights=size, camera_widths=size,
                     reward_shaping=True, control_freq=20, horizon=10**6, ignore_done=True, hard_reset=False)
    env.reset()
    return env


def compare(task: str, cameras: list[str], steps: int) -> tuple[float, float, ViewEnv]:
    """(robosuite, viewimag) control steps per second at equal settings (action repeat 1)."""
    raw = robosuite_env(task, cameras)
    ours = ViewEnv(EnvConfig(task=task, views=",".join(cameras), action_repeat=1, horizon=10**6))
    ours.reset(seed=0)
    rng = np.random.default_rng(0)
    # robosuite renders into whichever GL context is current; make its own current before it renders.
    context = raw.sim._render_context_offscreen

    def raw_step() -> None:
        if context is not None:
            context.gl_ctx.make_current()
        raw.step(rng.uniform(-1, 1, 7))

    a, b = _paired_rates(raw_step, lambda: ours.step(rng.uniform(-1, 1, 7)), steps)
    if context is not None:
        context.gl_ctx.make_current()
    raw.close()
    return a, b, ours


def collection_rate(workers: int, episodes: int, views: str, horizon: int) -> float:
    """Steady-state episodes per second (start-up excluded: timed from the first results on)."""
    stamps: list[float] = []
    out = Path(tempfile.mkdtemp()) / "bench.h5"

    def log(line: str) -> None:
        if line.lstrip().startswith("episode"):
            stamps.append(time.perf_counter())

    try:
        collect(EnvConfig(task="Lift", views=views, horizon=horizon), CollectConfig(str(out), episodes, workers),
                log=log)
    finally:
        shutil.rmtree(out.parent)
    return (len(stamps) - workers) / (stamps[-1] - stamps[workers - 1])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``viewimag bench env``'s options."""
    parser.add_argument("--steps", type=int, default=100, help="environment steps per measurement")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per parallel-collection measurement")


def main(args: argparse.Namespace) -> None:
    steps, task = args.steps, "Lift"
    raw0, ours0, env = compare(task, [], steps)
    env.close()
    raw1, ours1, env = compare(task, FOUR[:1], steps)
    env.close()
    raw4, ours4, env = compare(task, FOUR, steps)
    rows = [("no camera", raw0, ours0, f"wrapper overhead {100 * (raw0 / ours0 - 1):+.1f}% (goal <= +5%)"),
            ("1 view (front)", raw1, ours1, f"{ours1 / raw1:.2f}x robosuite (goal >= 2x)"),
            ("4 views", raw4, ours4, f"{ours4 / raw4:.2f}x robosuite")]

    views22 = viewpoint_set(22, task)
    env.render(views22)
    start = time.perf_counter()
    reps = max(1, steps // 10)
    for _ in range(reps):
        env.render(views22)
    ms22 = 1000 * (time.perf_counter() - start) / (reps * len(views22))
    env.close()

    print(f"\nEnvironment steps per second ({task}, 64x64, control steps, {steps} steps each)")
    print(f"{'setting':<16} {'robosuite':>10} {'viewimag':>10}   comparison")
    for name, raw, ours, note in rows:
        print(f"{name:<16} {raw:>10.1f} {ours:>10.1f}   {note}")
    print(f"\n22 free viewpoints: {ms22:.1f} ms per 64x64 view ({ms22 * 22:.0f} ms for all 22)")

    one = collection_rate(1, args.episodes, "front,side,bird,agent", 40)
    two = collection_rate(2, args.episodes, "front,side,bird,agent", 40)
    print(f"\nParallel collection (Lift, 4 views, 20 agent steps/episode, {args.episodes} episodes, start-up excluded)")
    print(f"{'workers':<8} {'episodes/s':>11}")
    print(f"{1:<8} {one:>11.3f}\n{2:<8} {two:>11.3f}   speed-up {two / one:.2f}x (goal >= 1.6x)")
