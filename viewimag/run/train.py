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
import json
import math
import os
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import torch
import yaml

from viewimag.agent.dreamer import AgentConfig, Dreamer
from viewimag.config import apply_overrides, check_unchanged, from_dict
from viewimag.device import cuda_rng_states, restore_cuda_rng, to_floats
from viewimag.envs.policies import POLICIES, expert_class, make_policy
from viewimag.envs.tasks import EnvConfig, ViewEnv, resolve_views
from viewimag.errors import UserError
from viewimag.run.collect import episode_seed
from viewimag.run.figures import filmstrip, label_frames, return_curve
from viewimag.run.grids import CPU_GRID_BUDGET
from viewimag.run.imagine import Imaginer, Probe
from viewimag.run.logger import RunLogger, record_start
from viewimag.run.process import release_freed_memory, rss_mb
from viewimag.run.replay import EpisodeReplay
from viewimag.synthesis.base import SynthesisConfig, make_synthesizer

DONE = "done.json"  # written when a run reaches its ``steps``
PROBE_STATES = 64  # the probe set of value learning's diagnostics (run/imagine.py, Probe)
WARMUP_CHUNK = 100  # world-model warm-up updates between its checkpoints (and its progress lines)
RESUMABLE_CHANGES = ("steps", "test_episodes", "agent.device", "agent.compile", "snapshots")  # may differ on resume
REPLAY_ACTIONS = ("raw", "executed")
SNAPSHOTS = "snapshots"  # the run's folder of the agent's weights at each test (with ``snapshots``)


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    steps: int = 1_000_000  # environment steps of the run
    prefill: int = 5000  # environment steps of prefill episodes before training starts
    prefill_policy: str = "random"  # random (DreamerV1), expert or mixed (scripted, see envs/policies.py)
    prefill_noise: float = 0.1  # action noise of the expert and mixed prefill policies
    train_every: int = 1000
    train_steps: int = 100
    # world-model-only updates on the prefill data before the first actor-critic update: behaviour
    # learned in a young model's imagination follows its errors (0: DreamerV1)
    model_warmup: int = 0
    batch_size: int = 50
    batch_length: int = 50
    test_every: int = 10_000
    test_episodes: int = 3
    seed: int = 0
    # Options beyond DreamerV1 against a policy lost once the agent's own data replaces the prefill (docs/agent.md):
    # a share of every batch's sequences drawn from the prefill's episodes (0: uniform over the replay) ...
    prefill_share: float = 0.0
    # ... and the action the replay stores and the next step's prior takes: raw (the actor's, DreamerV1) or
    # executed (its hand step as env.hand_box shortened it: what moved the hand)
    replay_action: str = "raw"
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)  # view-imagination's synthesizer
    # keep the agent's weights at every test (snapshots/agent-STEP.pt, all of them: world model and actor-critic)
    # so that a later analysis can evaluate and compare the agent of any test point (eval --snapshot STEP)
    snapshots: bool = False

    def validate(self) -> None:
        self.env.validate()
        self.agent.validate()
        if self.prefill > self.steps:
            raise UserError(f"prefill={self.prefill} > steps={self.steps}: the run would end before training")
        for key in ("steps", "train_every", "train_steps", "batch_size", "batch_length", "test_every",
                    "test_episodes"):
            if getattr(self, key) <= 0:
                raise UserError(f"{key}={getattr(self, key)}: must be positive")
        for key in ("prefill", "model_warmup"):
            if getattr(self, key) < 0:
                raise UserError(f"{key}={getattr(self, key)}: must be >= 0")
        if not 0 <= self.prefill_share < 1:
            raise UserError(f"prefill_share={self.prefill_share}: a share of the batch, in [0, 1)")
        if self.prefill_share and not self.prefill:
            raise UserError(f"prefill_share={self.prefill_share} needs a prefill (prefill=0)")
        if self.replay_action not in REPLAY_ACTIONS:
            raise UserError(f"replay_action={self.replay_action}: valid: {', '.join(REPLAY_ACTIONS)}")
        if self.prefill_policy not in POLICIES:
            raise UserError(f"prefill_policy={self.prefill_policy}: valid: {', '.join(POLICIES)}")
        if self.prefill_policy != "random":
            expert_class(self.env.task)
        if self.batch_length > self.env.horizon // self.env.action_repeat + 1:
            raise UserError(f"batch_length={self.batch_length} is longer than an episode "
                            f"({self.env.horizon // self.env.action_repeat + 1} steps)")
        if self.imagines and self.agent.proprio:
            raise UserError("agent.proprio=true with view-imagination is not supported: the viewpoint policy and "
                            "value learning embed views alone")
        if self.imagines:
            if len(resolve_views(self.env.views, self.env.task)) != 1:
                raise UserError(f"env.views={self.env.views}: view-imagination takes one real view (e.g. front)")
            resolve_views(self.agent.viewpoint.candidates, self.env.task)
            if self.synthesis.name == "nerf" and not self.synthesis.checkpoint:
                raise UserError("view-imagination with the NeRF needs synthesis.checkpoint=PATH (a nerf.pt trained "
                                f"on {self.env.task} with the candidate viewpoints), or synthesis.name=oracle")

    @property
    def executed_actions(self) -> bool:
        return self.replay_action == "executed"

    @property
    def imagines(self) -> bool:
        return self.agent.viewpoint.mode != "none"


# -- presets ------------------------------------------------------------------------------------
BASELINE_VIEWS = {"single-front": "front", "single-side": "side", "single-bird": "bird",
                  "multi-front-side": "front,side"}
# What the CPU presets change from the paper's DreamerV1 (everything else is the published value).
# Smaller networks and batches, and what DreamerV1 needs to learn within a CPU budget (README,
# "Learning at CPU scale"): measured there, DreamerV1 as published collapses onto one saturated
# action within a few hundred updates; these together let it learn Lift from the front view.
CPU_CHANGES = {
    "batch_size": 16, "batch_length": 32,  # 50 x 50 -> 16 x 32 sequences per update
    "agent.model.cnn_depth": 16,  # encoder/decoder channels 32 -> 16
    "agent.behavior.units": 200, "agent.model.reward_units": 200,  # MLP widths 400 -> 200
    "agent.behavior.layers": 4,  # the critic's hidden layers 3 -> 4, as the actor's (what fig1-lift-cpu learned with)
    "agent.precision": "auto",  # bf16 on CPUs with bf16 units (docs/benchmarks.md), else fp32
    "agent.compile": True,  # the world model's loss under torch.compile: the same maths, faster (docs/benchmarks.md)
    # a cheaper update, another maths: imagine from and reconstruct every fourth replayed step (docs/agent.md)
    "agent.behavior.start_stride": 4, "agent.model.decode_stride": 4,
    "steps": 200_000,
    "test_every": 5000,  # a denser curve
    "env.hand_box": True,  # the hand stays around the table, where the data is
    "prefill": 10_000, "prefill_policy": "mixed",  # scripted-expert episodes with noise and random actions
    "model_warmup": 1000,  # world-model-only updates before behaviour learning
    "agent.model.free_nats": 1.0, "agent.model.kl_balance": 0.8,  # DreamerV2's KL: the prior learns
    "agent.behavior.return_norm": True, "agent.behavior.actor_entropy": 3e-4,  # DreamerV3's actor objective
    # DreamerV3's behaviour learning against collapse (docs/agent.md): a bounded-std Normal on a tanh
    # mean, symlog two-hot reward and critic heads zero at initialisation, an EMA critic as target and
    # regulariser, LayerNorm and SiLU in actor and critic
    "agent.behavior.actor_dist": "bounded_normal", "agent.behavior.min_std": 0.1, "agent.behavior.max_std": 1.0,
    "agent.behavior.critic": "twohot", "agent.model.reward_head": "twohot",
    "agent.behavior.target_ema": 0.02, "agent.behavior.value_reg": 1.0,
    "agent.behavior.norm": True, "agent.behavior.act": "silu",
    "agent.behavior.value_lr": 3e-4,  # the two-hot critic trails its λ-returns at DreamerV1's 8e-5 (docs/agent.md)
}
# Lift's CPU presets also control the hand's position only (4 actions, no rotation; the Lift expert
# works so) in episodes of 200 control steps. Door keeps OSC_POSE: turning the lever needs rotation.
LIFT_CPU_CHANGES = {"env.controller": "OSC_POSITION", "env.horizon": 200}


# View-imagination: the real front view plus one imagined view; what the name says of the viewpoint.
VI_VARIANTS = {f"vi-{mode}-{n}": (mode, str(n)) for mode in ("learn", "random") for n in (22, 3)}
# vi-learn-22 imagining with the oracle (the simulator renders the chosen viewpoint: a real second camera),
# the upper bound beside the NeRF arm.
ORACLE_VARIANTS = {"vi-learn-22-oracle": "vi-learn-22"}
CPU_VI_CHANGES = {"agent.viewpoint.value_states": 16}  # states per value-learning step 32 -> 16


# The CPU-scale protocol on LiftOccluded: Lift's CPU presets (their mixed prefill is the
# same for every run of a comparison) at that budget. N = 22: the smallest set in which some candidate
# sees the cube in >= 95% of states. Its fixed multi-view baseline is the front view plus v22_06, the
# candidate that sees the cube in the most states (results/cpu-occluded/visibility.md).
OCCLUDED_VIEWS = {"single-front": "front", "multi-front-best": "front,v22_06"}
OCCLUDED_VI = ("vi-random-22", "vi-learn-22")


def _preset(task: str, name: str, cpu: bool) -> TrainConfig:
    if name in ORACLE_VARIANTS:
        cfg = _preset(task, ORACLE_VARIANTS[name], cpu)
        cfg.synthesis.name = "oracle"
        return cfg
    if name in VI_VARIANTS:
        cfg = TrainConfig(env=EnvConfig(task=task, views="front"))
        cfg.agent.viewpoint.mode, cfg.agent.viewpoint.candidates = VI_VARIANTS[name]
    else:
        cfg = TrainConfig(env=EnvConfig(task=task, views=(BASELINE_VIEWS | OCCLUDED_VIEWS)[name]))
    if cpu:
        changes = CPU_CHANGES | (CPU_VI_CHANGES if name in VI_VARIANTS else {})
        changes |= LIFT_CPU_CHANGES if task.startswith("Lift") else {}
        changes |= CPU_GRID_BUDGET if task == "LiftOccluded" else {}
        apply_overrides(cfg, [f"{k}={v}" for k, v in changes.items()])
    return cfg


PRESETS = {f"{task.lower()}-{name}{'-cpu' if cpu else ''}": (task, name, cpu)
           for task in ("Lift", "Door") for name in (*BASELINE_VIEWS, *VI_VARIANTS, *ORACLE_VARIANTS)
           for cpu in (False, True)}
PRESETS |= {f"liftoccluded-{name}-cpu": ("LiftOccluded", name, True) for name in (*OCCLUDED_VIEWS, *OCCLUDED_VI)}


def describe(name: str) -> str:
    """One line on what a preset runs."""
    task, variant, cpu = PRESETS[name]
    if variant in VI_VARIANTS | ORACLE_VARIANTS:
        mode, n = VI_VARIANTS[ORACLE_VARIANTS.get(variant, variant)]
        seen = f"the front view + one imagined view, {'learned' if mode == 'learn' else 'uniform'} viewpoint of {n}"
        seen += ", rendered by the simulator (oracle: an upper bound)" if variant in ORACLE_VARIANTS else ""
    else:
        seen = f"real views {(BASELINE_VIEWS | OCCLUDED_VIEWS)[variant]}"
    size = "CPU size, DreamerV3 behaviour learning (README: what -cpu changes)" if cpu else "DreamerV1 as published"
    return f"{task}, {seen}; {size}"


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise UserError(f"unknown preset '{name}'; valid: {', '.join(PRESETS)} (viewimag presets describes each)")
    return _preset(*PRESETS[name])


# -- episodes -----------------------------------------------------------------------------------
def run_episode(env: ViewEnv, agent: Dreamer, seed: int, mode: str, rng: np.random.Generator,
                imaginer: Imaginer | None = None, pool: bool = False, prefill: tuple[str, float] = ("random", 0.0),
                executed: bool = False) -> dict[str, np.ndarray]:
    """One episode of ``mode``: ``prefill`` (the data policy ``prefill`` = (name, noise): random, expert
    or mixed), ``explore`` (the actor's samples plus exploration noise) or ``greedy`` (the actor's mode).

    With an ``imaginer`` (view-imagination) every observation is the real view plus the view
    imagined at the chosen viewpoint, and the choice is recorded; ``pool`` adds the value-learning
    pool (all candidates imagined at every ``pool_stride``-th step). ``executed``: record (and carry into the next
    prior) the action as the hand box executed it, not as the actor chose it."""
    if mode not in ("prefill", "explore", "greedy"):
        raise ValueError(f"run_episode: mode {mode!r} is not prefill, explore or greedy")
    obs, info = env.reset(seed=seed)
    carry, prior = agent.initial(), None
    real_K = env.cameras()[1].astype(np.float32)
    xml = env.episode_xml() if imaginer is not None else ""
    steps: dict[str, list] = defaultdict(list)

    def observe(obs, action, reward, success, blocked, task_reward):
        nonlocal prior
        images, c2w = obs["images"], env.cameras()[0].astype(np.float32)
        prior = None if mode == "prefill" else agent.prior(carry)
        if imaginer is not None:
            t = len(steps["viewpoint"])
            if t % imaginer.cfg.hold == 0:  # a new choice; else the last one is held (agent.viewpoint.hold)
                sample = imaginer.cfg.sample_train if mode == "explore" else imaginer.cfg.sample_test
                v, probs = imaginer.choose(prior, images[0], c2w[0], sample, rng)
            else:
                v, probs = steps["viewpoint"][-1], steps["viewpoint_probs"][-1]
            state = env.state()
            imagined = imaginer.imagine(images[:1], c2w[:1], real_K[:1], state[None], xml, [v], obs["proprio"][None])[0]
            images = np.concatenate([images, imagined])
            c2w = np.concatenate([c2w, imaginer.c2w[v][None].numpy()])
            steps["viewpoint"].append(v)
            steps["viewpoint_probs"].append(probs.astype(np.float32))
            steps["sim_state"].append(state)
        steps["proprio"].append(obs["proprio"])
        steps["images"].append(images)
        steps["c2w"].append(c2w)
        steps["action"].append(action)
        steps["reward"].append(np.float32(reward))  # what the agent learns from
        steps["task_reward"].append(np.float32(task_reward))  # what it is scored on (without shaping penalties)
        steps["success"].append(success)
        steps["blocked"].append(blocked)  # the hand box shortened the step's action

    observe(obs, np.zeros(env.action_dim, np.float32), 0.0, info["success"], False, 0.0)
    policy = make_policy(prefill[0], env, rng, prefill[1]) if mode == "prefill" else None
    done = False
    while not done:
        if policy is not None:
            action = policy(obs).astype(np.float32)
        else:
            a, carry = agent.act(torch.from_numpy(steps["images"][-1][None]), torch.from_numpy(steps["c2w"][-1][None]),
                                 carry, explore=mode == "explore", prior=prior,
                                 proprio=torch.from_numpy(obs["proprio"][None]))
            action = a[0].float().cpu().numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        if executed:
            action = info["executed"]
            if policy is None:
                carry = carry._replace(action=torch.from_numpy(action[None]).to(carry.action))
        observe(obs, action, reward, info["success"], info["blocked"], info["task_reward"])
        done = terminated or truncated
    episode = {k: np.stack(v) for k, v in steps.items()}
    if pool and imaginer is not None:
        episode |= imaginer.pool(episode, real_K[0], xml)
        # which candidates see the target at the pool's steps: what value learning's diagnostics compare with
        episode["pool_visible"] = env.visible_in(episode["sim_state"][episode["pool_t"]], imaginer.candidates)
    return episode


def eval_baselines(run_dir: Path) -> dict[str, float]:
    """{label: mean return} of the baseline policies evaluated on a run (``eval --policy P``)."""
    out = {}
    for path in sorted(run_dir.glob("eval-*.json")):
        r = json.loads(path.read_text())
        out[f"{r['policy']} policy, test episodes ({r['episodes']})"] = r["return_mean"]
    return out


def plot_run(run_dir: Path, metrics: list[dict], prefill_policy: str) -> Path:
    """The run's returns.png, with the baselines evaluated on it."""
    return return_curve(metrics, run_dir / "returns.png", str(run_dir), prefill_policy, eval_baselines(run_dir))


def summary(episode: dict[str, np.ndarray]) -> tuple[float, bool]:
    """The episode's task return (without env.hand_box_penalty) and whether it succeeded."""
    return float(episode.get("task_reward", episode["reward"]).sum()), bool(episode["success"].any())


def viewpoint_stats(episode: dict[str, np.ndarray], imaginer: Imaginer | None) -> dict[str, float]:
    """How often each candidate was chosen within the episode, and the entropy of those choices."""
    if imaginer is None:
        return {}
    frac = np.bincount(episode["viewpoint"], minlength=imaginer.n) / len(episode["viewpoint"])
    entropy = float(-(frac[frac > 0] * np.log(frac[frac > 0])).sum())
    return {"viewpoint/episode_entropy": entropy} | {
        f"viewpoint/chosen/{vp.name}": float(f) for vp, f in zip(imaginer.candidates, frac, strict=True)}


def episode_frames(episode: dict[str, np.ndarray], imaginer: Imaginer | None) -> np.ndarray:
    """Video frames (T, H', W', 3): the views side by side, and for view-imagination the chosen
    viewpoint's name under the imagined view."""
    frames = np.concatenate(list(episode["images"].transpose(1, 0, 2, 3, 4)), 2)
    if imaginer is None:
        return frames
    return label_frames(frames, [f"real | imagined: {imaginer.candidates[v].name}" for v in episode["viewpoint"]])


def save_gif(frames: np.ndarray, path: Path, fps: int = 10) -> Path:
    """Frames (T, H, W, 3) uint8."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(frames), duration=1000 / fps, loop=0)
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
    candidates = resolve_views(cfg.agent.viewpoint.candidates, cfg.env.task) if cfg.imagines else []
    agent = Dreamer(views, env.action_dim, cfg.agent, len(candidates), env.proprio_dim)
    return agent, Imaginer(env, agent, candidates, cfg.synthesis) if cfg.imagines else None


def check_imagination(cfg: TrainConfig) -> None:
    """A UserError, before anything runs, where the config's synthesizer cannot imagine its candidates
    (a NeRF of another task or not trained on them); the run's Imaginer checks the same."""
    if cfg.imagines:
        candidates = resolve_views(cfg.agent.viewpoint.candidates, cfg.env.task)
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


def lock_run(directory: Path) -> IO[str]:
    """An exclusive lock on a run directory for this process's life (released when it exits, however):
    a second ``train`` on the same directory (two sweeps of one grid, say) is refused, not interleaved."""
    import fcntl

    f = open(directory / "train.lock", "a+")  # noqa: SIM115  (held open: the lock lives with the file)
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        raise UserError(f"{directory}: another viewimag train is running in this directory "
                        f"(pid {holder}); wait for it or choose another --run") from None
    f.truncate(0)
    f.write(str(os.getpid()))
    f.flush()
    return f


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
        if behavior and self.agent.viewpoint is not None:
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
                              self.imaginer, pool=pool, prefill=(cfg.prefill_policy, cfg.prefill_noise),
                              executed=cfg.executed_actions)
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
        mode, prefill = ("greedy", ("random", 0.0)) if policy == "agent" else ("prefill", (policy, cfg.prefill_noise))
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


def save_episodes(frames: list[np.ndarray], returns: list[float], successes: list[bool], gif: Path,
                  title: str) -> None:
    """Episodes' frames (each (T, H, W, 3)) as one GIF, and a PNG beside it of eight frames of each of the
    first four episodes, captioned with their return and success."""
    import imageio.v2 as imageio

    save_gif(np.concatenate(frames), gif)
    rows = []
    for k, (f, ret, success) in enumerate(list(zip(frames, returns, successes, strict=True))[:4]):
        picks = np.linspace(0, len(f) - 1, 8).round().astype(int)
        row = np.concatenate(list(label_frames(f[picks], [f"step {t}" for t in picks])), 1)
        caption = f"{title}, episode {k + 1}: return {ret:.1f}, {'success' if success else 'no success'}"
        rows.append(label_frames(row[None], [caption], scale=1)[0])
    imageio.imwrite(gif.with_suffix(".png"), np.concatenate(rows, 0))
