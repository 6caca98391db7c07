"""Training configurations: ``TrainConfig`` (the environment, the agent and the loop's budget) and the named
presets, the paper's (DreamerV1 as published) and the CPU-scale ones (``-cpu``)."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field

from viewimag.agent.dreamer import AgentConfig
from viewimag.config import apply_settings
from viewimag.envs.cameras import Viewpoint
from viewimag.envs.policies import POLICIES, expert_class
from viewimag.envs.tasks import EnvConfig, resolve_views
from viewimag.errors import UserError
from viewimag.run.train_nerf import NerfTrainConfig
from viewimag.synthesis.base import SynthesisConfig
from viewimag.synthesis.nerf import NerfConfig

REPLAY_ACTIONS = ("raw", "executed")

# Named budgets: what a run spends, applied over any preset (viewimag train --budget NAME, a grid's budget: NAME).
# learn-cpu: the CPU budget at which the single-view agents learn (docs/agent.md): 30,000 env steps with the
# presets' own prefill (10,000 mixed) and world-model warm-up (1,000 updates), 8 test episodes per point (the
# paper: 1M steps). Budgets never cut prefill or warm-up: runs without them collapsed.
LEARN_CPU_BUDGET = {"steps": 30_000, "test_episodes": 8}
# The CPU comparison grids (cpu-occluded, fig1-*-cpu) run at that budget, imagining with the oracle unless a grid
# file names a NeRF.
CPU_GRID_BUDGET = LEARN_CPU_BUDGET | {"synthesis.name": "oracle"}
# tiny: the pipeline end to end in seconds, far too small to learn (episodes of 20 agent steps, a checkpoint after
# each): what the tests, the smoke check and the demo's agent run.
TINY_BUDGET = {
    "env.horizon": 40, "prefill": 80, "train_every": 40, "train_steps": 2, "batch_size": 4, "batch_length": 10,
    "test_every": 80, "test_episodes": 1, "model_warmup": 2, "agent.compile": False,
    "agent.model.cnn_depth": 4, "agent.model.deter": 16, "agent.model.stoch": 4, "agent.model.hidden": 16,
    "agent.model.reward_units": 16, "agent.behavior.units": 16, "agent.behavior.layers": 2,
    "agent.behavior.actor_layers": 2, "agent.behavior.horizon": 5,
    "agent.viewpoint.pool_stride": 3, "agent.viewpoint.value_states": 8, "agent.viewpoint.units": 16,
}
BUDGETS = {"learn-cpu": LEARN_CPU_BUDGET, "cpu-grid": CPU_GRID_BUDGET, "tiny": TINY_BUDGET}


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    steps: int = 1_000_000  # environment steps of the run
    prefill: int = 5000  # environment steps of prefill episodes before training starts
    prefill_policy: str = "random"  # random (DreamerV1), expert or mixed (scripted, see envs/policies.py)
    prefill_noise: float = 0.1  # action noise of the expert and mixed prefill policies
    # the share of prefill episodes that are random walks (policy wander) instead: data at the hand box's faces,
    # where the first behaviour phase's policy goes and a model fit on the mixed prefill alone has none (0: off)
    prefill_wander: float = 0.0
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

    @property
    def prefill_spec(self) -> tuple[str, float, float]:
        """The prefill's data policy as run_episode takes it: (policy, noise, wander share)."""
        return self.prefill_policy, self.prefill_noise, self.prefill_wander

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
        if not 0 <= self.prefill_wander <= 1:
            raise UserError(f"prefill_wander={self.prefill_wander}: a share of the prefill's episodes, in [0, 1]")
        if self.prefill_policy != "random":
            expert_class(self.env.task)
        if self.batch_length > self.env.horizon // self.env.action_repeat + 1:
            raise UserError(f"batch_length={self.batch_length} is longer than an episode "
                            f"({self.env.horizon // self.env.action_repeat + 1} steps)")
        if self.imagines:
            if len(resolve_views(self.env.views, self.env.task)) != 1:
                raise UserError(f"env.views={self.env.views}: view-imagination takes one real view (e.g. front)")
            self.candidates()
            if self.synthesis.name == "nerf" and not self.synthesis.checkpoint:
                raise UserError("view-imagination with the NeRF needs synthesis.checkpoint=PATH (a nerf.pt trained "
                                f"on {self.env.task} with the candidate viewpoints), or synthesis.name=oracle")

    @property
    def executed_actions(self) -> bool:
        return self.replay_action == "executed"

    @property
    def imagines(self) -> bool:
        return self.agent.viewpoint.mode != "none"

    def candidates(self) -> list[Viewpoint]:
        """View-imagination's candidate viewpoints ([] for the baselines), resolved once and kept while the task
        and the candidate set stay the same."""
        key = (self.imagines, self.agent.viewpoint.candidates, self.env.task)
        if getattr(self, "_candidates", (None,))[0] != key:
            self._candidates = (key, resolve_views(key[1], key[2]) if self.imagines else [])
        return self._candidates[1]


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
# A world model for a second view whose pose changes every step (issue 64; docs/view-imagination.md, "The posed
# world model"), beyond the paper, so named "-posed": the decoder renders through the pose (FiLM), the prior takes
# the pose of the view that comes next, and the posterior is trained without that view half the time (MV-MWM's
# masking). Of the world-model screens only these together bring the post-prior KL of 22 moving candidates to
# the fixed front + side pair's (results/screen-lift/).
POSED_CHANGES = {"agent.model.pose_film": "decoder", "agent.model.prior_pose": True, "agent.model.view_dropout": 0.5}
POSED_VARIANTS = {f"{name}-posed": name for name in ("vi-learn-22", "vi-random-22", "vi-learn-22-oracle")}


# The CPU-scale protocol on LiftOccluded: Lift's CPU presets (their mixed prefill is the
# same for every run of a comparison) at that budget. N = 22: the smallest set in which some candidate
# sees the cube in >= 95% of states. Its fixed multi-view baseline is the front view plus v22_06, the
# candidate that sees the cube in the most states (results/cpu-occluded/visibility.md).
OCCLUDED_VIEWS = {"single-front": "front", "multi-front-best": "front,v22_06"}
OCCLUDED_VI = ("vi-random-22", "vi-learn-22")

# Door's CPU presets that learn it (issue 65; docs/agent-experiments.md, "Door"): the agent drives the hand's
# position, yaw and gripper (5 actions; the environment holds the hand pointing at the door), and every arm alike
# takes the robot's proprioception beside its views. Pixels-only Door at this budget finds a policy and loses it:
# what it lacks is where the hand is. The paper's agents see pixels only, so the name says "proprio".
DOOR_PROPRIO_CHANGES = {"env.actions": "position_yaw", "agent.proprio": True}


def _preset(task: str, name: str, cpu: bool, proprio: bool = False) -> TrainConfig:
    if name in POSED_VARIANTS:
        return apply_settings(_preset(task, POSED_VARIANTS[name], cpu, proprio), POSED_CHANGES)
    if name in ORACLE_VARIANTS:
        cfg = _preset(task, ORACLE_VARIANTS[name], cpu, proprio)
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
        changes |= DOOR_PROPRIO_CHANGES if proprio else {}
        apply_settings(cfg, changes)
    return cfg


# name -> (task, variant, cpu, proprio): the arguments of _preset
PRESETS = {f"{task.lower()}-{name}{'-cpu' if cpu else ''}": (task, name, cpu, False)
           for task in ("Lift", "Door") for name in (*BASELINE_VIEWS, *VI_VARIANTS, *ORACLE_VARIANTS)
           for cpu in (False, True)}
PRESETS |= {f"door-{name}-proprio-cpu": ("Door", name, True, True)
            for name in (*BASELINE_VIEWS, *VI_VARIANTS, *ORACLE_VARIANTS)}
PRESETS |= {f"liftoccluded-{name}-cpu": ("LiftOccluded", name, True, False)
            for name in (*OCCLUDED_VIEWS, *OCCLUDED_VI)}
PRESETS |= {f"lift-{name}-cpu": ("Lift", name, True, False) for name in POSED_VARIANTS}
PRESETS |= {f"liftoccluded-{name}-cpu": ("LiftOccluded", name, True, False)
            for name in POSED_VARIANTS if POSED_VARIANTS[name] in OCCLUDED_VI}


def describe(name: str) -> str:
    """One line on what a preset runs."""
    task, variant, cpu, proprio = PRESETS[name]
    posed = ("; the posed world model (decoder FiLM, posed prior, view masking)" if variant in POSED_VARIANTS
             else "")
    variant = POSED_VARIANTS.get(variant, variant)
    if variant in VI_VARIANTS | ORACLE_VARIANTS:
        mode, n = VI_VARIANTS[ORACLE_VARIANTS.get(variant, variant)]
        seen = f"the front view + one imagined view, {'learned' if mode == 'learn' else 'uniform'} viewpoint of {n}"
        seen += ", rendered by the simulator (oracle: an upper bound)" if variant in ORACLE_VARIANTS else ""
    else:
        seen = f"real views {(BASELINE_VIEWS | OCCLUDED_VIEWS)[variant]}"
    seen += " + the robot's proprioception, position-and-yaw actions" if proprio else ""
    size = "CPU size, DreamerV3 behaviour learning (README: what -cpu changes)" if cpu else "DreamerV1 as published"
    return f"{task}, {seen}; {size}{posed}"


def preset(name: str, budget_name: str | None = None) -> TrainConfig:
    """A named preset's config, with a named budget (``BUDGETS``) applied over it."""
    if name not in PRESETS:
        raise UserError(f"unknown preset '{name}'; valid: {', '.join(PRESETS)} (viewimag presets describes each)")
    cfg = _preset(*PRESETS[name])
    return apply_settings(cfg, budget(budget_name)) if budget_name else cfg


def cpu_changes(task: str = "Lift", variant: str = "vi-learn-22") -> list[tuple[str, object, object]]:
    """(key, the paper's value, the -cpu preset's) of every setting the -cpu presets change, read off the configs."""
    from viewimag.config import flat

    paper, cpu = flat(_preset(task, variant, False)), flat(_preset(task, variant, True))
    return [(k, paper[k], cpu[k]) for k in paper if paper[k] != cpu[k]]


def budget(name: str) -> dict:
    if name not in BUDGETS:
        raise UserError(f"unknown budget '{name}'; valid: {', '.join(BUDGETS)}")
    return dict(BUDGETS[name])


# -- the NeRF's presets (viewimag train-nerf --preset NAME) ----------------------------------------
NERF_PRESETS = {
    # The paper's encoder plus the step's proprioception (model.proprio; model.proprio=false gives the paper's
    # encoder alone): on held-out Door, from the front view, the only configuration measured to clear the +3 dB
    # moving-pixel goal on all 22 viewpoints (docs/view-synthesis.md; results/nerf-door80e5-11k-proprio*/).
    "cpu": NerfTrainConfig(model=NerfConfig(proprio=True)),
    # The paper-size model for a GPU, with the paper's encoder (not yet run): finer tri-planes, a wider MLP, more
    # samples and rays.
    "paper-gpu": NerfTrainConfig(
        iterations=100_000, batch_states=32, target_views=8, rays_per_view=256, lr=5e-4, lr_final=5e-5,
        model=NerfConfig(latent_dim=512, plane_res=64, plane_channels=32, hidden=256, workspace_samples=64,
                         room_samples=48, room_res=(192, 224, 112)),
    ),
}
NERF_DESCRIPTIONS = {"cpu": "the paper's encoder + the step's proprioception, CPU size (about 1 h on 2 AMX cores)",
                     "paper-gpu": "the paper's encoder at the paper's size, for a GPU"}


def nerf_preset(name: str) -> NerfTrainConfig:
    if name not in NERF_PRESETS:
        raise UserError(f"unknown preset '{name}'; valid: {', '.join(NERF_PRESETS)} (viewimag presets describes each)")
    return dataclasses.replace(NERF_PRESETS[name], model=dataclasses.replace(NERF_PRESETS[name].model))


# -- grids: the named (preset x seed) runs of viewimag sweep --grid NAME (grids/*.yaml add more) ---------
# The paper's Figure 1 panels; "-cpu" grids use the CPU presets of the same runs.
GRIDS: dict[str, list[str]] = {
    "fig1-left": ["lift-single-front", "lift-single-side", "lift-single-bird"],
    "fig1-middle": ["door-single-front", "door-multi-front-side", "door-vi-learn-22", "door-vi-learn-3"],
    "fig1-right": ["door-vi-learn-22", "door-vi-learn-3", "door-vi-random-22", "door-vi-random-3"],
}
GRIDS |= {f"{name}-cpu": [f"{p}-cpu" for p in presets] for name, presets in list(GRIDS.items())}
# Figure 1 middle and right share two runs: one sweep of the union draws both panels.
GRIDS["fig1-door-cpu"] = list(dict.fromkeys(GRIDS["fig1-middle-cpu"] + GRIDS["fig1-right-cpu"]))
PANELS = {"fig1-door-cpu": ["fig1-middle-cpu", "fig1-right-cpu"]}
# The single-view agents learning at the CPU budget.
GRIDS["learn-cpu"] = ["lift-single-front-cpu", "door-single-front-cpu"]
# The LiftOccluded protocol (vi-learn-22 with the oracle; the NeRF run adds
# synthesis.name=nerf synthesis.checkpoint=PATH as grid overrides in a grid file, grids/).
GRIDS["cpu-occluded"] = [f"liftoccluded-{p}-cpu" for p in
                         ("single-front", "multi-front-best", "vi-random-22", "vi-learn-22")]
# The budget each named grid's runs take (none: the presets' own).
GRID_BUDGETS = {"fig1-middle-cpu": "cpu-grid", "fig1-right-cpu": "cpu-grid", "fig1-door-cpu": "cpu-grid",
                "learn-cpu": "learn-cpu"}


def built_in_panels(grid: str) -> dict[str, list[str]]:
    """{title: presets} of the Figure 1 panels a named grid draws (none: one panel)."""
    return {name: list(GRIDS[name]) for name in PANELS.get(grid, [])}


# The command line: the options train and screen share, and ``viewimag presets``'s own (viewimag/cli.py lists the
# commands).
def add_train_arguments(p: argparse.ArgumentParser, run_help: str) -> None:
    """The options train and screen share: a preset, a budget over it and key=value overrides."""
    p.add_argument("--preset", required=True, help="e.g. lift-single-front-cpu, door-multi-front-side "
                   "(viewimag presets lists them)")
    p.add_argument("--run", help=run_help)
    p.add_argument("--budget", help="a named budget over the preset (viewimag presets lists them), e.g. tiny")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. seed=1 steps=50000 agent.precision=bf16")


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The preset, its budget and the overrides of a train or screen command line, in the process train runs in."""
    from viewimag.config import apply_overrides
    from viewimag.run.process import apply_thread_limit, tune_glibc_for_training

    tune_glibc_for_training()
    apply_thread_limit()
    return apply_overrides(preset(args.preset, args.budget), args.overrides)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``viewimag presets`` takes no options."""


def main(args: argparse.Namespace) -> None:
    print("train --preset NAME [--budget NAME] (key=value overrides on top)")
    width = max(map(len, PRESETS))
    for name in PRESETS:
        print(f"  {name:<{width}} {describe(name)}")
    print("\nwhat the -cpu presets change from the paper's DreamerV1 (Lift view-imagination; why: docs/agent.md)")
    for key, paper, cpu in cpu_changes():
        print(f"  {key:<34} {paper!s:>10} -> {cpu}")
    print("\ntrain --budget NAME (sweep grids: budget: NAME), applied over the preset")
    for name, settings in BUDGETS.items():
        print(f"  {name:<34} {', '.join(f'{k}={v}' for k, v in settings.items())}")
    print("\ntrain-nerf --preset NAME")
    for name in NERF_PRESETS:
        print(f"  {name:<34} {NERF_DESCRIPTIONS[name]}")
