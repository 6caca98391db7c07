"""The DreamerV1 training loop (CleanRL-style, top to bottom): prefill the replay buffer with
random episodes, then alternate collecting episodes with the exploring actor and training
(``train_steps`` updates per ``train_every`` environment steps), testing the deterministic actor
every ``test_every`` steps.

Environment steps are control steps of the simulator (agent steps × action repeat), as in DreamerV1.
Updates run at episode ends, as many as the steps collected since the last training call for;
the run is checkpointed after every episode (model, optimizers, counters, random state, the list
of replayed episodes), so a run killed at any moment resumes by repeating the same command and
loses at most the episode in progress.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import yaml

from viewimag.device import cuda_rng_states, restore_cuda_rng, to_floats
from viewimag.envs.tasks import ViewEnv
from viewimag.run.checkpoint import (
    DONE,
    Counters,
    build_agent,
    check_resumable,
    load_checkpoint,
    lock_run,
    restore_agent,
    save_snapshot,
)
from viewimag.run.collect import episode_seed
from viewimag.run.episode import episode_frames, run_episode, save_gif, summary, viewpoint_stats
from viewimag.run.figures import filmstrip, plot_run
from viewimag.run.imagine import Probe
from viewimag.run.logger import RunLogger, record_start
from viewimag.run.presets import TrainConfig, add_train_arguments, train_config
from viewimag.run.process import release_freed_memory, rss_mb
from viewimag.run.replay import EpisodeReplay

PROBE_STATES = 64  # the probe set of value learning's diagnostics (run/imagine.py, Probe)
WARMUP_CHUNK = 100  # world-model warm-up updates between its checkpoints (and its progress lines)


class Run:
    """Everything a run holds on disk and restores on resume."""

    def __init__(self, directory: str | Path, cfg: TrainConfig, log=print):
        cfg.validate()
        self.dir, self.cfg, self.log = Path(directory), cfg, log
        check_resumable(self.dir, cfg)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.lock = lock_run(self.dir)
        try:
            self._open(log)
        except BaseException:
            self.lock.close()  # a run that failed to open holds no lock
            raise

    def _open(self, log) -> None:
        """Load the checkpoint (if any), build env, agent and replay, and restore them."""
        cfg = self.cfg
        self.ckpt = self.dir / "checkpoint.pt"
        state = load_checkpoint(self.ckpt, ("viewimag-dreamer",)) if self.ckpt.exists() else None

        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.batch_rng = np.random.default_rng([cfg.seed, 1])  # the replay batches' own stream (see batches)
        self.env = ViewEnv(cfg.env)
        self.agent, self.imaginer = build_agent(cfg, self.env)
        # The config keeps device and precision as asked (auto resolves anew wherever the run is loaded);
        # the first line says what they resolved to here.
        ran = f"# ran on {self.agent.device} in {self.agent.precision}\n"
        (self.dir / "config.yaml").write_text(ran + yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
        self.replay = EpisodeReplay(self.dir / "episodes")
        self.counters = Counters()
        if state is not None:
            restore_agent(self.agent, state, self.ckpt)
            self.counters = Counters(**state["counters"])
            self.rng.bit_generator.state = state["rng"]["numpy"]
            if "batches" in state["rng"]:
                self.batch_rng.bit_generator.state = state["rng"]["batches"]
            torch.set_rng_state(state["rng"]["torch"])
            restore_cuda_rng(state["rng"].get("cuda", []))
            self.replay.restore(state["episodes"])
            self.trim_pools()
            log(f"[train] resumed {self.dir} at env step {self.counters.env_steps:,} "
                f"({len(self.replay)} episodes, {self.counters.updates:,} updates)")
        else:
            self.replay.restore([])
        self.probe = Probe.load(self.dir) if self.agent.viewpoint is not None else None
        if self.probe is not None and state is not None:
            self.probe.last_argmax = state.get("probe_argmax")
        self.logger = RunLogger(self.dir, self.counters.env_steps if state else None,
                                resume_rows=state.get("metrics_rows") if state else None)
        self.wall_s = state.get("wall_s", 0.0) if state else 0.0  # seconds in the training loop, resumes included
        self.clock = time.time()  # where wall_s was last brought up to date
        gl = self.env.renderer.gl_renderer()
        compiled = "; the world model's loss compiles at the first update (minutes)" if self.cfg.agent.compile else ""
        log(f"[train] agent on {self.agent.device} in {self.agent.precision}{compiled}; rendering with {gl}")
        # where this process's rows of metrics.jsonl begin: `viewimag memory` splits a run's memory by process
        record_start(self.dir, env_steps=self.counters.env_steps, updates=self.counters.updates,
                     metrics_rows=self.logger.rows, device=str(self.agent.device), precision=self.agent.precision,
                     gl=gl)

    def checkpoint(self) -> None:
        now = time.time()
        self.wall_s, self.clock = self.wall_s + now - self.clock, now
        state = {
            "kind": "viewimag-dreamer",
            "config": dataclasses.asdict(self.cfg),
            "agent": self.agent.state_dict(),
            "optim": {name: opt.state_dict() for name, opt in self.agent.optimizers().items()},
            "counters": dataclasses.asdict(self.counters),
            "rng": {"numpy": self.rng.bit_generator.state, "batches": self.batch_rng.bit_generator.state,
                    "torch": torch.get_rng_state(),
                    "cuda": cuda_rng_states()},
            "episodes": list(self.replay.names),
            "wall_s": self.wall_s,
            "metrics_rows": self.logger.rows,  # the warm-up's checkpoints share an env step: cut by row on resume
            "probe_argmax": None if self.probe is None else self.probe.last_argmax,
        }
        tmp = self.ckpt.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(self.ckpt)

    def trim_pools(self) -> None:
        """Keep the value-learning pools of the latest ``pool_episodes`` episodes in memory (files keep all)."""
        for episode in self.replay.episodes[:-self.cfg.agent.viewpoint.pool_episodes]:
            episode.pop("pool_images", None)

    def prefill_episodes(self) -> int:
        """How many of the replay's first episodes the prefill collected (episodes are stored in order)."""
        steps = np.cumsum([(len(e["reward"]) - 1) * self.cfg.env.action_repeat for e in self.replay.episodes])
        return int(np.searchsorted(steps, self.cfg.prefill) + 1) if len(steps) else 0

    def draw(self) -> tuple[dict[str, np.ndarray], dict[str, torch.Tensor]]:
        """A replay batch: the sampled arrays and their tensors on the agent's device."""
        cfg = self.cfg
        kept = (self.prefill_episodes(), round(cfg.prefill_share * cfg.batch_size)) if cfg.prefill_share else (0, 0)
        sample = self.replay.sample(cfg.batch_size, cfg.batch_length, self.batch_rng, kept)
        return sample, self.agent.to_device({k: sample[k] for k in self.agent.batch_keys})

    def batches(self, updates: int):
        """The batches of a training phase. On a GPU each is sampled and copied while the update before it
        runs; from their own random stream, so that a phase draws the same batches either way."""
        if self.agent.device.type != "cuda":
            for _ in range(updates):
                yield self.draw()
            return
        with ThreadPoolExecutor(1) as pool:
            ahead = pool.submit(self.draw)
            for i in range(updates):
                drawn = ahead.result()
                if i + 1 < updates:  # never past the phase: a checkpoint follows it
                    ahead = pool.submit(self.draw)
                yield drawn

    def update(self, drawn: tuple[dict, dict], behavior: bool = True) -> dict[str, float]:
        """One training update on a drawn batch: world model and (with ``behavior``) actor-critic and, for
        vi-learn, value learning."""
        sample, batch = drawn
        metrics, post = self.agent.update(batch, behavior)
        if self.agent.viewpoint is not None and behavior:
            t0 = time.perf_counter()
            pool = self.imaginer.pool_of_batch(sample, self.replay.episodes, self.cfg.batch_length)
            metrics |= to_floats(self.imaginer.value_learning(batch, post, pool, self.rng) or {})
            metrics["time/value_s"] = time.perf_counter() - t0
        return metrics

    def score_probe(self) -> dict[str, float]:
        """The probe set's metrics (``Probe``), choosing and saving the set at the first behaviour phase."""
        if self.probe is None:
            rng = np.random.default_rng([self.cfg.seed, 2])  # its own stream: the run's others are untouched
            self.probe = Probe.choose(self.replay.episodes, self.cfg.batch_length, PROBE_STATES, rng)
            if self.probe is None:
                return {}
            self.probe.save(self.dir)
        return self.probe.score(self.imaginer, self.replay.episodes, self.cfg.batch_length)

    def memory(self) -> dict[str, float]:
        """The process's resident memory and the replay's share of it: the rest should stay flat. Freed memory
        is released first (tens of milliseconds, every 100 updates or fewer), so that RSS counts live data."""
        release_freed_memory()
        return {"system/rss_mb": rss_mb(), "system/replay_mb": self.replay.megabytes}

    def train_phase(self, updates: int, behavior: bool = True) -> None:
        sums: dict[str, float] = defaultdict(float)
        counts: dict[str, int] = defaultdict(int)  # value learning reports only on updates with pool states
        for drawn in self.batches(updates):
            for k, v in self.update(drawn, behavior).items():
                sums[k] += v
                counts[k] += 1
        self.counters.updates += updates
        means = {k: v / counts[k] for k, v in sums.items()}
        if behavior and self.probe is not None:
            means |= self.score_probe()
        self.logger.scalars(self.counters.env_steps, means | {"train/updates": self.counters.updates,
                                                              **self.memory()})
        if means.get("behavior/value_max", 0.0) > means.get("behavior/value_bound", math.inf):
            self.log(f"[train] warning: the critic's largest value {means['behavior/value_max']:.1f} exceeds "
                     f"{means['behavior/value_bound']:.1f}, the most the imagined rewards allow (max r / (1 - γ)): "
                     "it extrapolates, and the actor may follow it")

    def warm_up(self) -> None:
        """The world-model-only updates before behaviour learning, ``WARMUP_CHUNK`` at a time, each chunk
        checkpointed: a run stopped in the warm-up resumes from its last chunk. Until the warm-up is done
        the counters' updates are all warm-up updates."""
        c, total = self.counters, self.cfg.model_warmup
        while c.updates < total:
            self.log(f"[train] world-model warm-up: update {c.updates:,}/{total:,}")
            self.train_phase(min(WARMUP_CHUNK, total - c.updates), behavior=False)
            self.checkpoint()

    def test_phase(self) -> None:
        c = self.counters
        returns, successes, blocked = [], [], []
        for k in range(self.cfg.test_episodes):
            seed = episode_seed(self.cfg.seed, c.tests * self.cfg.test_episodes + k, "test")
            episode = run_episode(self.env, self.agent, seed, "greedy", self.rng, self.imaginer,
                                  executed=self.cfg.executed_actions)
            ret, success = summary(episode)
            returns.append(ret)
            successes.append(success)
            blocked.append(episode["blocked"][1:].mean())
            if k == 0:
                save_gif(episode_frames(episode, self.imaginer), self.dir / "videos" / f"test-{c.env_steps:08d}.gif")
        c.tests += 1
        if self.cfg.snapshots:
            save_snapshot(self.dir, self.cfg, self.agent, c)
        self.logger.scalars(c.env_steps, {"test/return": float(np.mean(returns)),
                                          "test/return_std": float(np.std(returns)),
                                          "test/success": float(np.mean(successes)),
                                          "test/hand_blocked": float(np.mean(blocked))})
        if len(self.replay):
            batch = self.replay.sample(4, min(self.cfg.batch_length, 30), self.rng)
            true, pred = self.agent.open_loop(self.agent.to_device({k: batch[k] for k in self.agent.batch_keys}))
            strip = filmstrip(true.cpu().numpy(), pred.cpu().numpy())
            self.logger.image(c.env_steps, "openloop/true_pred_error", strip)
        self.log(f"[train] test at env step {c.env_steps:,}: return {np.mean(returns):.1f} ± {np.std(returns):.1f}, "
                 f"success {np.mean(successes):.0%}")

    def learn(self) -> None:
        """The updates and the test due at the current env step (none before the prefill is collected)."""
        cfg, c = self.cfg, self.counters
        if not c.episodes or c.env_steps < cfg.prefill:
            return
        if c.trained_until < 0:  # pretraining on the prefill data, as DreamerV1
            self.warm_up()
            self.train_phase(cfg.train_steps)
            c.trained_until = c.env_steps
        due = (c.env_steps - c.trained_until) // cfg.train_every
        if due:
            self.train_phase(due * cfg.train_steps)
            c.trained_until += due * cfg.train_every
        if c.env_steps >= c.next_test:
            self.test_phase()
            c.next_test = c.env_steps + cfg.test_every
            plot_run(self.dir, self.logger.read(), cfg.prefill_policy)

    def collect(self, mode: str, pool: bool) -> float:
        """One more episode of ``mode`` (prefill or explore) into the replay, logged; its return."""
        cfg, c = self.cfg, self.counters
        episode = run_episode(self.env, self.agent, episode_seed(cfg.seed, c.episodes), mode, self.rng,
                              self.imaginer, pool=pool, prefill=cfg.prefill_spec,
                              executed=cfg.executed_actions)
        return self.record(episode, mode)

    def record(self, episode: dict[str, np.ndarray], mode: str) -> float:
        """A collected episode of ``mode`` into the replay, counted and logged; its return."""
        cfg, c = self.cfg, self.counters
        self.replay.add(episode)
        self.trim_pools()
        c.episodes += 1
        c.env_steps += (len(episode["reward"]) - 1) * cfg.env.action_repeat
        ret, success = summary(episode)
        self.logger.scalars(c.env_steps, {"train/return": ret, "train/success": float(success),
                                          "train/prefill": float(mode == "prefill"),
                                          "train/hand_blocked": float(episode["blocked"][1:].mean())}
                            | viewpoint_stats(episode, self.imaginer))
        return ret

    def train(self) -> Path:
        cfg, c = self.cfg, self.counters
        start_time, start_steps = time.time(), c.env_steps
        self.clock = start_time
        self.learn()  # what a run stopped in its warm-up had left to do before its next episode; else nothing
        while c.env_steps < cfg.steps:
            mode = "prefill" if c.env_steps < cfg.prefill else "explore"
            ret = self.collect(mode, pool=self.agent.viewpoint is not None)
            self.learn()
            self.checkpoint()
            rate = (c.env_steps - start_steps) / max(time.time() - start_time, 1e-9)
            eta = (cfg.steps - c.env_steps) / max(rate, 1e-9)
            self.log(f"[train] env step {c.env_steps:,}/{cfg.steps:,} ({c.env_steps / cfg.steps:.0%}), "
                     f"episode {c.episodes} ({cfg.prefill_policy if mode == 'prefill' else mode}) return {ret:.1f}, "
                     f"{c.updates:,} updates, "
                     f"{rate:.1f} env steps/s, ETA {eta / 60:.0f} min")
        return self.dir

    def close(self) -> None:
        self.logger.close()
        self.env.close()
        self.lock.close()


def train(run_dir: str | Path, cfg: TrainConfig, log=print) -> Path:
    run = Run(run_dir, cfg, log)
    try:
        out = run.train()
        plot_run(run.dir, run.logger.read(), cfg.prefill_policy)
        (run.dir / DONE).write_text(json.dumps({"steps": cfg.steps, "env_steps": run.counters.env_steps,
                                                "wall_min": round(run.wall_s / 60, 1)}))
        return out
    finally:
        run.close()


# The command line: ``viewimag train``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_train_arguments(p, "run directory (default: runs/<preset>-seed<seed>); an existing one resumes")


def main(args: argparse.Namespace) -> None:
    cfg = train_config(args)
    run = args.run or f"runs/{args.preset}-seed{cfg.seed}"
    try:
        out = train(run, cfg, log=functools.partial(print, flush=True))
    except KeyboardInterrupt:
        print(f"viewimag train: interrupted; the same command resumes {run} from its last episode", file=sys.stderr)
        sys.exit(130)
    print(f"viewimag train: done; curve {out}/returns.png, logs {out}/metrics.jsonl and {out}/tb")
