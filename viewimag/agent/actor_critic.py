"""Behaviour learning in imagination (DreamerV1): from posterior states of replayed sequences the
actor imagines trajectories of ``horizon`` steps through the learned dynamics; the value model
regresses the λ-returns of those trajectories and the actor maximises them by backpropagating
through the dynamics.

The learner only needs a latent dynamics with ``img_step(state, action) -> state`` and
``feature(state) -> tensor``, and a reward function of features, so it can be checked on a toy
problem with known dynamics (tests) as well as run on the RSSM.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from viewimag.agent.distributions import ACTION_DISTS, SCALAR_HEADS, BoundedNormal, ScalarHead, TanhGaussian
from viewimag.agent.networks import ACTIVATIONS, mlp
from viewimag.errors import UserError


@dataclass
class BehaviorConfig:
    """DreamerV1's behaviour learning by default; each option below it is a later Dreamer's remedy
    for actors that collapse onto saturated actions and critics that extrapolate (docs/agent.md)."""

    horizon: int = 15
    # Imagine from every k-th replayed step of each sequence (DreamerV1: 1, from all of them): 1/k of the
    # behaviour work; a change of the maths (docs/agent.md, "Cheaper updates").
    start_stride: int = 1
    gamma: float = 0.99
    lam: float = 0.95
    actor_lr: float = 8e-5
    value_lr: float = 8e-5
    layers: int = 3  # hidden layers of the value model (DreamerV1: 3)
    actor_layers: int = 4  # hidden layers of the actor (DreamerV1: 4)
    units: int = 400
    grad_clip: float = 100.0
    # tanh_normal (DreamerV1: tanh of a Gaussian, mean_scale and init_std below) or bounded_normal
    # (DreamerV3: tanh mean, std in [min_std, max_std], samples clipped to [-1, 1])
    actor_dist: str = "tanh_normal"
    init_std: float = 5.0
    min_std: float = 1e-4
    max_std: float = 1.0
    mean_scale: float = 5.0
    actor_grad_mix: float = 0.0  # share of REINFORCE in the actor's gradient (0: dynamics backprop, DreamerV1)
    actor_entropy: float = 0.0  # weight of an entropy bonus in the actor loss (DreamerV1: none; V2: 1e-4)
    return_norm: bool = False  # DreamerV3: returns / max(1, EMA of their 95th - 5th percentile) in the actor loss
    target_every: int = 0  # updates between copies of the value model into the slow target the λ-returns
    # bootstrap from (DreamerV2: 100); 0: the λ-returns bootstrap from the value model itself (DreamerV1)
    target_ema: float = 0.0  # instead, the target follows the value model by this fraction every update (V3: 0.02)
    value_reg: float = 0.0  # weight of a loss pulling the value model toward the target's predictions (V3: 1)
    critic: str = "mse"  # mse (DreamerV1) or twohot (DreamerV3: symlog two-hot bins, zero-initialised output)
    act: str = "elu"  # hidden activation of actor and critic: elu (DreamerV1) or silu (DreamerV3)
    norm: bool = False  # LayerNorm before each hidden activation (DreamerV3)

    @property
    def has_target(self) -> bool:
        return bool(self.target_every or self.target_ema)

    def validate(self) -> None:
        choices = {"actor_dist": ACTION_DISTS, "critic": SCALAR_HEADS, "act": tuple(ACTIVATIONS)}
        for key, valid in choices.items():
            if getattr(self, key) not in valid:
                raise UserError(f"agent.behavior.{key}={getattr(self, key)}: valid: {', '.join(valid)}")
        for key in ("actor_grad_mix", "target_ema"):
            if not 0 <= getattr(self, key) <= 1:
                raise UserError(f"agent.behavior.{key}={getattr(self, key)}: must be in [0, 1]")
        if self.target_every and self.target_ema:
            raise UserError("agent.behavior: target_every and target_ema are two kinds of target; set one")
        if self.value_reg and not self.has_target:
            raise UserError("agent.behavior.value_reg needs a target critic (target_ema or target_every)")
        if self.actor_dist == "bounded_normal" and not 0 < self.min_std < self.max_std:
            raise UserError(f"agent.behavior: bounded_normal needs 0 < min_std < max_std "
                            f"(got {self.min_std}, {self.max_std})")
        if self.start_stride < 1:
            raise UserError(f"agent.behavior.start_stride={self.start_stride}: must be >= 1")
        if self.horizon < 2:
            raise UserError(f"agent.behavior.horizon={self.horizon}: must be >= 2")


def lambda_return(reward: torch.Tensor, value: torch.Tensor, bootstrap: torch.Tensor, gamma: float,
                  lam: float) -> torch.Tensor:
    """R_t = r_t + γ((1 − λ) v_{t+1} + λ R_{t+1}) along dim 0, with v_T = R_T = ``bootstrap``."""
    next_values = torch.cat([value[1:], bootstrap[None]], 0)
    inputs = reward + gamma * (1 - lam) * next_values
    returns, last = [], bootstrap
    for t in reversed(range(reward.shape[0])):
        last = inputs[t] + gamma * lam * last
        returns.append(last)
    return torch.stack(returns[::-1], 0)


class Imagined(NamedTuple):
    """A batch of imagined trajectories: step t's action was taken in state t − 1 (the start for t = 0)
    and led to ``feats[t]``."""

    feats: torch.Tensor  # (H, N, F)
    log_prob: torch.Tensor  # (H, N) of each (detached) raw action: REINFORCE's term
    entropy: torch.Tensor  # (H, N) of the action distribution in each state
    saturation: torch.Tensor  # share of |mode| > 0.99: a collapsed actor
    std: torch.Tensor  # mean std of the action distribution


class Actor(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, cfg: BehaviorConfig):
        super().__init__()
        self.cfg = cfg
        self.net = mlp(feat_dim, 2 * action_dim, cfg.actor_layers, cfg.units, cfg.act, cfg.norm)
        self._raw_init_std = math.log(math.exp(cfg.init_std) - 1)

    def forward(self, feat: torch.Tensor) -> TanhGaussian | BoundedNormal:
        mean, std = self.net(feat).float().chunk(2, -1)
        cfg = self.cfg
        if cfg.actor_dist == "bounded_normal":
            return BoundedNormal(torch.tanh(mean), (cfg.max_std - cfg.min_std) * torch.sigmoid(std + 2) + cfg.min_std)
        mean = cfg.mean_scale * torch.tanh(mean / cfg.mean_scale)
        return TanhGaussian(mean, F.softplus(std + self._raw_init_std) + cfg.min_std)


class ActorCritic(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, cfg: BehaviorConfig, adam_eps: float = 1e-7):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.actor = Actor(feat_dim, action_dim, cfg)
        self.head = ScalarHead(cfg.critic)
        self.value = mlp(feat_dim, self.head.size, cfg.layers, cfg.units, cfg.act, cfg.norm,
                         zero_out=cfg.critic == "twohot")
        if cfg.has_target:
            self.target = copy.deepcopy(self.value).requires_grad_(False)
        if cfg.target_every:
            self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        if cfg.return_norm:
            self.register_buffer("return_scale", torch.ones(()))
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), cfg.actor_lr, eps=adam_eps)
        self.value_opt = torch.optim.Adam(self.value.parameters(), cfg.value_lr, eps=adam_eps)

    def state_value(self, feat: torch.Tensor, target: bool = False) -> torch.Tensor:
        """V(s) (of the slow target with ``target``) in fp32 even under bf16 autocast: bf16's 8-bit
        mantissa would round values that differ by less than ~0.4% (the candidates of value
        learning) to the same number."""
        net = self.target if target and self.cfg.has_target else self.value
        with torch.autocast(feat.device.type, enabled=False):
            return self.head.mean(net(feat.float()))

    @torch.no_grad()
    def update_return_scale(self, returns: torch.Tensor, decay: float = 0.99) -> torch.Tensor:
        """The EMA of the returns' 5th-95th percentile range, at least 1 (small returns are not scaled up)."""
        lo, hi = torch.quantile(returns.float().flatten(), torch.tensor([0.05, 0.95], device=returns.device))
        self.return_scale.mul_(decay).add_((1 - decay) * (hi - lo))
        return self.return_scale.clamp(min=1.0)

    def imagine(self, start, dynamics) -> Imagined:
        """Trajectories of ``horizon`` actions from ``start``."""
        state, feats, log_probs, entropies, saturated, stds = start, [], [], [], [], []
        for _ in range(self.cfg.horizon):
            dist = self.actor(dynamics.feature(state).detach())
            action, raw = dist.rsample_raw()
            log_probs.append(dist.log_prob_raw(raw.detach()))
            entropies.append(dist.entropy(raw))
            saturated.append((dist.mode().detach().abs() > 0.99).float().mean())
            stds.append(dist.std.detach().mean())
            state = dynamics.img_step(state, action)
            feats.append(dynamics.feature(state))
        return Imagined(torch.stack(feats), torch.stack(log_probs), torch.stack(entropies),
                        torch.stack(saturated).mean(), torch.stack(stds).mean())

    @torch.no_grad()
    def _follow_target(self) -> None:
        """The EMA target's step after each value update (``target_every``'s copies happen before the update)."""
        if self.cfg.target_ema:
            for t, p in zip(self.target.parameters(), self.value.parameters(), strict=True):
                t.lerp_(p, self.cfg.target_ema)

    def update(self, start, dynamics, reward_fn, autocast=contextlib.nullcontext) -> dict[str, torch.Tensor]:
        """One actor and one value step on trajectories imagined from the (detached) ``start`` states; the
        metrics stay tensors (``device.to_floats`` copies them to the host together)."""
        cfg = self.cfg
        if cfg.target_every:
            if self.updates % cfg.target_every == 0:
                self.target.load_state_dict(self.value.state_dict())
            self.updates += 1
        with autocast():
            traj = self.imagine(start, dynamics)
            reward = reward_fn(traj.feats)
            value = self.state_value(traj.feats, target=True)
        returns = lambda_return(reward[:-1], value[:-1], value[-1], cfg.gamma, cfg.lam)
        discount = cfg.gamma ** torch.arange(returns.shape[0], device=returns.device, dtype=returns.dtype)[:, None]
        scale = self.update_return_scale(returns) if cfg.return_norm else 1.0
        actor_loss = torch.zeros((), device=returns.device)
        if cfg.actor_grad_mix < 1:  # dynamics backprop: the returns' gradient through the model
            actor_loss = actor_loss - (1 - cfg.actor_grad_mix) * (discount * returns).mean() / scale
        if cfg.actor_grad_mix > 0:  # REINFORCE: log π(a_t | s_{t−1}) times the advantage over V(s_{t−1})
            with torch.no_grad(), autocast():
                before = torch.cat([dynamics.feature(start)[None], traj.feats[:-2]], 0)
                advantage = (returns - self.state_value(before, target=True)) / scale
            actor_loss = actor_loss - cfg.actor_grad_mix * (discount * traj.log_prob[:-1] * advantage).mean()
        if cfg.actor_entropy:
            actor_loss = actor_loss - cfg.actor_entropy * (discount * traj.entropy[:-1]).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        # Only the actor learns from its loss: the dynamics, reward and critic it flows through keep their weights'
        # gradients uncomputed (and, requiring grad, their bf16 casts cached by autocast for the whole rollout).
        actor_loss.backward(inputs=list(self.actor.parameters()))
        actor_norm = nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
        self.actor_opt.step()

        feats = traj.feats[:-1].detach()
        with autocast(), torch.autocast(feats.device.type, enabled=False):
            out = self.value(feats.float())
        value_loss = (discount * self.head.nll(out, returns.detach())).mean()
        if cfg.value_reg:  # DreamerV3: stay near the target's predictions
            value_loss = value_loss + cfg.value_reg * (discount * self.head.nll(out, value[:-1].detach())).mean()
        self.value_opt.zero_grad(set_to_none=True)
        value_loss.backward()
        value_norm = nn.utils.clip_grad_norm_(self.value.parameters(), cfg.grad_clip)
        self.value_opt.step()
        self._follow_target()
        # No discounted sum of imagined rewards exceeds max(r) / (1 − γ): a value above it is extrapolation.
        bound = reward.detach().max().clamp(min=0) / (1 - cfg.gamma)
        return {"behavior/actor_loss": actor_loss, "behavior/value_loss": value_loss,
                "behavior/imagined_reward": reward.mean(), "behavior/value": value.mean(),
                "behavior/value_max": value.max(), "behavior/value_bound": bound,
                "behavior/actor_grad_norm": actor_norm, "behavior/value_grad_norm": value_norm,
                "behavior/action_saturation": traj.saturation, "behavior/actor_std": traj.std,
                "behavior/entropy": traj.entropy.mean()} | (
                    {"behavior/return_scale": scale} if cfg.return_norm else {})
