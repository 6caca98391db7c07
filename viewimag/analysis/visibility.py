"""Which viewpoints see the task's target object (the cube, the door handle), state by state.

A viewpoint sees the target when at least ``MIN_PIXELS`` pixels of the segmentation render at the
environment's image size belong to the target's geoms (``ViewEnv.target_visible``). Measured over
the states of random and expert episodes: the fraction of states each viewpoint sees it in, the
best single candidate of a set, and the fraction of states in which *some* candidate of the set
sees it (the best candidate chosen per state, the bound of what an adaptive viewpoint can do).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewimag.config import add_flags, from_args
from viewimag.envs.cameras import Viewpoint
from viewimag.envs.policies import make_policy
from viewimag.envs.tasks import MIN_PIXELS, EnvConfig, ViewEnv, resolve_views
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed


@dataclass
class Visibility:
    names: list[str]  # viewpoints
    policies: list[str]  # policy of each state
    seen: np.ndarray  # (states, V) bool


def measure(env_cfg: EnvConfig, viewpoints: list[Viewpoint], policies: list[str], episodes: int,
            stride: int = 10, noise: float = 0.1, log=print) -> Visibility:
    """Visibility of the target at every ``stride``-th step of ``episodes`` episodes of each policy."""
    env = ViewEnv(dataclasses.replace(env_cfg, views=""))
    seen, labels = [], []
    try:
        for p, policy in enumerate(policies):
            for k in range(episodes):
                seed = episode_seed(1000 + p, k)
                act = make_policy(policy, env, np.random.default_rng(seed), noise)
                obs, _ = env.reset(seed=seed)
                step, done = 0, False
                while not done:
                    if step % stride == 0:
                        seen.append(env.target_visible(viewpoints))
                        labels.append(policy)
                    obs, _, _, done, _ = env.step(act(obs))
                    step += 1
                log(f"  visibility: {policy} episode {k + 1}/{episodes}, {len(seen)} states")
    finally:
        env.close()
    return Visibility([vp.name for vp in viewpoints], labels, np.stack(seen))


def summarise(vis: Visibility, sets: dict[str, list[str]]) -> dict:
    """Per viewpoint: the fraction of states seen (per policy and overall); per set: the best single
    candidate and the fraction of states some candidate sees the target in."""
    col = {n: i for i, n in enumerate(vis.names)}
    policies = sorted(set(vis.policies))
    rows = {}
    for n, i in col.items():
        rows[n] = {"all": float(vis.seen[:, i].mean())} | {
            p: float(vis.seen[np.array(vis.policies) == p, i].mean()) for p in policies}
    summary = {}
    for set_name, names in sets.items():
        idx = [col[n] for n in names]
        best = max(names, key=lambda n: rows[n]["all"])
        summary[set_name] = {"candidates": len(names), "best_single": best, "best_single_fraction": rows[best]["all"],
                             "per_state_best": float(vis.seen[:, idx].any(1).mean())}
    return {"states": len(vis.policies), "policies": {p: vis.policies.count(p) for p in policies},
            "min_pixels": MIN_PIXELS, "viewpoints": rows, "sets": summary}


def episode_visibility(env: ViewEnv, episode: dict[str, np.ndarray], candidates: list[Viewpoint]) -> np.ndarray:
    """(T, N) bool: which candidates see the target at each step of a view-imagination episode just
    run in ``env`` (its model is still this episode's), from the simulator states it recorded."""
    return env.visible_in(episode["sim_state"], candidates)


def choice_summary(seen: np.ndarray, chosen: np.ndarray, names: list[str]) -> dict:
    """How often the viewpoint policy's choice sees the target, against the visibility oracle (some
    candidate sees it), a uniformly random choice, and the best fixed candidate."""
    fixed = seen.mean(0)
    return {"steps": int(len(chosen)), "chosen_sees": float(seen[np.arange(len(chosen)), chosen].mean()),
            "oracle_sees": float(seen.any(1).mean()), "uniform_sees": float(seen.mean()),
            "best_fixed": names[int(fixed.argmax())], "best_fixed_sees": float(fixed.max()),
            "chosen_share": {n: float((chosen == i).mean()) for i, n in enumerate(names)}}


def markdown(result: dict, task: str) -> str:
    policies = list(result["policies"])
    lines = [f"Visibility of the target in {task}: fraction of {result['states']} states "
             f"({', '.join(f'{n} {p}' for p, n in result['policies'].items())}; visible = at least "
             f"{result['min_pixels']} pixels in the segmentation render)", "",
             "| viewpoint | " + " | ".join(policies) + " | all |", "|---|" + "---|" * (len(policies) + 1)]
    for name, r in result["viewpoints"].items():
        lines.append(f"| {name} | " + " | ".join(f"{r[p]:.0%}" for p in policies) + f" | {r['all']:.0%} |")
    lines += ["", "| set | candidates | best single candidate | its fraction | best candidate per state |",
              "|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        lines.append(f"| {name} | {s['candidates']} | {s['best_single']} | {s['best_single_fraction']:.0%} "
                     f"| {s['per_state_best']:.0%} |")
    return "\n".join(lines)


def visibility_table(env_cfg: EnvConfig, sets: list[str], policies: list[str], episodes: int, stride: int,
                     out: str | None, log=print) -> dict:
    """Measure and print the visibility table of the real views and candidate sets named in ``sets``."""
    named = {s: [vp.name for vp in resolve_views(s, env_cfg.task)] for s in sets}
    viewpoints = list({vp.name: vp for s in sets for vp in resolve_views(s, env_cfg.task)}.values())
    result = summarise(measure(env_cfg, viewpoints, policies, episodes, stride, log=log),
                       {s: n for s, n in named.items() if s.isdigit()})
    table = markdown(result, env_cfg.task)
    log(table)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=1))
        Path(out).with_suffix(".md").write_text(table + "\n")
    return result


def run_choices(run: str | Path, episodes: int, log=print) -> dict:
    """:func:`choice_summary` of a view-imagination run's chosen viewpoints over ``episodes`` greedy test
    episodes of its checkpoint, with the run, its env steps and the target's name."""
    from viewimag.run.checkpoint import open_run
    from viewimag.run.episode import run_episode

    cfg, state, env, agent, imaginer = open_run(run)
    try:
        if imaginer is None:
            raise UserError(f"{run}: not a view-imagination run (agent.viewpoint.mode=none)")
        seen, chosen = [], []
        for k in range(episodes):
            episode = run_episode(env, agent, episode_seed(cfg.seed, k, "visibility"), "greedy",
                                  np.random.default_rng(k), imaginer, executed=cfg.executed_actions)
            seen.append(episode_visibility(env, episode, imaginer.candidates))
            chosen.append(episode["viewpoint"])
            log(f"  visibility: episode {k + 1}/{episodes}")
    finally:
        env.close()
    result = choice_summary(np.concatenate(seen), np.concatenate(chosen), [v.name for v in imaginer.candidates])
    return result | {"run": str(run), "env_steps": state["counters"]["env_steps"], "target": env.spec.target_body}


def write_run_choices(run: str | Path, episodes: int, out: str | Path | None = None, log=print) -> str:
    """``run_choices`` written to ``out`` (default RUN/choice_visibility.json); a line that says what it found."""
    result = run_choices(run, episodes, log=log)
    path = Path(out) if out else Path(run) / "choice_visibility.json"
    path.write_text(json.dumps(result, indent=1))
    return (f"{run} at env step {result['env_steps']:,}, {result['steps']} steps of {episodes} test episodes: the "
            f"chosen viewpoint sees the {result['target']} in {result['chosen_sees']:.0%} of steps; some candidate in "
            f"{result['oracle_sees']:.0%}; a uniformly random one in {result['uniform_sees']:.0%}; the best fixed one "
            f"({result['best_fixed']}) in {result['best_fixed_sees']:.0%}; {path}")


# The command line: ``viewimag visibility``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_flags(p.add_argument_group("environment"), EnvConfig)
    p.add_argument("--sets", default="front,3,22", help="real views and candidate sets, comma-separated")
    p.add_argument("--policies", default="random,expert", help="policies whose episodes give the states")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    p.add_argument("--stride", type=int, default=10, help="every stride-th step is a state")
    p.add_argument("--out", help="write the result as JSON (and the table as .md beside it)")
    p.add_argument("--run", help="instead: how often this view-imagination run's chosen viewpoint sees the target "
                   "in --episodes greedy test episodes, against the visibility oracle")


def main(args: argparse.Namespace) -> None:
    log = functools.partial(print, flush=True)
    if args.run:
        print(write_run_choices(args.run, args.episodes, args.out, log=log))
        return
    env_cfg = from_args(EnvConfig, args)
    env_cfg.validate()
    visibility_table(env_cfg, [s.strip() for s in args.sets.split(",")], args.policies.split(","),
                     args.episodes, args.stride, args.out, log=log)
