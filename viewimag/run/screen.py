"""The world-model screen: a run's prefill and its world-model warm-up, then how well the warmed-up model explains
held-out prefill episodes (other seeds, the same data policy): the posterior–prior KL per step and each view's
reconstruction error. It costs the first minutes of a run instead of a whole one, and ranks changes of the world
model before any long run (docs/view-imagination.md, "The world-model screen").

A screen directory is a run directory stopped after its warm-up: rerunning the same command resumes it (the
prefill by episode, the warm-up by chunk) and returns the saved scores once they are written. Screens that differ
only in the world model's settings share one prefill: ``--prefill-from`` copies a finished screen's episodes
instead of collecting them again (most of a view-imagination screen's time is its prefill's rendering)."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import torch
import yaml

from viewimag.agent.dreamer import Dreamer
from viewimag.config import flat, with_added_defaults
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed
from viewimag.run.episode import run_episode
from viewimag.run.imagine import Imaginer, Probe
from viewimag.run.presets import TrainConfig, add_train_arguments, train_config
from viewimag.run.train import Run

SCREEN = "screen.json"


def score_episodes(agent: Dreamer, episodes: list[dict[str, np.ndarray]], length: int) -> dict[str, np.ndarray]:
    """The world model's per-step scores (``WorldModel.scores``) on recorded episodes, each cut into consecutive
    windows of ``length`` steps filtered from the initial state (as training batches are; the rest is dropped):
    ``kl`` (S,), ``image_loss`` (S, V), ``reward_loss`` (S,) over the S steps of all windows."""
    windows = [{k: e[k][s:s + length] for k in agent.batch_keys}
               for e in episodes for s in range(0, len(e["reward"]) - length + 1, length)]
    if not windows:
        raise UserError(f"the held-out episodes are shorter than batch_length={length}")
    out: dict[str, list[np.ndarray]] = {"kl": [], "image_loss": [], "reward_loss": []}
    for w in windows:
        batch = agent.to_device({k: v[None] for k, v in w.items()})
        with torch.no_grad(), agent.autocast():
            scores = agent.wm.scores(batch)
        for k, v in scores.items():
            out[k].append(v[0].float().cpu().numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


# What a screen's prefill does not read, so screens that differ only here share one (--prefill-from): the world
# model's settings and whether the agent takes the proprioception (the prefill's policy is scripted, its views
# rendered by the simulator or the named synthesizer, and every episode records the proprioception).
PREFILL_BLIND = ("agent.model.", "agent.proprio")


def prefill_differences(cfg: TrainConfig, screen_dir: Path) -> list[str]:
    """The settings, other than ``PREFILL_BLIND``'s, in which the screen in ``screen_dir`` differs from ``cfg``
    (keys its config lacks, added since, count at their defaults)."""
    mine = flat(cfg)
    theirs = with_added_defaults(flat(yaml.safe_load((screen_dir / "config.yaml").read_text())), mine,
                                 flat(TrainConfig()))
    return [f"{k}={theirs.get(k)} (here {mine.get(k)})" for k in sorted(set(mine) | set(theirs))
            if not k.startswith(PREFILL_BLIND) and mine.get(k) != theirs.get(k)]


def prefill_source(cfg: TrainConfig, source: Path, log=print) -> Path | None:
    """The finished screen whose prefill ``cfg``'s screen can take: ``source`` itself (an error if it differs beyond
    the world model's settings), or the first such screen in the directory ``source``, or None."""
    if (source / SCREEN).exists():
        if differences := prefill_differences(cfg, source):
            raise UserError(f"--prefill-from {source}: its prefill was collected with other settings: "
                            + ", ".join(differences))
        return source
    if not source.is_dir():
        raise UserError(f"--prefill-from {source}: neither a finished screen nor a directory of screens")
    for candidate in sorted(source.iterdir()):
        if (candidate / SCREEN).exists() and not prefill_differences(cfg, candidate):
            return candidate
    log(f"[screen] no finished screen in {source} shares this screen's prefill settings: collecting its own")
    return None


def copy_prefill(run: Run, source: Path) -> None:
    """Fill a new screen's replay with the prefill episodes of the finished screen ``source``, in order, logged as
    the screen would have logged its own."""
    for path in sorted((source / "episodes").glob("episode-*.npz")):
        if run.counters.env_steps >= run.cfg.prefill:
            break
        with np.load(path) as f:
            run.record({k: f[k] for k in f.files}, "prefill")
    run.checkpoint()


def held_out_episodes(env, agent: Dreamer, imaginer: Imaginer | None, cfg: TrainConfig,
                      episodes: int) -> list[dict[str, np.ndarray]]:
    """The screen's held-out episodes: ``episodes`` new episodes of the prefill's data policy (seeds of their
    own), with every candidate's view at the pool steps for an imagining config."""
    rng = np.random.default_rng([cfg.seed, 5])
    return [run_episode(env, agent, episode_seed(cfg.seed, k, "screen"), "prefill", rng, imaginer,
                        pool=imaginer is not None, prefill=cfg.prefill_spec, executed=cfg.executed_actions)
            for k in range(episodes)]


def target_visibility(imaginer: Imaginer, episodes: list[dict[str, np.ndarray]], length: int) -> dict[str, float]:
    """Whether the information score (``agent.viewpoint.score=kl``) of the warmed-up world model prefers the views
    that see the task's target, on the pool states of ``episodes`` (every ``pool_stride``-th step whose window
    fits): how often its top candidate sees it, against a uniform choice, the best fixed candidate and the best
    candidate of each state; {} where the episodes record no visibility."""
    probe = Probe.choose(episodes, length, sum(len(e.get("pool_t", ())) for e in episodes), np.random.default_rng(0))
    if probe is None or probe.visible is None:
        return {}
    _, scores = probe.candidate_scores(imaginer, episodes, length)
    seen = probe.visible.astype(np.float64)  # (S, N)
    top = scores["kl"].float().cpu().numpy().argmax(-1)
    return {"kl_top_sees": float(seen[np.arange(len(seen)), top].mean()), "uniform_sees": float(seen.mean()),
            "best_fixed_sees": float(seen.mean(0).max()), "best_per_state_sees": float(seen.max(1).mean()),
            "target_states": len(seen)}


def screen(run_dir: str | Path, cfg: TrainConfig, episodes: int = 4, log=print,
           prefill_from: str | Path | None = None) -> dict:
    """The screen of ``cfg`` in ``run_dir``: its prefill (or, with ``prefill_from``, that of a finished screen of
    the same settings but the world model's: ``prefill_source``), its ``model_warmup`` updates, and the scores of the
    warmed-up world model on ``episodes`` held-out prefill episodes (written to ``run_dir``/screen.json)."""
    out = Path(run_dir) / SCREEN
    if out.exists():
        return json.loads(out.read_text())
    if cfg.prefill <= 0 or cfg.model_warmup <= 0:
        raise UserError(f"the screen needs prefill > 0 and model_warmup > 0 (got {cfg.prefill}, {cfg.model_warmup})")
    if episodes <= 0:
        raise UserError(f"--episodes {episodes}: must be positive")
    cfg.steps = cfg.prefill  # a run that stops after its prefill and warm-up
    run = Run(run_dir, cfg, log)
    try:
        c = run.counters
        source = prefill_source(cfg, Path(prefill_from), log) if prefill_from and not c.episodes else None
        if source is not None:
            copy_prefill(run, source)
            log(f"[screen] prefill: {c.episodes} episodes ({c.env_steps:,} env steps) copied from {source}")
        while c.env_steps < cfg.prefill:  # value learning's pools are not needed before behaviour learning
            run.collect("prefill", pool=False)
            run.checkpoint()
            log(f"[screen] prefill: env step {c.env_steps:,}/{cfg.prefill:,}")
        run.warm_up()
        held_out = held_out_episodes(run.env, run.agent, run.imaginer, cfg, episodes)
        scores = score_episodes(run.agent, held_out, cfg.batch_length)
        views = [v.name for v in run.env.viewpoints] + (["imagined"] if cfg.imagines else [])
        result = {
            "kl": float(scores["kl"].mean()),
            "image_loss": {v: float(x) for v, x in zip(views, scores["image_loss"].mean(0), strict=True)},
            "reward_loss": float(scores["reward_loss"].mean()),
            "kl_ci95": 1.96 * float(scores["kl"].std() / np.sqrt(len(scores["kl"]))),  # steps are correlated: a floor
            "held_out_episodes": episodes, "held_out_steps": len(scores["kl"]),
            "env_steps": c.env_steps, "updates": c.updates, "wall_min": round(run.wall_s / 60, 1),
        } | (target_visibility(run.imaginer, held_out, cfg.batch_length) if run.imaginer is not None else {})
    finally:
        run.close()
    out.write_text(json.dumps(result, indent=2))
    losses = ", ".join(f"{v} {x:.1f}" for v, x in result["image_loss"].items())
    log(f"[screen] {run_dir}: KL {result['kl']:.2f} nats, image loss {losses}, reward loss {result['reward_loss']:.3f}")
    return result


# The command line: ``viewimag screen``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_train_arguments(p, "screen directory (default: runs/screen/<preset>-seed<seed>)")
    p.add_argument("--episodes", type=int, default=4, help="held-out prefill episodes scored")
    p.add_argument("--prefill-from", metavar="DIR", help="a finished screen, or a directory of screens: take the "
                   "prefill of one whose settings differ only in agent.model.* instead of collecting it")


def main(args: argparse.Namespace) -> None:
    cfg = train_config(args)
    screen(args.run or f"runs/screen/{args.preset}-seed{cfg.seed}", cfg, args.episodes,
           log=functools.partial(print, flush=True), prefill_from=args.prefill_from)
