"""Record multi-view episodes with a policy, in parallel workers, safe to interrupt and resume.

Each worker writes every finished episode to its own file in ``<out>.partial/`` (atomically:
written under a temporary name, then renamed). When all episodes are there they are packed into
the single file ``<out>``, again atomically. Killed at any moment, a collection keeps every whole
episode, and ``--resume`` continues where it stopped.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

from viewimag.config import add_flags, flat, from_args, with_added_defaults
from viewimag.envs import dataset as ds
from viewimag.envs.cameras import CONVENTION
from viewimag.envs.policies import POLICIES, make_policy
from viewimag.envs.tasks import EnvConfig, ViewEnv, resolve_views
from viewimag.errors import UserError


@dataclass
class CollectConfig:
    out: str
    episodes: int = 10
    workers: int = 2
    seed: int = 0
    policy: str = "random"  # random, expert (scripted, reads the simulator state) or mixed
    noise: float = 0.1  # std of the expert's action noise (mixed: the mean of its per-episode std)
    depth: str = ""  # comma-separated names of the viewpoints whose depth images are recorded too
    every: int = 1  # record the observation (images, proprio, state, depth) of every k-th agent step only
    resume: bool = False

    def validate(self) -> None:
        if self.episodes <= 0:
            raise UserError(f"episodes must be a positive integer (got {self.episodes})")
        if self.workers <= 0:
            raise UserError(f"workers must be a positive integer (got {self.workers})")
        if self.every <= 0:
            raise UserError(f"every must be a positive integer (got {self.every})")
        if self.noise < 0:
            raise UserError(f"noise must be >= 0 (got {self.noise})")
        if self.policy not in POLICIES:
            raise UserError(f"unknown policy '{self.policy}'; valid: {', '.join(POLICIES)}")


def episode_seed(seed: int, k: int, stream: str = "train") -> int:
    """Episode k's seed in one of the run's named streams: the same whether it is collected first, last,
    or after a resume, and never one of another stream's."""
    return int(np.random.SeedSequence([seed, SEED_STREAMS[stream] + k]).generate_state(1)[0])


# Disjoint ranges of episode indices, one per use of a run's episodes: training (and collection), the
# tests during training, eval, saliency and visibility.
SEED_STREAMS = {"train": 0, "test": 2**31, "eval": 2 * 2**31, "saliency": 3 * 2**31, "visibility": 4 * 2**31,
                "screen": 5 * 2**31}


def depth_names(cfg: CollectConfig, view_names: list[str]) -> list[str]:
    """The viewpoints whose depth ``cfg`` records, checked against the collection's viewpoints."""
    names = [n for n in cfg.depth.split(",") if n]
    unknown = [n for n in names if n not in view_names]
    if unknown:
        raise UserError(f"--depth names viewpoints {unknown} that this collection does not render; "
                        f"valid: {', '.join(view_names)}")
    return names


def record_episode(env: ViewEnv, policy_name: str, seed: int, noise: float = 0.0,
                depth_views: list[int] = (), every: int = 1) -> ds.Episode:
    """One episode; ``depth_views``: indices of the viewpoints whose depth is recorded too. With
    ``every`` k > 1 only the observations of agent steps 0, k, 2k, ... are rendered and recorded
    (``Episode.frames``); actions, rewards and success are kept for every step."""
    policy = make_policy(policy_name, env, np.random.default_rng(seed), noise)
    obs, _ = env.reset(seed=seed)
    c2w, K = env.cameras()

    def depth() -> np.ndarray:
        return np.stack([env.renderer.depth(env.data, env.viewpoints[i]) for i in depth_views]).astype(np.float16)

    images, proprio, states, frames = [obs["images"]], [obs["proprio"]], [env.state()], [0]
    depths = [depth()] if depth_views else []
    actions, rewards, success = [], [], []
    truncated = False
    while not truncated:
        action = policy(obs)
        record = (len(actions) + 1) % every == 0
        obs, reward, _, truncated, info = env.step(action, render=record)
        if record:
            images.append(obs["images"])
            proprio.append(obs["proprio"])
            states.append(env.state())
            frames.append(len(actions) + 1)
            if depth_views:
                depths.append(depth())
        actions.append(action)
        rewards.append(reward)
        success.append(info["success"])
    return ds.Episode(
        images=np.stack(images), actions=np.asarray(actions, np.float32), rewards=np.asarray(rewards, np.float32),
        success=np.asarray(success, bool), proprio=np.stack(proprio), states=np.stack(states),
        c2w=c2w, intrinsics=K, model_xml=env.episode_xml(), seed=seed, depth=np.stack(depths) if depths else None,
        frames=np.asarray(frames, np.int32) if every > 1 else None,
    )


def file_attrs(env_cfg: EnvConfig, cfg: CollectConfig) -> dict:
    """The dataset's file attributes that do not need a live environment."""
    views = resolve_views(env_cfg.views, env_cfg.task)
    names = [v.name for v in views]
    depth = depth_names(cfg, names)
    return {
        "format": ds.FORMAT, "version": ds.VERSION, "task": env_cfg.task,
        "viewpoint_names": names, "viewpoints": [asdict(v) for v in views],
        "image_size": [env_cfg.image_size, env_cfg.image_size], "camera_convention": CONVENTION,
        "env_config": asdict(env_cfg), "policy": cfg.policy, "seed": cfg.seed,
    } | ({"noise": cfg.noise} if cfg.policy != "random" else {}) | ({"depth_views": depth} if depth else {}) \
        | ({"frame_every": cfg.every} if cfg.every > 1 else {})


# -- worker side ---------------------------------------------------------------------------
_worker: dict = {}


def _die_with_parent(parent: int) -> None:
    """Linux: a worker whose collection was killed (even with kill -9) must not run on as an orphan."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


def _init_worker(env_cfg: EnvConfig, cfg: CollectConfig, staging: str, threads: int, parent: int = 0) -> None:
    if parent:
        _die_with_parent(parent)
    os.environ.setdefault("LP_NUM_THREADS", str(threads))  # Mesa's rasterizer threads per worker
    env = ViewEnv(env_cfg)
    attrs = {**file_attrs(env_cfg, cfg), "state_layout": env.state_layout()}
    depth = [attrs["viewpoint_names"].index(n) for n in attrs.get("depth_views", [])]
    _worker.update(env=env, cfg=cfg, staging=Path(staging), attrs=attrs, depth=depth)


def _collect_one(k: int) -> tuple[int, int, float, bool, float]:
    start = time.perf_counter()
    cfg = _worker["cfg"]
    episode = record_episode(_worker["env"], cfg.policy, episode_seed(cfg.seed, k), cfg.noise, _worker["depth"],
                             cfg.every)
    ds.write_episode_file(_worker["staging"] / f"{ds.episode_key(k)}.h5", k, episode, _worker["attrs"])
    return k, len(episode.actions), float(episode.rewards.sum()), bool(episode.success.any()), \
        time.perf_counter() - start


# -- main side -----------------------------------------------------------------------------
def _done_episodes(path: Path, expected: dict) -> set[int]:
    """Episode indices already in a dataset or episode file, after checking it matches this run."""
    try:
        with h5py.File(path, "r") as f:
            attrs = ds.read_attrs(f)
            for key, value in json.loads(json.dumps(expected)).items():
                have = attrs.get(key)
                if key == "env_config" and isinstance(have, dict):
                    have, value = with_added_defaults(flat(have), flat(value), flat(EnvConfig())), flat(value)
                if have != value:
                    raise UserError(f"{path}: was collected with {key}={have!r}, this run has {value!r}; "
                                    "use the same settings to resume, or another --out")
            have, want = attrs.get("frame_every", 1), expected.get("frame_every", 1)
            if have != want:
                raise UserError(f"{path}: was collected with --every {have}, this run has --every {want}; "
                                "use the same settings to resume, or another --out")
            return {int(k.split("_")[1]) for k in f if k.startswith("episode_")}
    except OSError as e:
        raise UserError(f"{path}: not a readable HDF5 file ({e}); remove it to start again") from None


def collect(env_cfg: EnvConfig, cfg: CollectConfig, log: Callable[[str], None] = print) -> Path:
    """Collect ``cfg.episodes`` episodes into ``cfg.out``; returns the path of the packed file."""
    env_cfg.validate()
    cfg.validate()
    out = Path(cfg.out)
    staging = out.with_name(out.name + ".partial")
    if out.exists() and not cfg.resume:
        raise UserError(f"{out} exists; pass --resume to add episodes to it, or choose another --out")
    if staging.exists() and not cfg.resume:
        raise UserError(f"an interrupted collection is in {staging}; pass --resume to continue it")
    expected = file_attrs(env_cfg, cfg)
    expected = {k: v for k, v in expected.items() if k not in ("viewpoints", "camera_convention")}
    done = _done_episodes(out, expected) if out.exists() else set()
    staging.mkdir(parents=True, exist_ok=True)
    for stale in staging.glob(".*.tmp"):
        stale.unlink()
    parts = sorted(staging.glob("episode_*.h5"))
    for part in parts:
        done |= _done_episodes(part, expected)
    todo = [k for k in range(cfg.episodes) if k not in done]
    workers = min(cfg.workers, max(1, len(todo)))
    log(f"collect: {env_cfg.task}, {len(expected['viewpoint_names'])} views, {cfg.episodes} episodes "
        f"({len(done)} already done), {workers} worker(s) -> {out}")

    start, finished = time.perf_counter(), 0
    threads = max(1, (os.cpu_count() or 1) // workers)

    def report(result: tuple[int, int, float, bool, float]) -> None:
        nonlocal finished
        finished += 1
        k, steps, ret, success, secs = result
        rate = (time.perf_counter() - start) / finished
        log(f"  episode {k}: {steps} steps, return {ret:.2f}, success {success}, {secs:.1f} s | "
            f"{len(done) + finished}/{cfg.episodes} done, ETA {rate * (len(todo) - finished):.0f} s")

    if todo and workers == 1:
        _init_worker(env_cfg, cfg, str(staging), threads)
        try:
            for k in todo:
                report(_collect_one(k))
        finally:
            _worker.pop("env").close()
    elif todo:
        ctx = mp.get_context("spawn")  # GL contexts do not survive fork
        with ctx.Pool(workers, _init_worker, (env_cfg, cfg, str(staging), threads, os.getpid())) as pool:
            for result in pool.imap_unordered(_collect_one, todo):
                report(result)

    parts = sorted(staging.glob("episode_*.h5"))
    if parts:
        with h5py.File(parts[0], "r") as f:
            state_layout = ds.read_attrs(f)["state_layout"]
        ds.pack(out, parts, {**file_attrs(env_cfg, cfg), "state_layout": state_layout})
    shutil.rmtree(staging)
    log(f"collect: wrote {out} ({cfg.episodes} episodes, {out.stat().st_size / 2**20:.1f} MiB)")
    return out


def interrupted_message(cfg: CollectConfig) -> str:
    staging = Path(cfg.out).with_name(Path(cfg.out).name + ".partial")
    kept = len(list(staging.glob("episode_*.h5"))) if staging.exists() else 0
    return f"interrupted: {kept} whole episode(s) kept in {staging}; rerun the same command with --resume"


# The command line: ``viewimag collect``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_flags(p.add_argument_group("environment"), EnvConfig)
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default="random", help="random, expert (scripted: Lift, Door) or mixed (expert "
                   "with random actions mixed in; covers the whole task)")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's action noise (default: 0.1)")
    p.add_argument("--depth", default="", help="comma-separated viewpoints whose depth images are recorded too "
                   "(e.g. front: train-nerf's depth_weight supervises with them)")
    p.add_argument("--every", type=int, default=1, help="render and record the observation of every k-th step "
                   "only (default: 1): k times the episodes, so more varied states, for the same rendering time")
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection or add episodes")


def main(args: argparse.Namespace) -> None:
    cfg = CollectConfig(out=args.out, episodes=args.episodes, workers=args.workers, seed=args.seed,
                        policy=args.policy, noise=args.noise, depth=args.depth, every=args.every, resume=args.resume)
    try:
        env_cfg = from_args(EnvConfig, args)
        env_cfg.validate()
        collect(env_cfg, cfg, log=functools.partial(print, flush=True))
    except KeyboardInterrupt:
        print(interrupted_message(cfg), file=sys.stderr)
        sys.exit(130)
