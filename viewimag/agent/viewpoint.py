"""The viewpoint policy π_ω(v | s_t) and value learning (the paper's Algorithm 1 and Appendix C).

s_t, the viewpoint policy's input, is the agent's state *before* the imagined view is known: the
RSSM prior of step t (from the previous posterior and action) together with the embedding of the
real view o_t, both detached. The policy is a categorical distribution over the N candidates.

Value learning: for a state s_t from the replay batch, every candidate v_i is imagined from o_t,
the posterior s_t(o_t, õ_t(v_i)) is formed from the shared prior and the pair's embedding, the
critic V_ψ scores it (with the posterior mean as the stochastic state, so that the scores are not
noisy), and π_ω is trained by cross-entropy toward v* = argmax_i V_ψ.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from viewimag.agent.networks import mlp
from viewimag.agent.rssm import State
from viewimag.errors import UserError

MODES = ("none", "random", "learn")  # baselines, vi-random-N, vi-learn-N


@dataclass
class ViewpointConfig:
    mode: str = "none"
    candidates: str = "3"  # the candidate set V: a named set (3, 22), a list, or a file
    layers: int = 2
    units: int = 200
    lr: float = 3e-4
    value_steps: int = 1  # value-learning steps per training update
    value_states: int = 32  # states per value-learning step (drawn from the replay batch's pool states)
    pool_stride: int = 10  # every k-th step of a collected episode has all N candidates imagined
    pool_episodes: int = 200  # value learning draws from the pools of this many latest episodes (memory)
    sample_train: bool = True  # sample v ~ π while collecting (else its most likely viewpoint)
    sample_test: bool = False  # at test: the most likely viewpoint unless set
    # Options beyond the paper (0: off, as the paper states value learning).
    # while collecting, v ~ (1 - explore)·π + explore·uniform: every view keeps being seen (the episode
    # records π's probabilities, not the mixture's); needs sample_train
    explore: float = 0.0
    # 0: π's target is the one-hot argmax of the candidates' values; > 0: the soft target
    # softmax(z / target_temperature), z the values relative to the candidates' mean in units of their
    # spread ((V - mean) / std over the N candidates), so that the temperature does not depend on the
    # return's scale and near-ties share the target
    target_temperature: float = 0.0
    # Sticky viewpoints: a choice is held for this many agent steps (1: the paper, a new choice every step), so
    # that the second view's pose changes k times less often
    hold: int = 1

    def validate(self) -> None:
        if self.mode not in MODES:
            raise UserError(f"agent.viewpoint.mode={self.mode}: expected one of {', '.join(MODES)}")
        for key in ("value_steps", "value_states", "pool_stride", "pool_episodes", "layers", "units", "hold"):
            if getattr(self, key) <= 0:
                raise UserError(f"agent.viewpoint.{key}={getattr(self, key)}: must be positive")
        if not 0 <= self.explore <= 1:
            raise UserError(f"agent.viewpoint.explore={self.explore}: a probability, in [0, 1]")
        if self.explore > 0 and not self.sample_train:
            raise UserError(f"agent.viewpoint.explore={self.explore} mixes into sampled choices: it needs "
                            "agent.viewpoint.sample_train=true (collection takes π's most likely viewpoint otherwise)")
        if self.target_temperature < 0:
            raise UserError(f"agent.viewpoint.target_temperature={self.target_temperature}: must be >= 0 "
                            "(0: the paper's one-hot argmax)")


class ViewpointPolicy(nn.Module):
    def __init__(self, state_dim: int, candidates: int, cfg: ViewpointConfig):
        super().__init__()
        self.net = mlp(state_dim, candidates, cfg.layers, cfg.units)
        self.opt = torch.optim.Adam(self.net.parameters(), cfg.lr)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """Logits (..., N) of π(v | s)."""
        return self.net(s).float()


def policy_input(prior: State, real_embed: torch.Tensor) -> torch.Tensor:
    """s_t: the prior's feature and the real view's embedding (detached: π does not train them)."""
    return torch.cat([prior.stoch, prior.deter, real_embed.float()], -1).detach()


def candidate_values(agent, prior: State, real_embed: torch.Tensor, cand_embed: torch.Tensor) -> torch.Tensor:
    """V_ψ(s_t(o_t, õ_t(v_i))) (S, N) for S states: prior (S, ·), real_embed (S, D), cand_embed (S, N, D)."""
    S, N = cand_embed.shape[:2]
    embed = torch.cat([real_embed[:, None].expand(S, N, -1), cand_embed], -1).float()
    with torch.autocast(embed.device.type, enabled=False):  # fp32: candidates differ by small margins
        post = agent.wm.rssm.posterior(prior.map(lambda x: x[:, None].expand(S, N, -1).float()), embed)
        return agent.ac.state_value(torch.cat([post.mean, post.deter], -1))


def value_target(values: torch.Tensor, temperature: float = 0.0) -> torch.Tensor:
    """π's target (S, N) from the candidates' values (S, N): the one-hot argmax (temperature 0, the paper),
    or softmax of the standardised values over temperature."""
    if temperature == 0:
        return F.one_hot(values.argmax(-1), values.shape[-1]).float()
    z = (values - values.mean(-1, keepdim=True)) / values.std(-1, keepdim=True).clamp_min(1e-6)
    return (z / temperature).softmax(-1)


def value_learning_step(policy: ViewpointPolicy, s: torch.Tensor, values: torch.Tensor,
                        temperature: float = 0.0) -> dict[str, float]:
    """One cross-entropy step of π toward the target of the candidates' values (S, N)."""
    target = value_target(values.float(), temperature)
    logits = policy(s)
    loss = F.cross_entropy(logits, target)
    policy.opt.zero_grad(set_to_none=True)
    loss.backward()
    policy.opt.step()
    probs = logits.detach().softmax(-1)
    entropy = -(probs * probs.clamp_min(1e-12).log()).sum(-1).mean()
    return {"viewpoint/value_loss": loss.detach(), "viewpoint/policy_entropy": entropy.detach(),
            "viewpoint/agreement": (logits.argmax(-1) == values.argmax(-1)).float().mean()}
