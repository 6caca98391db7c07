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
from viewimag.agent.rssm import State, gaussian_kl
from viewimag.errors import UserError

MODES = ("none", "random", "learn")  # baselines, vi-random-N, vi-learn-N
SCORES = ("value", "kl")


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
    # What π's target scores the candidates by: the critic's value of each candidate's posterior (value, the
    # paper) or the information the candidate's view adds, the KL of that posterior from the shared prior (kl) ...
    score: str = "value"
    # ... which critic scores them: the online one (the paper) or the slow EMA target (agent.behavior.target_ema)
    critic: str = "online"
    # ... and the units of target_temperature: the candidates' own spread per state (state) or the return scale
    # of behaviour learning (return: a tie stays a tie, however small the values' spread)
    target_units: str = "state"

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
        for key, valid in (("score", SCORES), ("critic", ("online", "ema")), ("target_units", ("state", "return"))):
            if getattr(self, key) not in valid:
                raise UserError(f"agent.viewpoint.{key}={getattr(self, key)}: valid: {', '.join(valid)}")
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


def policy_input(prior: State, real_embed: torch.Tensor, proprio_embed: torch.Tensor | None = None) -> torch.Tensor:
    """s_t: the prior's feature and the real view's embedding, and the proprioception's for a model that takes it
    (detached: π does not train them)."""
    extra = [] if proprio_embed is None else [proprio_embed.float()]
    return torch.cat([prior.stoch, prior.deter, real_embed.float(), *extra], -1).detach()


def candidate_posteriors(agent, prior: State, real_embed: torch.Tensor, cand_embed: torch.Tensor,
                         proprio_embed: torch.Tensor | None = None) -> tuple[State, State]:
    """(the prior, the posterior s_t(o_t, õ_t(v_i))), each (S, N, ·) in fp32, for S states and N candidates (the
    arguments as ``candidate_scores`` takes them)."""
    S, N = cand_embed.shape[:2]
    parts = [real_embed[:, None].expand(S, N, -1), cand_embed]
    if proprio_embed is not None:
        parts.append(proprio_embed[:, None].expand(S, N, -1).to(cand_embed.dtype))
    shared = prior.map(lambda x: x[:, None].expand(S, N, -1).float())
    return shared, agent.wm.rssm.posterior(shared, torch.cat(parts, -1).float())


def candidate_scores(agent, prior: State, real_embed: torch.Tensor, cand_embed: torch.Tensor,
                     proprio_embed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """For S states and N candidates (prior (S, ·), real_embed (S, D), cand_embed (S, N, D); for a model that takes
    the proprioception, its embedding (S, P), last in a step's embedding as in ``WorldModel.embed``), each (S, N):
    the online critic's V_ψ(s_t(o_t, õ_t(v_i))) (value), the EMA critic's (ema; the online one's without an EMA
    target), and KL(s_t(o_t, õ_t(v_i)) ‖ prior) (kl: what the candidate's view tells beyond the prior); and (S,) the
    online critic's value of the shared prior itself (prior_value: what the state is worth before any second view)."""
    with torch.autocast(cand_embed.device.type, enabled=False):  # fp32: candidates differ by small margins
        shared, post = candidate_posteriors(agent, prior, real_embed, cand_embed, proprio_embed)
        feat = torch.cat([post.mean, post.deter], -1)
        prior_feat = torch.cat([prior.mean, prior.deter], -1).float()
        return {"value": agent.ac.state_value(feat), "ema": agent.ac.state_value(feat, target=True),
                "kl": gaussian_kl(post, shared), "prior_value": agent.ac.state_value(prior_feat)}


def candidate_values(agent, prior: State, real_embed: torch.Tensor, cand_embed: torch.Tensor,
                     proprio_embed: torch.Tensor | None = None) -> torch.Tensor:
    """V_ψ(s_t(o_t, õ_t(v_i))) (S, N) of the online critic (``candidate_scores``)."""
    return candidate_scores(agent, prior, real_embed, cand_embed, proprio_embed)["value"]


def target_scores(scores: dict[str, torch.Tensor], cfg: ViewpointConfig) -> torch.Tensor:
    """What π's target ranks the candidates by (S, N), as ``cfg`` asks (score, critic)."""
    if cfg.score == "kl":
        return scores["kl"]
    return scores["ema" if cfg.critic == "ema" else "value"]


def value_target(values: torch.Tensor, temperature: float = 0.0, scale: float | torch.Tensor | None = None,
                 ) -> torch.Tensor:
    """π's target (S, N) from the candidates' values (S, N): the one-hot argmax (temperature 0, the paper),
    or softmax of the values relative to their mean over temperature, in units of their std per state or, given
    ``scale``, of that one number (the return scale: absolute units)."""
    if temperature == 0:
        return F.one_hot(values.argmax(-1), values.shape[-1]).float()
    unit = values.std(-1, keepdim=True).clamp_min(1e-6) if scale is None else scale
    return ((values - values.mean(-1, keepdim=True)) / unit / temperature).softmax(-1)


def value_learning_step(policy: ViewpointPolicy, s: torch.Tensor, values: torch.Tensor,
                        temperature: float = 0.0, scale: float | torch.Tensor | None = None) -> dict[str, float]:
    """One cross-entropy step of π toward the target of the candidates' values (S, N) (``value_target``)."""
    target = value_target(values.float(), temperature, scale)
    logits = policy(s)
    loss = F.cross_entropy(logits, target)
    policy.opt.zero_grad(set_to_none=True)
    loss.backward()
    policy.opt.step()
    probs = logits.detach().softmax(-1)
    entropy = -(probs * probs.clamp_min(1e-12).log()).sum(-1).mean()
    return {"viewpoint/value_loss": loss.detach(), "viewpoint/policy_entropy": entropy.detach()}


def _entropy(probs: torch.Tensor) -> torch.Tensor:
    return -(probs * probs.clamp_min(1e-12).log()).sum(-1)


def value_diagnostics(values: torch.Tensor, ema_values: torch.Tensor, logits: torch.Tensor,
                      visible: torch.Tensor | None = None, target: torch.Tensor | None = None,
                      ) -> dict[str, torch.Tensor]:
    """What value learning's target is made of, for S states of N candidates: ``values`` (S, N) of the critic that
    scores them, ``ema_values`` (S, N) of the EMA critic on the same states (their difference is the noise floor
    a preference must clear), π's ``logits`` (S, N) and, where known, which candidates see the target (S, N).

    spread: the candidates' std per state; gap: best minus second best; argmax_entropy: the entropy of the
    batch's argmax histogram (log N: every candidate as often); agreement: how often π's most likely candidate is
    the argmax; ema_gap: mean |online − EMA|, and ema_gap_centred the same of the values relative to each state's
    mean over candidates (what an argmax sees: a shift common to all candidates cancels); ema_agreement:
    how often the two critics' argmax agree; argmax_sees / uniform_sees: how often the argmax candidate (a
    uniform one) sees the target; policy_sees: how often π's most likely candidate sees it, and target_sees, given
    the ``target`` scores (S, N) π trains toward, where they are not ``values`` themselves (score=kl), how often
    their argmax does; value_vis_corr: the per-state correlation across candidates of value and visibility, over the
    states where some but not all candidates see it."""
    S, N = values.shape
    top2 = values.topk(2, -1).values
    best = values.argmax(-1)
    hist = torch.bincount(best, minlength=N).float() / S
    out = {"viewpoint/value_spread": values.std(-1).mean(), "viewpoint/value_gap": (top2[:, 0] - top2[:, 1]).mean(),
           "viewpoint/argmax_entropy": _entropy(hist),
           "viewpoint/ema_gap": (values - ema_values).abs().mean(),
           "viewpoint/ema_gap_centred": ((values - values.mean(-1, keepdim=True))
                                         - (ema_values - ema_values.mean(-1, keepdim=True))).abs().mean(),
           "viewpoint/ema_agreement": (ema_values.argmax(-1) == best).float().mean(),
           "viewpoint/agreement": (logits.argmax(-1) == best).float().mean()}
    if visible is None:
        return out
    vis = visible.float()
    out["viewpoint/argmax_sees"] = vis.gather(1, best[:, None]).mean()
    out["viewpoint/uniform_sees"] = vis.mean()
    out["viewpoint/policy_sees"] = vis.gather(1, logits.argmax(-1)[:, None]).mean()
    if target is not None and target is not values:  # π's target is another score than these values
        out["viewpoint/target_sees"] = vis.gather(1, target.argmax(-1)[:, None]).mean()
    mixed = (vis.sum(-1) > 0) & (vis.sum(-1) < N)
    if mixed.any():
        v, x = values[mixed] - values[mixed].mean(-1, keepdim=True), vis[mixed] - vis[mixed].mean(-1, keepdim=True)
        corr = (v * x).sum(-1) / (v.norm(dim=-1) * x.norm(dim=-1)).clamp_min(1e-12)
        out["viewpoint/value_vis_corr"] = corr.mean()
    return out
