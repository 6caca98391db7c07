"""The world model: multi-view encoder, RSSM, view decoder and reward model, trained on replayed
sequences by maximising the ELBO (image and reward log-likelihood, KL with free nats)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from viewimag.agent.distributions import SCALAR_HEADS, ScalarHead, symlog
from viewimag.agent.networks import POSE_DIM, MultiViewEncoder, ViewDecoder, mlp, pose_features, preprocess
from viewimag.agent.rssm import RSSM, State, feature, gaussian_kl, kl_loss
from viewimag.errors import UserError


@dataclass
class WorldModelConfig:
    cnn_depth: int = 32
    deter: int = 200
    stoch: int = 30
    hidden: int = 200
    reward_layers: int = 2
    reward_units: int = 400
    min_std: float = 0.1
    free_nats: float = 3.0
    kl_balance: float = 0.0  # 0: DreamerV1's KL; DreamerV2's balancing: 0.8 (see rssm.kl_loss)
    kl_scale: float = 1.0
    lr: float = 6e-4
    grad_clip: float = 100.0
    reward_head: str = "mse"  # mse (DreamerV1) or twohot (DreamerV3: symlog two-hot bins, zero-initialised output)
    # Reconstruct the images of every k-th step of each sequence only (DreamerV1: 1, every step); every step is
    # still encoded and filtered. A change of the maths that saves decoder work (docs/agent.md, "Cheaper updates").
    decode_stride: int = 1
    # The prior of a step takes the pose of the step's last view (view-imagination's imagined view): the viewpoint
    # is chosen before the observation, like an action of the observation process (False: DreamerV1; docs/
    # view-imagination.md, "Levers")
    prior_pose: bool = False
    # View masking while training the world model (MV-MWM): each step's views after the first are hidden from the
    # posterior with this probability (their embedding slots zeroed) and still reconstructed, so that the state
    # holds what the first view shows and the others only add to it (0: off, DreamerV1)
    view_dropout: float = 0.0
    # The views' poses also scale and shift the channels of every layer (FiLM) of the encoder, the decoder or both,
    # so that how a view looks can depend on where it is seen from multiplicatively, not through one added term
    # (none: DreamerV1's networks with the pose input; docs/view-imagination.md, "Levers")
    pose_film: str = "none"

    def validate(self) -> None:
        if self.reward_head not in SCALAR_HEADS:
            raise UserError(f"agent.model.reward_head={self.reward_head}: valid: {', '.join(SCALAR_HEADS)}")
        if not 0 <= self.view_dropout < 1:
            raise UserError(f"agent.model.view_dropout={self.view_dropout}: a probability, in [0, 1)")
        if self.pose_film not in POSE_FILM:
            raise UserError(f"agent.model.pose_film={self.pose_film}: valid: {', '.join(POSE_FILM)}")
        if self.decode_stride < 1:
            raise UserError(f"agent.model.decode_stride={self.decode_stride}: must be >= 1")


POSE_FILM = ("none", "encoder", "decoder", "both")
PROPRIO_LAYERS, PROPRIO_UNITS = 2, 200  # the proprioception's encoder and decoder MLPs


class WorldModel(nn.Module):
    def __init__(self, views: int, action_dim: int, cfg: WorldModelConfig, proprio_dim: int = 0):
        """``proprio_dim`` > 0: the robot's proprioception (P,) is embedded beside the views and
        reconstructed from the latent state, in symlog space (DreamerV3's vector inputs)."""
        super().__init__()
        cfg.validate()
        self.cfg, self.proprio_dim = cfg, proprio_dim
        self.encoder = MultiViewEncoder(views, cfg.cnn_depth, film=cfg.pose_film in ("encoder", "both"))
        embed_dim = self.encoder.out_dim
        if proprio_dim:
            self.proprio_encoder = mlp(proprio_dim, PROPRIO_UNITS, PROPRIO_LAYERS - 1, PROPRIO_UNITS)
            embed_dim += PROPRIO_UNITS
        self.rssm = RSSM(embed_dim, action_dim, cfg.deter, cfg.stoch, cfg.hidden, cfg.min_std,
                         POSE_DIM if cfg.prior_pose else 0)
        if proprio_dim:
            self.proprio_decoder = mlp(self.rssm.feat_dim, proprio_dim, PROPRIO_LAYERS, PROPRIO_UNITS)
        self.decoder = ViewDecoder(self.rssm.feat_dim, cfg.cnn_depth, film=cfg.pose_film in ("decoder", "both"))
        self.reward_head = ScalarHead(cfg.reward_head)
        self.reward = mlp(self.rssm.feat_dim, self.reward_head.size, cfg.reward_layers, cfg.reward_units,
                          zero_out=cfg.reward_head == "twohot")

    def embed(self, images: torch.Tensor, c2w: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """The embedding of a step's observation: its views and, for a model that takes it, the proprioception."""
        embed = self.encoder(images, pose_features(c2w))
        if not self.proprio_dim:
            return embed
        return torch.cat([embed, self.proprio_embedding(proprio).to(embed.dtype)], -1)

    def proprio_embedding(self, proprio: torch.Tensor | None) -> torch.Tensor | None:
        """The proprioception's part (..., PROPRIO_UNITS) of a step's embedding, last in it; None for a model that
        does not take it."""
        if not self.proprio_dim:
            return None
        if proprio is None:
            raise ValueError("this world model takes the proprioception (agent.proprio=true): pass it")
        return self.proprio_encoder(symlog(proprio.float()))

    def prior_poses(self, c2w: torch.Tensor) -> torch.Tensor | None:
        """What the prior takes of the poses c2w (..., V, 4, 4) of a step's views: the last view's features (with
        ``prior_pose``), else None."""
        return pose_features(c2w[..., -1, :, :]).float() if self.cfg.prior_pose else None

    def mask_views(self, embed: torch.Tensor) -> torch.Tensor:
        """The embedding (B, T, E) with the slots of the views after the first zeroed at a ``view_dropout`` share of
        the steps (one draw per step for all of them)."""
        D, V = self.encoder.view_dim, self.encoder.views
        hide = torch.rand(embed.shape[:2], device=embed.device) < self.cfg.view_dropout
        keep = torch.ones(*embed.shape[:2], embed.shape[-1], device=embed.device, dtype=embed.dtype)
        keep[..., D:V * D] = (~hide).to(embed.dtype)[..., None]
        return embed * keep

    def predict_reward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.reward_head.mean(self.reward(feat))

    def decode(self, feat: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
        """Mean images (..., V, 3, H, W) in [-0.5, 0.5] for the views with poses c2w (..., V, 4, 4)."""
        return self.decoder(feat, pose_features(c2w)).float()

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, State, dict[str, torch.Tensor]]:
        """ELBO loss of a batch of sequences: images (B, T, V, H, W, 3), c2w (B, T, V, 4, 4),
        action (B, T, A) (the action that led to each step), reward (B, T) and, for a model that takes it,
        proprio (B, T, P)."""
        embed = self.embed(batch["images"], batch["c2w"], batch.get("proprio"))
        if self.cfg.view_dropout and self.encoder.views > 1:
            embed = self.mask_views(embed)
        post, prior = self.rssm.observe(embed, batch["action"], poses=self.prior_poses(batch["c2w"]))
        feat = feature(post)
        # The image's unit-variance Gaussian log-likelihood, up to constants: a sum of squared errors, averaged over
        # the reconstructed steps (all of them, or every ``decode_stride``-th).
        k = self.cfg.decode_stride
        recon = self.decode(feat[:, ::k], batch["c2w"][:, ::k]) - preprocess(batch["images"][:, ::k])
        image_loss = 0.5 * (recon**2).sum((-4, -3, -2, -1))
        reward_loss = self.reward_head.nll(self.reward(feat), batch["reward"])
        kl_term, kl = kl_loss(post, prior, self.cfg.free_nats, self.cfg.kl_balance)
        loss = self.cfg.kl_scale * kl_term + image_loss.mean() + reward_loss.mean()
        metrics = {"model/image_loss": image_loss.mean(), "model/reward_loss": reward_loss.mean(), "model/kl": kl}
        if self.proprio_dim:
            proprio_loss = 0.5 * ((self.proprio_decoder(feat).float() - symlog(batch["proprio"].float())) ** 2).sum(-1)
            loss = loss + proprio_loss.mean()
            metrics["model/proprio_loss"] = proprio_loss.mean()
        metrics["model/loss"] = loss
        return loss, post, {k: v.detach() for k, v in metrics.items()}

    @torch.no_grad()
    def scores(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-step measures of how well the model explains a batch of sequences (the inputs of ``loss``),
        every step reconstructed whatever ``decode_stride``: ``kl`` (B, T), the posterior–prior KL;
        ``image_loss`` (B, T, V), each view's summed squared error / 2 (the loss's units); ``reward_loss`` (B, T)."""
        embed = self.embed(batch["images"], batch["c2w"], batch.get("proprio"))
        post, prior = self.rssm.observe(embed, batch["action"], poses=self.prior_poses(batch["c2w"]))
        feat = feature(post)
        recon = self.decode(feat, batch["c2w"]) - preprocess(batch["images"])
        return {"kl": gaussian_kl(post, prior).float(), "image_loss": 0.5 * (recon.float() ** 2).sum((-3, -2, -1)),
                "reward_loss": self.reward_head.nll(self.reward(feat), batch["reward"]).float()}
