"""The recurrent state-space model of DreamerV1: a deterministic GRU path and a Gaussian
stochastic state, a prior p(s_t | h_t) for imagination and a posterior q(s_t | h_t, e_t) given
the embedding of the observation."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F


class State(NamedTuple):
    mean: torch.Tensor
    std: torch.Tensor
    stoch: torch.Tensor
    deter: torch.Tensor

    def map(self, fn) -> State:
        return State(*(fn(x) for x in self))

    @staticmethod
    def stack(states: list[State], dim: int) -> State:
        return State(*(torch.stack(xs, dim) for xs in zip(*states, strict=True)))


def feature(state: State) -> torch.Tensor:
    return torch.cat([state.stoch, state.deter], -1)


def gaussian_kl(post: State, prior: State) -> torch.Tensor:
    """KL(post || prior) of diagonal Gaussians, summed over the stochastic dimensions."""
    var_ratio = (post.std / prior.std) ** 2
    mean_term = ((post.mean - prior.mean) / prior.std) ** 2
    return 0.5 * (var_ratio + mean_term - 1.0 - torch.log(var_ratio)).sum(-1)


def kl_loss(post: State, prior: State, free_nats: float, balance: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The KL term and the mean KL. ``balance`` 0 (DreamerV1): the mean KL, clipped below at
    ``free_nats`` (no gradient there). ``balance`` α in (0, 1) (DreamerV2, 0.8): α·KL(sg(post) ‖ prior)
    + (1 − α)·KL(post ‖ sg(prior)), each clipped: the same value, but the prior is trained toward the
    posterior with weight α and the posterior toward the prior with weight 1 − α."""
    kl = gaussian_kl(post, prior).mean()
    if not balance:
        return torch.clamp(kl, min=free_nats), kl
    to_prior = torch.clamp(gaussian_kl(post.map(torch.Tensor.detach), prior).mean(), min=free_nats)
    to_post = torch.clamp(gaussian_kl(post, prior.map(torch.Tensor.detach)).mean(), min=free_nats)
    return balance * to_prior + (1 - balance) * to_post, kl


class RSSM(nn.Module):
    def __init__(self, embed_dim: int, action_dim: int, deter: int = 200, stoch: int = 30, hidden: int = 200,
                 min_std: float = 0.1, pose_dim: int = 0):
        """``pose_dim`` > 0: the prior also takes the pose (``pose_dim`` features) of the view the step will be
        seen from, which is chosen before the observation; a step whose pose is not known yet passes none (zeros)."""
        super().__init__()
        self.deter_dim, self.stoch_dim, self.min_std, self.pose_dim = deter, stoch, min_std, pose_dim
        self.img_in = nn.Linear(stoch + action_dim, hidden)
        self.gru = nn.GRUCell(hidden, deter)
        self.img_out = nn.Sequential(nn.Linear(deter + pose_dim, hidden), nn.ELU(), nn.Linear(hidden, 2 * stoch))
        self.obs_out = nn.Sequential(nn.Linear(deter + embed_dim, hidden), nn.ELU(), nn.Linear(hidden, 2 * stoch))

    @property
    def feat_dim(self) -> int:
        return self.deter_dim + self.stoch_dim

    def feature(self, state: State) -> torch.Tensor:
        return feature(state)

    def initial(self, batch: int, device: torch.device | str) -> State:
        z = torch.zeros(batch, self.stoch_dim, device=device)
        return State(z, torch.ones_like(z), z, torch.zeros(batch, self.deter_dim, device=device))

    def _gaussian(self, x: torch.Tensor, deter: torch.Tensor) -> State:
        mean, std = x.float().chunk(2, -1)
        std = F.softplus(std) + self.min_std
        return State(mean, std, mean + std * torch.randn_like(std), deter.float())

    def img_step(self, state: State, action: torch.Tensor, pose: torch.Tensor | None = None) -> State:
        """The prior of the next step given the current state and action (and, for a model that takes it, the
        pose its view will be seen from)."""
        x = F.elu(self.img_in(torch.cat([state.stoch, action], -1)))
        return self.prior_at(self.gru(x.float(), state.deter.float()), pose)

    def prior_at(self, deter: torch.Tensor, pose: torch.Tensor | None = None) -> State:
        """The prior's stochastic state given its deterministic one (and, for a model that takes it, the pose its
        view will be seen from; zeros while none is chosen)."""
        if not self.pose_dim:
            return self._gaussian(self.img_out(deter), deter)
        pose = deter.new_zeros(*deter.shape[:-1], self.pose_dim) if pose is None else pose.to(deter.dtype)
        return self._gaussian(self.img_out(torch.cat([deter, pose], -1)), deter)

    def obs_step(self, state: State, action: torch.Tensor, embed: torch.Tensor,
                 pose: torch.Tensor | None = None) -> tuple[State, State]:
        """(posterior, prior) of the next step once its observation's embedding is known."""
        prior = self.img_step(state, action, pose)
        return self.posterior(prior, embed), prior

    def posterior(self, prior: State, embed: torch.Tensor) -> State:
        """The posterior of a step from its prior and its observation's embedding."""
        return self._gaussian(self.obs_out(torch.cat([prior.deter, embed], -1)), prior.deter)

    def observe(self, embed: torch.Tensor, action: torch.Tensor, state: State | None = None,
                poses: torch.Tensor | None = None) -> tuple[State, State]:
        """Filter a batch of sequences: embed (B, T, E), action (B, T, A) (the action *before* each step), and
        for a model whose prior takes it, each step's pose (B, T, pose_dim)."""
        if state is None:
            state = self.initial(embed.shape[0], embed.device)
        posts, priors = [], []
        for t in range(embed.shape[1]):
            state, prior = self.obs_step(state, action[:, t], embed[:, t], None if poses is None else poses[:, t])
            posts.append(state)
            priors.append(prior)
        return State.stack(posts, 1), State.stack(priors, 1)

    def imagine(self, actions: torch.Tensor, state: State, poses: torch.Tensor | None = None) -> State:
        """Open-loop priors for actions (B, T, A) from ``state`` (and the poses (B, T, pose_dim) the prior takes)."""
        priors = []
        for t in range(actions.shape[1]):
            state = self.img_step(state, actions[:, t], None if poses is None else poses[:, t])
            priors.append(state)
        return State.stack(priors, 1)


class PosedDynamics:
    """An RSSM whose imagined steps are all seen from fixed poses (B, pose_dim), one per start state: the
    dynamics that behaviour learning imagines through when the prior takes the view's pose (the start's view
    held)."""

    def __init__(self, rssm: RSSM, pose: torch.Tensor):
        self.rssm, self.pose = rssm, pose

    def img_step(self, state: State, action: torch.Tensor) -> State:
        return self.rssm.img_step(state, action, self.pose)

    def feature(self, state: State) -> torch.Tensor:
        return feature(state)
