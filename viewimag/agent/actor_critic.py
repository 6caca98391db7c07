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

import torch
from torch import nn
from torch.nn import functional as F

from viewimag.agent.networks import mlp


@dataclass
class BehaviorConfig:
    horizon: int = 15
    gamma: float = 0.99
    lam: float = 0.95
    actor_lr: float = 8e-5
    value_lr: float = 8e-5
    layers: int = 4
    units: int = 400
    grad_clip: float = 100.0
    init_std: float = 5.0
    min_std: float = 1e-4
    mean_scale: float = 5.0
    actor_entropy: float = 0.0  # weight of an entropy bonus in the actor loss (DreamerV1: none; V2: 1e-4)
    return_norm: bool = False  # DreamerV3: returns / max(1, EMA of their 95th - 5th percentile) in the actor loss
    target_every: int = 0  # updates between copies of the value model into the slow target the λ-returns
    # bootstrap from (DreamerV2: 100); 0: the λ-returns bootstrap from the value model itself (DreamerV1)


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


class TanhGaussian:
    """tanh of a diagonal Gaussian: the action distribution of DreamerV1's actor."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.mean, self.std = mean, std

    def rsample(self) -> torch.Tensor:
        return torch.tanh(self.mean + self.std * torch.randn_like(self.std))

    def rsample_log_prob(self) -> tuple[torch.Tensor, torch.Tensor]:
        """A sample and its log-density, computed from the pre-tanh value (stable where tanh saturates)."""
        eps = torch.randn_like(self.std)
        u = self.mean + self.std * eps
        normal = -0.5 * eps**2 - torch.log(self.std) - 0.5 * math.log(2 * math.pi)
        log_det = 2 * (math.log(2) - u - F.softplus(-2 * u))  # log(1 - tanh(u)^2)
        return torch.tanh(u), (normal - log_det).sum(-1)

    def mode(self) -> torch.Tensor:
        return torch.tanh(self.mean)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Change of variables: log N(atanh a; μ, σ) − log(1 − a²), summed over dimensions."""
        action = action.clamp(-1 + 1e-6, 1 - 1e-6)
        u = torch.atanh(action)
        normal = -0.5 * ((u - self.mean) / self.std) ** 2 - torch.log(self.std) - 0.5 * math.log(2 * math.pi)
        return (normal - torch.log1p(-action**2)).sum(-1)


class Actor(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, cfg: BehaviorConfig):
        super().__init__()
        self.cfg = cfg
        self.net = mlp(feat_dim, 2 * action_dim, cfg.layers, cfg.units)
        self._raw_init_std = math.log(math.exp(cfg.init_std) - 1)

    def forward(self, feat: torch.Tensor) -> TanhGaussian:
        mean, std = self.net(feat).float().chunk(2, -1)
        mean = self.cfg.mean_scale * torch.tanh(mean / self.cfg.mean_scale)
        return TanhGaussian(mean, F.softplus(std + self._raw_init_std) + self.cfg.min_std)


@contextlib.contextmanager
def frozen(*modules: nn.Module):
    """Gradients flow through these modules' activations but not into their parameters."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class ActorCritic(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, cfg: BehaviorConfig, adam_eps: float = 1e-7):
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(feat_dim, action_dim, cfg)
        self.value = mlp(feat_dim, 1, cfg.layers, cfg.units)
        if cfg.target_every:
            self.target = copy.deepcopy(self.value).requires_grad_(False)
            self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        if cfg.return_norm:
            self.register_buffer("return_scale", torch.ones(()))
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), cfg.actor_lr, eps=adam_eps)
        self.value_opt = torch.optim.Adam(self.value.parameters(), cfg.value_lr, eps=adam_eps)

    def state_value(self, feat: torch.Tensor, target: bool = False) -> torch.Tensor:
        """V(s) (of the slow target with ``target``) in fp32 even under bf16 autocast: bf16's 8-bit
        mantissa would round values that differ by less than ~0.4% (the candidates of value
        learning) to the same number."""
        net = self.target if target and self.cfg.target_every else self.value
        with torch.autocast(feat.device.type, enabled=False):
            return net(feat.float()).squeeze(-1)

    @torch.no_grad()
    def update_return_scale(self, returns: torch.Tensor, decay: float = 0.99) -> torch.Tensor:
        """The EMA of the returns' 5th-95th percentile range, at least 1 (small returns are not scaled up)."""
        lo, hi = torch.quantile(returns.float().flatten(), torch.tensor([0.05, 0.95], device=returns.device))
        self.return_scale.mul_(decay).add_((1 - decay) * (hi - lo))
        return self.return_scale.clamp(min=1.0)

    def imagine(self, start, dynamics) -> torch.Tensor:
        """Features (horizon, N, F) of the states after each imagined action from ``start``."""
        state, feats, self._entropy, saturated = start, [], [], []
        for _ in range(self.cfg.horizon):
            dist = self.actor(dynamics.feature(state).detach())
            action, log_prob = dist.rsample_log_prob()
            saturated.append((dist.mode().detach().abs() > 0.99).float().mean())
            self._entropy.append(-log_prob)  # a one-sample estimate of the entropy
            state = dynamics.img_step(state, action)
            feats.append(dynamics.feature(state))
        self._saturation = torch.stack(saturated).mean().item()  # share of |tanh(mean)| > 0.99: a collapsed actor
        return torch.stack(feats, 0)

    def update(self, start, dynamics, reward_fn, frozen_modules: tuple[nn.Module, ...] = (),
               autocast=contextlib.nullcontext) -> dict[str, float]:
        """One actor and one value step on trajectories imagined from the (detached) ``start`` states."""
        if self.cfg.target_every:
            if self.updates % self.cfg.target_every == 0:
                self.target.load_state_dict(self.value.state_dict())
            self.updates += 1
        with frozen(*frozen_modules), autocast():
            feats = self.imagine(start, dynamics)
            reward = reward_fn(feats)
            value = self.state_value(feats, target=True)
        returns = lambda_return(reward[:-1], value[:-1], value[-1], self.cfg.gamma, self.cfg.lam)
        discount = self.cfg.gamma ** torch.arange(returns.shape[0], device=returns.device, dtype=returns.dtype)
        scale = self.update_return_scale(returns) if self.cfg.return_norm else 1.0
        actor_loss = -(discount[:, None] * returns).mean() / scale
        if self.cfg.actor_entropy:
            actor_loss = actor_loss - self.cfg.actor_entropy * torch.stack(self._entropy[:-1]).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_norm = nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.grad_clip)
        self.actor_opt.step()

        with autocast():
            value_pred = self.state_value(feats[:-1].detach())
        value_loss = (discount[:, None] * 0.5 * (value_pred - returns.detach()) ** 2).mean()
        self.value_opt.zero_grad(set_to_none=True)
        value_loss.backward()
        value_norm = nn.utils.clip_grad_norm_(self.value.parameters(), self.cfg.grad_clip)
        self.value_opt.step()
        return {"behavior/actor_loss": actor_loss.item(), "behavior/value_loss": value_loss.item(),
                "behavior/imagined_reward": reward.mean().item(), "behavior/value": value.mean().item(),
                "behavior/actor_grad_norm": actor_norm.item(), "behavior/value_grad_norm": value_norm.item(),
                "behavior/action_saturation": self._saturation} | (
                    {"behavior/return_scale": float(scale)} if self.cfg.return_norm else {})
