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

import dataclasses
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml

from viewimag.agent.dreamer import AgentConfig, Dreamer
from viewimag.analysis.curves import filmstrip, return_curve
from viewimag.config import flat, from_dict
from viewimag.envs.tasks import EnvConfig, ViewEnv
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed
from viewimag.run.logger import RunLogger
from viewimag.run.replay import EpisodeReplay

TEST_SEED_OFFSET = 2**31  # test episode k has seed episode_seed(seed, TEST_SEED_OFFSET + k)
RESUMABLE_CHANGES = ("steps", "test_episodes", "agent.device")  # may differ when a run resumes


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    steps: int = 1_000_000  # environment steps of the run
    prefill: int = 5000  # environment steps of random episodes before training starts
    train_every: int = 1000
    train_steps: int = 100
    batch_size: int = 50
    batch_length: int = 50
    test_every: int = 10_000
    test_episodes: int = 3
    seed: int = 0

    def validate(self) -> None:
        self.env.validate()
        self.agent.validate()
        for key in ("steps", "train_every", "train_steps", "batch_size", "batch_length", "test_every",
                    "test_episodes"):
            if getattr(self, key) <= 0:
                raise UserError(f"{key}={getattr(self, key)}: must be positive")
        if self.prefill < 0:
            raise UserError(f"prefill={self.prefill}: must be >= 0")
        if self.batch_length > self.env.horizon // self.env.action_repeat + 1:
            raise UserError(f"batch_length={self.batch_length} is longer than an episode "
                            f"({self.env.horizon // self.env.action_repeat + 1} steps)")


# -- presets ------------------------------------------------------------------------------------
BASELINE_VIEWS = {"single-front": "front", "single-side": "side", "single-bird": "bird",
                  "multi-front-side": "front,side"}
# What the CPU presets change from the paper's DreamerV1 (everything else is the published value):
CPU_CHANGES = {
    "batch_size": 16, "batch_length": 32,  # 50 x 50 -> 16 x 32 sequences per update
    "agent.model.cnn_depth": 16,  # encoder/decoder channels 32 -> 16
    "agent.behavior.units": 200, "agent.model.reward_units": 200,  # MLP widths 400 -> 200
    "agent.precision": "bf16",
    "steps": 200_000,
    "test_every": 5000,  # a denser curve
}


def _preset(task: str, views: str, cpu: bool) -> TrainConfig:
    cfg = TrainConfig(env=EnvConfig(task=task, views=views))
    if cpu:
        from viewimag.config import apply_overrides

        apply_overrides(cfg, [f"{k}={v}" for k, v in CPU_CHANGES.items()])
    return cfg


PRESETS = {f"{task.lower()}-{name}{'-cpu' if cpu else ''}": (task, views, cpu)
           for task in ("Lift", "Door") for name, views in BASELINE_VIEWS.items() for cpu in (False, True)}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise UserError(f"unknown preset '{name}'; valid: {', '.join(PRESETS)}")
    return _preset(*PRESETS[name])


# -- episodes -----------------------------------------------------------------------------------
def run_episode(env: ViewEnv, agent: Dreamer, seed: int, mode: str,
                rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One episode with the ``random`` policy, the ``explore``-ing actor or the ``greedy`` one."""
    obs, info = env.reset(seed=seed)
    carry = agent.initial()
    zero = np.zeros(env.action_dim, np.float32)
    steps = defaultdict(list)

    def record(obs, action, reward, success):
        steps["images"].append(obs["images"])
        steps["c2w"].append(env.cameras()[0].astype(np.float32))
        steps["action"].append(action)
        steps["reward"].append(np.float32(reward))
        steps["success"].append(success)

    record(obs, zero, 0.0, info["success"])
    done = False
    while not done:
        if mode == "random":
            action = rng.uniform(-1, 1, env.action_dim).astype(np.float32)
        else:
            a, carry = agent.act(torch.from_numpy(steps["images"][-1][None]),
                                 torch.from_numpy(steps["c2w"][-1][None]), carry, explore=mode == "explore")
            action = a[0].float().cpu().numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        record(obs, action, reward, info["success"])
        done = terminated or truncated
    return {k: np.stack(v) for k, v in steps.items()}


def summary(episode: dict[str, np.ndarray]) -> tuple[float, bool]:
    return float(episode["reward"].sum()), bool(episode["success"].any())


def save_gif(frames: np.ndarray, path: Path, fps: int = 10) -> Path:
    """Frames (T, V, H, W, 3) uint8, the views side by side."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(np.concatenate(list(frames.transpose(1, 0, 2, 3, 4)), 2)), duration=1000 / fps, loop=0)
    return path


# -- the run directory --------------------------------------------------------------------------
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
        saved = flat(yaml.safe_load(path.read_text()))
    except yaml.YAMLError as e:
        raise UserError(f"{path}: unreadable ({e})") from None
    now = flat(cfg)
    changed = [k for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k) and k not in RESUMABLE_CHANGES]
    if changed:
        diffs = ", ".join(f"{k} (run: {saved.get(k)!r}, now: {now.get(k)!r})" for k in changed[:6])
        raise UserError(f"{run} holds a run with another config: {diffs}; resume it with its own config "
                        "or choose another --run directory")


def load_checkpoint(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001  (any unpickling failure means the same thing here)
        raise UserError(f"{path}: corrupt or unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("kind") != "viewimag-dreamer":
        raise UserError(f"{path}: not a viewimag agent checkpoint")
    return state


def load_run(run: str | Path) -> tuple[TrainConfig, dict]:
    """The config and checkpoint of a run directory (for eval and analysis)."""
    run = Path(run)
    if not (run / "config.yaml").exists() or not (run / "checkpoint.pt").exists():
        raise UserError(f"{run}: not a training run directory (no config.yaml and checkpoint.pt)")
    cfg = from_dict(TrainConfig, yaml.safe_load((run / "config.yaml").read_text()))
    return cfg, load_checkpoint(run / "checkpoint.pt")


def restore_agent(agent: Dreamer, state: dict, path: Path) -> None:
    try:
        agent.load_state_dict(state["agent"])
        agent.model_opt.load_state_dict(state["optim"]["model"])
        agent.ac.actor_opt.load_state_dict(state["optim"]["actor"])
        agent.ac.value_opt.load_state_dict(state["optim"]["value"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise UserError(f"{path}: does not fit this agent's architecture ({str(e).splitlines()[0]})") from None


class Run:
    """Everything a run holds on disk and restores on resume."""

    def __init__(self, directory: str | Path, cfg: TrainConfig, log=print):
        cfg.validate()
        self.dir, self.cfg, self.log = Path(directory), cfg, log
        check_resumable(self.dir, cfg)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.ckpt = self.dir / "checkpoint.pt"
        state = load_checkpoint(self.ckpt) if self.ckpt.exists() else None
        (self.dir / "config.yaml").write_text(yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))

        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.env = ViewEnv(cfg.env)
        self.agent = Dreamer(len(self.env.viewpoints), self.env.action_dim, cfg.agent)
        self.replay = EpisodeReplay(self.dir / "episodes")
        self.counters = Counters()
        if state is not None:
            restore_agent(self.agent, state, self.ckpt)
            self.counters = Counters(**state["counters"])
            self.rng.bit_generator.state = state["rng"]["numpy"]
            torch.set_rng_state(state["rng"]["torch"])
            self.replay.restore(state["episodes"])
            log(f"[train] resumed {self.dir} at env step {self.counters.env_steps:,} "
                f"({len(self.replay)} episodes, {self.counters.updates:,} updates)")
        else:
            self.replay.restore([])
        self.logger = RunLogger(self.dir, state["metrics_bytes"] if state else 0, self.counters.env_steps)

    def checkpoint(self) -> None:
        state = {
            "kind": "viewimag-dreamer",
            "config": dataclasses.asdict(self.cfg),
            "agent": self.agent.state_dict(),
            "optim": {"model": self.agent.model_opt.state_dict(), "actor": self.agent.ac.actor_opt.state_dict(),
                      "value": self.agent.ac.value_opt.state_dict()},
            "counters": dataclasses.asdict(self.counters),
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()},
            "episodes": list(self.replay.names),
            "metrics_bytes": self.logger.offset,
        }
        tmp = self.ckpt.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(self.ckpt)

    def sample(self) -> dict[str, torch.Tensor]:
        batch = self.replay.sample(self.cfg.batch_size, self.cfg.batch_length, self.rng)
        return self.agent.to_device({k: batch[k] for k in ("images", "c2w", "action", "reward")})

    def train_phase(self, updates: int) -> None:
        sums: dict[str, float] = defaultdict(float)
        for _ in range(updates):
            for k, v in self.agent.update(self.sample()).items():
                sums[k] += v
        self.counters.updates += updates
        self.logger.scalars(self.counters.env_steps, {k: v / updates for k, v in sums.items()}
                            | {"train/updates": self.counters.updates})

    def test_phase(self) -> None:
        c = self.counters
        returns, successes = [], []
        for k in range(self.cfg.test_episodes):
            seed = episode_seed(self.cfg.seed, TEST_SEED_OFFSET + c.tests * self.cfg.test_episodes + k)
            episode = run_episode(self.env, self.agent, seed, "greedy", self.rng)
            ret, success = summary(episode)
            returns.append(ret)
            successes.append(success)
            if k == 0:
                save_gif(episode["images"], self.dir / "videos" / f"test-{c.env_steps:08d}.gif")
        c.tests += 1
        self.logger.scalars(c.env_steps, {"test/return": float(np.mean(returns)),
                                          "test/return_std": float(np.std(returns)),
                                          "test/success": float(np.mean(successes))})
        if len(self.replay):
            batch = self.replay.sample(4, min(self.cfg.batch_length, 30), self.rng)
            true, pred = self.agent.open_loop(self.agent.to_device({k: batch[k] for k in ("images", "c2w", "action")}))
            strip = filmstrip(true.cpu().numpy(), pred.cpu().numpy())
            self.logger.image(c.env_steps, "openloop/true_pred_error", strip)
        self.log(f"[train] test at env step {c.env_steps:,}: return {np.mean(returns):.1f} ± {np.std(returns):.1f}, "
                 f"success {np.mean(successes):.0%}")

    def train(self) -> Path:
        cfg, c = self.cfg, self.counters
        start_time, start_steps = time.time(), c.env_steps
        while c.env_steps < cfg.steps:
            mode = "random" if c.env_steps < cfg.prefill else "explore"
            episode = run_episode(self.env, self.agent, episode_seed(cfg.seed, c.episodes), mode, self.rng)
            self.replay.add(episode)
            c.episodes += 1
            c.env_steps += (len(episode["reward"]) - 1) * cfg.env.action_repeat
            ret, success = summary(episode)
            self.logger.scalars(c.env_steps, {"train/return": ret, "train/success": float(success),
                                              "train/prefill": float(mode == "random")})
            if c.env_steps >= cfg.prefill:
                if c.trained_until < 0:  # pretraining on the prefill data, as DreamerV1
                    self.train_phase(cfg.train_steps)
                    c.trained_until = c.env_steps
                due = (c.env_steps - c.trained_until) // cfg.train_every
                if due:
                    self.train_phase(due * cfg.train_steps)
                    c.trained_until += due * cfg.train_every
                if c.env_steps >= c.next_test:
                    self.test_phase()
                    c.next_test = c.env_steps + cfg.test_every
                    return_curve(self.logger.read(), self.dir / "returns.png", title=str(self.dir))
            self.checkpoint()
            rate = (c.env_steps - start_steps) / max(time.time() - start_time, 1e-9)
            eta = (cfg.steps - c.env_steps) / max(rate, 1e-9)
            self.log(f"[train] env step {c.env_steps:,}/{cfg.steps:,} ({c.env_steps / cfg.steps:.0%}), "
                     f"episode {c.episodes} ({mode}) return {ret:.1f}, {c.updates:,} updates, "
                     f"{rate:.1f} env steps/s, ETA {eta / 60:.0f} min")
        return self.dir

    def close(self) -> None:
        self.logger.close()
        self.env.close()


def train(run_dir: str | Path, cfg: TrainConfig, log=print) -> Path:
    run = Run(run_dir, cfg, log)
    try:
        out = run.train()
        return_curve(run.logger.read(), run.dir / "returns.png", title=str(run.dir))
        return out
    finally:
        run.close()


def evaluate(run_dir: str | Path, episodes: int, log=print) -> dict:
    """Test return and success of a run's checkpoint over ``episodes`` episodes (deterministic actor)."""
    cfg, state = load_run(run_dir)
    env = ViewEnv(cfg.env)
    try:
        agent = Dreamer(len(env.viewpoints), env.action_dim, cfg.agent)
        restore_agent(agent, state, Path(run_dir) / "checkpoint.pt")
        rng = np.random.default_rng(cfg.seed)
        returns, successes = [], []
        for k in range(episodes):
            ret, success = summary(run_episode(env, agent, episode_seed(cfg.seed, 2 * TEST_SEED_OFFSET + k),
                                               "greedy", rng))
            returns.append(ret)
            successes.append(success)
            log(f"[eval] episode {k + 1}/{episodes}: return {ret:.1f}, success {success}")
    finally:
        env.close()
    return {"run": str(run_dir), "env_steps": state["counters"]["env_steps"], "episodes": episodes,
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "success_rate": float(np.mean(successes)), "returns": returns}
