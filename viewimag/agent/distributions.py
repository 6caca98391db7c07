"""The distributions of the agent's heads: the actor's two action distributions and the two ways a
network's output can stand for a scalar (reward, value).

Actions: ``TanhGaussian`` (DreamerV1: tanh of a Gaussian) and ``BoundedNormal`` (DreamerV3: a
Gaussian with a tanh mean and a std kept in [min, max], its samples clipped to the action box).
Both draw a *raw* sample (the Gaussian's, before tanh or clipping): the action is a function of it,
and its log-density under the distribution is what REINFORCE differentiates.

Scalars: ``mse`` (one output, a unit-variance Gaussian: DreamerV1) or ``twohot`` (DreamerV3: a
softmax over bins equally spaced in symlog space, trained by cross-entropy on the two-hot encoding
of the symlog of the target), which keeps gradients the same size whatever the scale of returns.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_density(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; μ, σ) per dimension."""
    return -0.5 * ((x - mean) / std) ** 2 - torch.log(std) - LOG_SQRT_2PI


class TanhGaussian:
    """tanh of a diagonal Gaussian: the action distribution of DreamerV1's actor."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.mean, self.std = mean, std

    def rsample_raw(self) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and the pre-tanh sample it came from."""
        u = self.mean + self.std * torch.randn_like(self.std)
        return torch.tanh(u), u

    def rsample(self) -> torch.Tensor:
        return self.rsample_raw()[0]

    def log_prob_raw(self, u: torch.Tensor) -> torch.Tensor:
        """log-density of the action tanh(u), from the pre-tanh u (stable where tanh saturates)."""
        log_det = 2 * (math.log(2) - u - F.softplus(-2 * u))  # log(1 - tanh(u)^2)
        return (gaussian_log_density(u, self.mean, self.std) - log_det).sum(-1)

    def entropy(self, u: torch.Tensor) -> torch.Tensor:
        """A one-sample estimate at the reparameterised sample u (no closed form under tanh)."""
        return -self.log_prob_raw(u)

    def rsample_log_prob(self) -> tuple[torch.Tensor, torch.Tensor]:
        """A sample and its log-density."""
        action, u = self.rsample_raw()
        return action, self.log_prob_raw(u)

    def mode(self) -> torch.Tensor:
        return torch.tanh(self.mean)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Change of variables: log N(atanh a; μ, σ) − log(1 − a²), summed over dimensions."""
        action = action.clamp(-1 + 1e-6, 1 - 1e-6)
        return (gaussian_log_density(torch.atanh(action), self.mean, self.std) - torch.log1p(-action**2)).sum(-1)


class BoundedNormal:
    """A diagonal Gaussian whose mean lies in [-1, 1] (the caller squashes it) and whose std the caller
    bounds; actions are its samples clipped to [-1, 1]. The mean never saturates a derivative: the
    gradient of an action in the box is 1 with respect to the mean."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.mean, self.std = mean, std

    def rsample_raw(self) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.mean + self.std * torch.randn_like(self.std)
        return x.clamp(-1, 1), x

    def rsample(self) -> torch.Tensor:
        return self.rsample_raw()[0]

    def log_prob_raw(self, x: torch.Tensor) -> torch.Tensor:
        return gaussian_log_density(x, self.mean, self.std).sum(-1)

    def entropy(self, x: torch.Tensor | None = None) -> torch.Tensor:
        """The Gaussian's entropy (closed form; the sample is not needed)."""
        return (torch.log(self.std) + LOG_SQRT_2PI + 0.5).sum(-1)

    def mode(self) -> torch.Tensor:
        return self.mean

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return self.log_prob_raw(action)


ACTION_DISTS = ("tanh_normal", "bounded_normal")


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


def twohot(x: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """(..., K) weights on the two bins around each x (clipped to the bins' range) whose weighted mean is x."""
    x = x.clamp(bins[0], bins[-1])
    lo = (torch.searchsorted(bins, x.contiguous(), right=True) - 1).clamp(0, len(bins) - 2)
    w_hi = (x - bins[lo]) / (bins[lo + 1] - bins[lo])
    out = torch.zeros(*x.shape, len(bins), dtype=x.dtype, device=x.device)
    out.scatter_(-1, lo[..., None], (1 - w_hi)[..., None])
    out.scatter_add_(-1, (lo + 1)[..., None], w_hi[..., None])
    return out


SCALAR_HEADS = ("mse", "twohot")


class ScalarHead:
    """How a network's output stands for a scalar: its width, the scalar it predicts and the
    negative log-likelihood of a target (to minimise)."""

    def __init__(self, kind: str, bins: int = 255, limit: float = 20.0):
        if kind not in SCALAR_HEADS:
            raise ValueError(f"unknown scalar head '{kind}'; valid: {', '.join(SCALAR_HEADS)}")
        self.kind = kind
        self.size = 1 if kind == "mse" else bins
        self._bins = torch.linspace(-limit, limit, bins)

    def bins(self, like: torch.Tensor) -> torch.Tensor:
        return self._bins.to(like.device)

    def mean(self, out: torch.Tensor) -> torch.Tensor:
        out = out.float()
        if self.kind == "mse":
            return out.squeeze(-1)
        return symexp((out.softmax(-1) * self.bins(out)).sum(-1))

    def nll(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """−log p(target): 0.5 (ŷ − y)² for mse (up to a constant), the cross-entropy for twohot."""
        out = out.float()
        if self.kind == "mse":
            return 0.5 * (out.squeeze(-1) - target) ** 2
        return -(twohot(symlog(target.float()), self.bins(out)) * out.log_softmax(-1)).sum(-1)
