"""The DreamerV1 agent: the world model and the actor-critic, their optimizers, one training
update, and acting from observations (real or imagined views) with an RSSM state carried along."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from viewimag.agent.actor_critic import ActorCritic, BehaviorConfig
from viewimag.agent.rssm import PosedDynamics, State
from viewimag.agent.viewpoint import ViewpointConfig, ViewpointPolicy
from viewimag.agent.world_model import PROPRIO_UNITS, WorldModel, WorldModelConfig
from viewimag.device import autocast, check_precision, compiled, resolve_device, resolve_precision, to_floats
from viewimag.errors import UserError


@dataclass
class AgentConfig:
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    viewpoint: ViewpointConfig = field(default_factory=ViewpointConfig)
    expl_noise: float = 0.3  # std of the Gaussian noise added to actions while collecting
    precision: str = "fp32"  # fp32, bf16 (autocast; CPUs with AMX and CUDA GPUs gain from it) or auto (bf16 there)
    adam_eps: float = 1e-7
    device: str = "auto"  # auto (CUDA when present), cpu, cuda, cuda:1 ...
    # The robot's proprioception (robosuite's robot0_proprio-state) as an input beside the views, predicted
    # by the world model. Off in the presets that compare views: the paper's agents see pixels only.
    proprio: bool = False
    # torch.compile the world model's loss (encoder, RSSM filtering, decoder, heads): the same maths in fused
    # kernels; the first update compiles (minutes on a CPU), and where compiling fails it runs eagerly.
    compile: bool = False

    def validate(self) -> None:
        check_precision(self.precision, "agent.precision")
        self.model.validate()
        self.behavior.validate()
        self.viewpoint.validate()
        if self.viewpoint.critic == "ema" and not self.behavior.has_target:
            raise UserError("agent.viewpoint.critic=ema needs an EMA critic (agent.behavior.target_ema > 0)")
        if self.viewpoint.target_units == "return" and not self.behavior.return_norm:
            raise UserError("agent.viewpoint.target_units=return needs the return scale "
                            "(agent.behavior.return_norm=true)")
        resolve_device(self.device, "agent.device")


class Carry(NamedTuple):
    """What acting carries from one step to the next: the RSSM posterior and the last action."""

    state: State
    action: torch.Tensor


class Dreamer(nn.Module):
    def __init__(self, views: int, action_dim: int, cfg: AgentConfig, candidates: int = 0, proprio_dim: int = 0):
        """``views`` per step the encoder takes; ``candidates``: N of the viewpoint policy (vi-learn);
        ``proprio_dim``: size of the proprioception with ``cfg.proprio``."""
        super().__init__()
        cfg.validate()
        if cfg.proprio and not proprio_dim:
            raise ValueError("agent.proprio needs the proprioception's size (proprio_dim)")
        self.cfg, self.action_dim = cfg, action_dim
        self.device = resolve_device(cfg.device, "agent.device")
        self.precision = resolve_precision(cfg.precision, self.device, "agent.precision")
        self.wm = WorldModel(views, action_dim, cfg.model, proprio_dim if cfg.proprio else 0)
        self.ac = ActorCritic(self.wm.rssm.feat_dim, action_dim, cfg.behavior, cfg.adam_eps)
        self.model_opt = torch.optim.Adam(self.wm.parameters(), cfg.model.lr, eps=cfg.adam_eps)
        self.model_loss = compiled(self.wm.loss, "the world model's loss") if cfg.compile else self.wm.loss
        self.viewpoint = None
        if cfg.viewpoint.mode == "learn":
            state_dim = self.wm.rssm.feat_dim + self.wm.encoder.view_dim + (PROPRIO_UNITS if cfg.proprio else 0)
            self.viewpoint = ViewpointPolicy(state_dim, candidates, cfg.viewpoint)
        self.to(self.device)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = {"model": self.model_opt, "actor": self.ac.actor_opt, "value": self.ac.value_opt}
        if self.viewpoint is not None:
            opts["viewpoint"] = self.viewpoint.opt
        return opts

    def autocast(self):
        return autocast(self.device, self.precision)

    def to_device(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """Arrays as tensors on the agent's device; to a GPU through pinned memory, without waiting for the copy."""
        if self.device.type != "cuda":
            return {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}
        return {k: torch.as_tensor(v).pin_memory().to(self.device, non_blocking=True) for k, v in batch.items()}

    def update(self, batch: dict[str, torch.Tensor], behavior: bool = True) -> tuple[dict[str, float], State]:
        """One world-model step and (with ``behavior``) one actor-critic step on a batch of
        sequences; the metrics and the (detached) posterior states of the batch."""
        t0 = time.perf_counter()
        with self.autocast():
            loss, post, metrics = self.model_loss(batch)
        self.model_opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["model/grad_norm"] = nn.utils.clip_grad_norm_(self.wm.parameters(), self.cfg.model.grad_clip)
        self.model_opt.step()
        if self.device.type == "cuda":  # for the timings only: the world model's share of the update
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        post = post.map(lambda x: x.detach())
        if behavior:
            stride = self.cfg.behavior.start_stride
            start = post.map(lambda x: x[:, ::stride].reshape(-1, x.shape[-1]))
            dynamics = self.wm.rssm
            poses = self.wm.prior_poses(batch["c2w"][:, ::stride])
            if poses is not None:  # imagined steps are seen from their start's last view
                dynamics = PosedDynamics(self.wm.rssm, poses.reshape(-1, poses.shape[-1]))
            metrics |= self.ac.update(start, dynamics, self.wm.predict_reward, self.autocast)
        metrics = to_floats(metrics)  # the update's one host sync (a GPU runs ahead until here)
        t2 = time.perf_counter()
        metrics |= {"time/model_s": t1 - t0, "time/behavior_s": t2 - t1}
        return metrics, post

    def initial(self, batch: int = 1) -> Carry:
        return Carry(self.wm.rssm.initial(batch, self.device), torch.zeros(batch, self.action_dim, device=self.device))

    @property
    def batch_keys(self) -> tuple[str, ...]:
        """The arrays of replayed steps an update reads."""
        return ("images", "c2w", "action", "reward") + (("proprio",) if self.cfg.proprio else ())

    @torch.no_grad()
    def act(self, images: torch.Tensor, c2w: torch.Tensor, carry: Carry, explore: bool,
            prior: State | None = None, proprio: torch.Tensor | None = None) -> tuple[torch.Tensor, Carry]:
        """Actions (N, A) in [-1, 1] for observations (N, V, H, W, 3) uint8 seen from c2w (N, V, 4, 4)
        (and proprioception (N, P) with ``cfg.proprio``); ``prior``: this step's prior when it was
        computed already (by the viewpoint choice)."""
        with self.autocast():
            embed = self.wm.embed(images.to(self.device), c2w.to(self.device).float(),
                                  None if proprio is None else proprio.to(self.device))
            return self.act_posterior(self.prior(carry) if prior is None else prior, embed, explore)

    @torch.no_grad()
    def prior(self, carry: Carry) -> State:
        """The state of the next step before its observation is seen."""
        with self.autocast():
            return self.wm.rssm.img_step(carry.state, carry.action)

    @torch.no_grad()
    def act_posterior(self, prior: State, embed: torch.Tensor, explore: bool) -> tuple[torch.Tensor, Carry]:
        """Actions once the (fused) embedding of the step's observation is known."""
        with self.autocast():
            state = self.wm.rssm.posterior(prior, embed)
            dist = self.ac.actor(self.wm.rssm.feature(state))
        if explore:
            action = dist.rsample()
            action = (action + self.cfg.expl_noise * torch.randn_like(action)).clamp(-1, 1)
        else:
            action = dist.mode()
        return action, Carry(state, action)

    @torch.no_grad()
    def step_priors(self, episode: dict[str, np.ndarray], steps: list[int]) -> State:
        """The priors (S, ·) of the given steps (>= 1) of a recorded episode, re-filtered by the
        world model: the state of each step before its observation is seen."""
        with self.autocast():
            batch = self.to_device({k: episode[k][None] for k in self.batch_keys if k != "reward"})
            embed = self.wm.embed(batch["images"], batch["c2w"], batch.get("proprio"))
            post, _ = self.wm.rssm.observe(embed, batch["action"], poses=self.wm.prior_poses(batch["c2w"]))
            t = torch.tensor(steps, device=self.device)
            prev = post.map(lambda x: x[0, t - 1])
            return self.wm.rssm.img_step(prev, batch["action"][0, t])

    @torch.no_grad()
    def open_loop(self, batch: dict[str, torch.Tensor], context: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
        """True and predicted images (B, T, V, H, W, 3) uint8: filtered for ``context`` steps, then
        imagined open loop from the recorded actions."""
        with self.autocast():
            proprio = batch.get("proprio")
            embed = self.wm.embed(batch["images"][:, :context], batch["c2w"][:, :context],
                                  None if proprio is None else proprio[:, :context])
            poses = self.wm.prior_poses(batch["c2w"])
            post, _ = self.wm.rssm.observe(embed, batch["action"][:, :context],
                                           poses=None if poses is None else poses[:, :context])
            last = post.map(lambda x: x[:, -1])
            prior = self.wm.rssm.imagine(batch["action"][:, context:], last,
                                         None if poses is None else poses[:, context:])
            feat = torch.cat([self.wm.rssm.feature(post), self.wm.rssm.feature(prior)], 1)
            pred = self.wm.decode(feat, batch["c2w"])
        pred = ((pred + 0.5).clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 1, 2, 4, 5, 3)
        return batch["images"], pred
