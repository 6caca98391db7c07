"""A run directory on disk: its counters and checkpoint, policy exports and snapshots, the agent restored from
them, the lock that keeps one trainer per directory, and opening a run for analysis."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import torch
import yaml

from viewimag.agent.dreamer import Dreamer
from viewimag.config import check_unchanged, from_dict
from viewimag.envs.tasks import ViewEnv
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed
from viewimag.run.episode import run_episode
from viewimag.run.imagine import Imaginer
from viewimag.run.presets import TrainConfig
from viewimag.synthesis.base import make_synthesizer

DONE = "done.json"  # written when a run reaches its ``steps``
RESUMABLE_CHANGES = ("steps", "test_episodes", "agent.device", "agent.compile", "snapshots")  # may differ on resume
SNAPSHOTS = "snapshots"  # the run's folder of the agent's weights at each test (with ``snapshots``)


@dataclass
class Counters:
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    trained_until: int = -1  # env step up to which training was done (-1: not started)
    tests: int = 0
    next_test: int = 0


def check_resumable(run: Path, cfg: TrainConfig) -> None:
    path = run / "config.yaml"
    if not path.exists():
        return
    try:
        saved = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise UserError(f"{path}: unreadable ({e})") from None
    check_unchanged(saved, cfg, RESUMABLE_CHANGES, str(run))


# What an exported policy leaves out: the parts only training reads (the decoders, the reward head, the target
# critic). The critic stays: `viewpoints` shows its value of every candidate.
TRAINING_ONLY = ("wm.decoder.", "wm.proprio_decoder.", "wm.reward.", "ac.target.")
KINDS = ("viewimag-dreamer", "viewimag-policy")  # a training checkpoint; a policy export (acting only)


def load_checkpoint(path: Path, kinds: tuple[str, ...] = KINDS) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001  (any unpickling failure means the same thing here)
        raise UserError(f"{path}: corrupt or unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("kind") not in KINDS:
        raise UserError(f"{path}: not a viewimag agent checkpoint")
    if state["kind"] not in kinds:
        raise UserError(f"{path}: an exported policy (viewimag export), which acts but cannot be trained on; "
                        "train in another --run directory")
    return state


def export_policy(run: str | Path, out: str | Path) -> Path:
    """A run's acting weights (its checkpoint without ``TRAINING_ONLY``, optimizers, RNGs and replay) with its
    config, as a run directory that ``eval``, ``viewpoints`` and ``saliency`` take."""
    run, out = Path(run), Path(out)
    _, state = load_run(run)
    if state["kind"] != "viewimag-dreamer":
        raise UserError(f"{run}: already an exported policy")
    out.mkdir(parents=True, exist_ok=True)
    weights = {k: v for k, v in state["agent"].items() if not k.startswith(TRAINING_ONLY)}
    torch.save({"kind": "viewimag-policy", "config": state["config"], "agent": weights, "counters": state["counters"],
                "source": {"run": str(run), **(json.loads((run / DONE).read_text()) if (run / DONE).exists() else {})}},
               out / "checkpoint.pt")
    (out / "config.yaml").write_text((run / "config.yaml").read_text())
    return out / "checkpoint.pt"


def snapshot_path(run: Path, env_steps: int) -> Path:
    return run / SNAPSHOTS / f"agent-{env_steps:08d}.pt"


def save_snapshot(run: Path, cfg: TrainConfig, agent: Dreamer, counters: Counters) -> Path:
    """The agent's whole weights at this test as a policy file that ``open_run(run, snapshot=STEP)`` loads."""
    path = snapshot_path(run, counters.env_steps)
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"kind": "viewimag-policy", "config": dataclasses.asdict(cfg), "agent": agent.state_dict(),
                "counters": dataclasses.asdict(counters), "source": {"run": str(run), "snapshot": counters.env_steps}},
               tmp)
    tmp.replace(path)
    return path


def snapshots(run: str | Path) -> list[int]:
    """The env steps at which a run kept a snapshot of its agent."""
    return sorted(int(p.stem.split("-")[1]) for p in (Path(run) / SNAPSHOTS).glob("agent-*.pt"))


def load_run(run: str | Path, snapshot: int | None = None) -> tuple[TrainConfig, dict]:
    """The config and checkpoint of a run directory (for eval and analysis); with ``snapshot``, the agent it kept
    at that env step instead of its last checkpoint."""
    run = Path(run)
    if not (run / "config.yaml").exists() or not (run / "checkpoint.pt").exists():
        raise UserError(f"{run}: not a training run directory (no config.yaml and checkpoint.pt)")
    cfg = from_dict(TrainConfig, yaml.safe_load((run / "config.yaml").read_text()))
    if snapshot is None:
        return cfg, load_checkpoint(run / "checkpoint.pt")
    path = snapshot_path(run, snapshot)
    if not path.exists():
        kept = ", ".join(f"{s:,}" for s in snapshots(run)) or "none (train with snapshots=true)"
        raise UserError(f"{run}: no snapshot at env step {snapshot:,}; kept: {kept}")
    return cfg, load_checkpoint(path, ("viewimag-policy",))


def build_agent(cfg: TrainConfig, env: ViewEnv) -> tuple[Dreamer, Imaginer | None]:
    """The agent for a config, and its imaginer for view-imagination runs."""
    views = len(env.viewpoints) + (1 if cfg.imagines else 0)
    candidates = cfg.candidates()
    agent = Dreamer(views, env.action_dim, cfg.agent, len(candidates), env.proprio_dim)
    return agent, Imaginer(env, agent, candidates, cfg.synthesis) if cfg.imagines else None


def check_imagination(cfg: TrainConfig) -> None:
    """A UserError, before anything runs, where the config's synthesizer cannot imagine its candidates
    (a NeRF of another task or not trained on them); the run's Imaginer checks the same."""
    if cfg.imagines:
        candidates = cfg.candidates()
        make_synthesizer(cfg.synthesis).check(cfg.env.task, candidates)


def restore_agent(agent: Dreamer, state: dict, path: Path) -> None:
    """The agent's weights (and optimizers' states, from a training checkpoint) as saved."""
    try:
        if state["kind"] == "viewimag-policy":
            missing, unexpected = agent.load_state_dict(state["agent"], strict=False)
            if unexpected or any(not k.startswith(TRAINING_ONLY) for k in missing):
                raise RuntimeError(f"missing {missing[:3]}, unexpected {unexpected[:3]}")
            return
        agent.load_state_dict(state["agent"])
        for name, opt in agent.optimizers().items():
            opt.load_state_dict(state["optim"][name])
    except (KeyError, RuntimeError, ValueError) as e:
        raise UserError(f"{path}: does not fit this agent's architecture ({str(e).splitlines()[0]})") from None


def _take_lock(directory: Path) -> tuple[IO[str] | None, str]:
    """The run lock's file, locked, and ""; or None and the pid its holder wrote, if another process holds it."""
    import fcntl

    f = open(directory / "train.lock", "a+")  # noqa: SIM115  (held open: the lock lives with the file)
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        return None, holder
    return f, ""


def lock_run(directory: Path) -> IO[str]:
    """An exclusive lock on a run directory for this process's life (released when it exits, however):
    a second ``train`` on the same directory (two sweeps of one grid, say) is refused, not interleaved."""
    f, holder = _take_lock(directory)
    if f is None:
        raise UserError(f"{directory}: another viewimag train is running in this directory "
                        f"(pid {holder}); wait for it or choose another --run")
    f.truncate(0)
    f.write(str(os.getpid()))
    f.flush()
    return f


def lock_holder(directory: Path) -> str | None:
    """The pid of the process training in ``directory`` now (it holds the run lock), else None; keeps no lock."""
    if not (directory / "train.lock").exists():
        return None
    f, holder = _take_lock(directory)
    if f is None:
        return holder
    f.close()
    return None


def open_run(run_dir: str | Path, snapshot: int | None = None,
             ) -> tuple[TrainConfig, dict, ViewEnv, Dreamer, Imaginer | None]:
    """A run's config and checkpoint (or its ``snapshot`` at that env step), a fresh environment and the restored
    agent (for eval and analysis); the caller closes the environment."""
    cfg, state = load_run(run_dir, snapshot)
    env = ViewEnv(cfg.env)
    try:
        agent, imaginer = build_agent(cfg, env)
        restore_agent(agent, state, Path(run_dir) / "checkpoint.pt")
    except BaseException:
        env.close()
        raise
    torch.manual_seed(cfg.seed)  # the posterior's samples: every process that opens the run acts alike
    return cfg, state, env, agent, imaginer


def greedy_episode(run_dir: str | Path, seed: int):
    """A run's agent, imaginer and config with one episode of its deterministic actor (the analysis
    episode ``seed``), and what pictures of it need: the real camera's intrinsics, the episode's MJCF and
    the run's env steps."""
    cfg, state, env, agent, imaginer = open_run(run_dir)
    try:
        episode = run_episode(env, agent, episode_seed(cfg.seed, seed, "saliency"), "greedy",
                              np.random.default_rng(seed), imaginer, executed=cfg.executed_actions)
        extra = {"real_K": env.cameras()[1][0], "xml": env.episode_xml(), "env_steps": state["counters"]["env_steps"]}
    finally:
        env.close()
    return agent, imaginer, cfg, episode, extra


# The command line: ``viewimag export``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", help="run directory of viewimag train")
    p.add_argument("--nerf", help="a NeRF checkpoint (nerf.pt of train-nerf)")
    p.add_argument("--out", required=True, help="directory for config.yaml and checkpoint.pt; with --nerf, a .pt file")


def main(args: argparse.Namespace) -> None:
    if (args.run is None) == (args.nerf is None):
        raise UserError("export takes one of --run (a training run) and --nerf (a NeRF checkpoint)")
    if args.nerf:
        from viewimag.synthesis.nerf.checkpoint import export_half

        path = export_half(args.nerf, args.out)
        print(f"{path} ({path.stat().st_size / 1e6:.1f} MB, fp16 weights): train takes synthesis.checkpoint={path}")
        return
    path = export_policy(args.run, args.out)
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB): eval, viewpoints and saliency take --run {args.out}")
