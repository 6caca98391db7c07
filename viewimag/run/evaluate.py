"""Evaluating a run's agent (or a baseline policy on its environment) over test episodes."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np

from viewimag.envs.policies import POLICIES
from viewimag.errors import UserError
from viewimag.run.checkpoint import open_run
from viewimag.run.collect import episode_seed
from viewimag.run.episode import episode_frames, run_episode, save_episodes, summary
from viewimag.run.figures import plot_run
from viewimag.run.logger import read_metrics


def evaluate(run_dir: str | Path, episodes: int, log=print, policy: str = "agent",
             video: str | Path | None = None, snapshot: int | None = None) -> dict:
    """Test return and success over ``episodes`` episodes of a run's checkpoint (deterministic
    actor) or, as its baseline on the same environment and episode seeds, of a data ``policy``
    (random, expert, mixed). ``video``: a GIF of the episodes there, one after the other, and beside it
    a PNG of eight frames of each (a row per episode, the first four). ``snapshot``: the agent the run kept at
    that env step (``snapshots``) instead of its last."""
    if policy != "agent" and policy not in POLICIES:
        raise UserError(f"unknown policy '{policy}'; valid: agent, {', '.join(POLICIES)}")
    cfg, state, env, agent, imaginer = open_run(run_dir, snapshot)
    try:
        rng = np.random.default_rng(cfg.seed)
        # a baseline policy is scored as it is: no share of random walks (prefill_wander)
        mode, prefill = (("greedy", ("random", 0.0, 0.0)) if policy == "agent"
                         else ("prefill", (policy, cfg.prefill_noise, 0.0)))
        returns, successes, frames = [], [], []
        for k in range(episodes):
            episode = run_episode(env, agent, episode_seed(cfg.seed, k, "eval"), mode, rng, imaginer, prefill=prefill,
                                  executed=cfg.executed_actions)
            ret, success = summary(episode)
            returns.append(ret)
            successes.append(success)
            log(f"[eval] episode {k + 1}/{episodes}: return {ret:.1f}, success {success}")
            if video:
                frames.append(episode_frames(episode, imaginer))
    finally:
        env.close()
    if video:
        save_episodes(frames, returns, successes, Path(video),
                      f"{run_dir}: {policy} at env step {state['counters']['env_steps']:,}")
    return {"run": str(run_dir), "policy": policy, "prefill_policy": cfg.prefill_policy,
            "env_steps": state["counters"]["env_steps"], "episodes": episodes,
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "success_rate": float(np.mean(successes)), "returns": returns}


def evaluate_to_file(run_dir: str | Path, episodes: int, policy: str = "agent", video: str | Path | None = None,
                     snapshot: int | None = None, out: str | Path | None = None, log=print) -> tuple[dict, Path]:
    """``evaluate``, written as JSON to ``out`` (default: the run's eval.json, eval-POLICY.json or
    eval-snapshot-STEP.json); a baseline written into the run is drawn on its return curve from then on."""
    if episodes <= 0:
        raise UserError(f"--episodes {episodes}: must be positive")
    result = evaluate(run_dir, episodes, log=log, policy=policy, video=video, snapshot=snapshot)
    name = f"eval-snapshot-{snapshot:08d}.json" if snapshot else "eval.json" if policy == "agent" else \
        f"eval-{policy}.json"
    path = Path(out or Path(run_dir) / name)
    path.write_text(json.dumps(result, indent=2))
    if policy != "agent" and not out:
        plot_run(Path(run_dir), read_metrics(Path(run_dir) / "metrics.jsonl"), result["prefill_policy"])
    return result, path


# The command line: ``viewimag eval``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory of viewimag train")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--policy", default="agent", help="agent (the checkpoint's deterministic actor), or a baseline "
                   "on the same environment and episodes: random, zero (all-zero actions), expert, mixed")
    p.add_argument("--out", help="results .json (default: <run>/eval.json, <run>/eval-<policy>.json)")
    p.add_argument("--video", help="a .gif of the episodes (and beside it a .png of eight frames of each)")
    p.add_argument("--snapshot", type=int, metavar="STEP",
                   help="the agent the run kept at this env step (trained with snapshots=true) instead of its last")


def main(args: argparse.Namespace) -> None:
    result, out = evaluate_to_file(args.run, args.episodes, args.policy, args.video, args.snapshot, args.out,
                                   log=functools.partial(print, flush=True))
    print(f"return {result['return_mean']:.1f} ± {result['return_std']:.1f}, success {result['success_rate']:.0%} "
          f"over {args.episodes} episodes at env step {result['env_steps']:,}; {out}")
