"""Scripted experts: success rate and return over K episodes at several noise levels, with the
random policy (the prefill of DreamerV1) measured in the same run as the baseline.

Episodes render no camera (the experts read the simulator state), so 50 episodes take minutes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from viewimag.config import apply_overrides
from viewimag.envs.policies import make_policy
from viewimag.envs.tasks import EnvConfig, ViewEnv
from viewimag.run.collect import episode_seed


def rollouts(env: ViewEnv, policy: str, noise: float, episodes: int, seed: int = 0) -> dict:
    """Success rate, mean return and mean first-success step (agent steps) of a policy."""
    returns, successes, first = [], [], []
    for k in range(episodes):
        s = episode_seed(seed, k)
        act = make_policy(policy, env, np.random.default_rng(s), noise)
        obs, _ = env.reset(seed=s)
        ret, step, when, done = 0.0, 0, None, False
        while not done:
            obs, reward, _, done, info = env.step(act(obs))
            ret, step = ret + reward, step + 1
            if info["success"] and when is None:
                when = step
        returns.append(ret)
        successes.append(when is not None)
        if when is not None:
            first.append(when)
    return {"policy": policy, "noise": noise, "episodes": episodes, "success": float(np.mean(successes)),
            "return": float(np.mean(returns)), "first_success_step": float(np.mean(first)) if first else None}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``viewimag bench expert``'s options."""
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per policy")
    parser.add_argument("--noise", type=lambda s: [float(x) for x in s.split(",")], default=[0.0, 0.1, 0.3],
                        help="comma-separated noise levels (default: 0,0.1,0.3)")
    parser.add_argument("--out", help="also write the rows to this JSON file")
    parser.add_argument("overrides", nargs="*", help="environment key=value (e.g. actions=position_yaw hand_box=true)")


def main(args: argparse.Namespace) -> None:
    config = apply_overrides(EnvConfig(task=args.task, views=""), args.overrides)
    env = ViewEnv(config)
    try:
        rows = [rollouts(env, "random", 0.0, args.episodes)]
        for noise in args.noise:
            rows.append(rollouts(env, "expert", noise, args.episodes))
            print(f"  measured expert noise {noise}: success {rows[-1]['success']:.0%}", flush=True)
    finally:
        env.close()
    print(f"\n{args.task} {' '.join(args.overrides)}, {args.episodes} episodes each "
          f"(horizon {env.config.horizon} control steps)")
    print("| policy | noise | success | return | first success (agent step) | return vs random |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        first = "-" if r["first_success_step"] is None else f"{r['first_success_step']:.0f}"
        print(f"| {r['policy']} | {r['noise']} | {r['success']:.0%} | {r['return']:.1f} | {first} "
              f"| {r['return'] / max(rows[0]['return'], 1e-9):.0f}x |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
