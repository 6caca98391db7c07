"""View-Imagination in the loop: at each step the viewpoint policy (or a uniform draw) picks one
candidate viewpoint, the synthesizer imagines it from the real view, and the agent sees both.
At the end of a collected episode, every ``pool_stride``-th step has all N candidates imagined at
once (one batched call): these pool states are what value learning scores, and since the
synthesizer is frozen while the agent trains, each is imagined once and reused by every update
that samples it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from viewimag.agent.dreamer import Dreamer
from viewimag.agent.networks import pose_features
from viewimag.agent.rssm import State
from viewimag.agent.viewpoint import (
    candidate_scores,
    policy_input,
    target_scores,
    value_diagnostics,
    value_learning_step,
)
from viewimag.envs.cameras import Viewpoint
from viewimag.envs.tasks import ViewEnv
from viewimag.synthesis import make_synthesizer
from viewimag.synthesis.base import Scene, SynthesisConfig


def _rows(episode: dict[str, np.ndarray], key: str, t) -> np.ndarray | None:
    """``episode[key][t]``, or None for an episode recorded without it (by an older viewimag)."""
    return episode[key][t] if key in episode else None


class Imaginer:
    def __init__(self, env: ViewEnv, agent: Dreamer, candidates: list[Viewpoint], synthesis: SynthesisConfig):
        self.agent, self.cfg = agent, agent.cfg.viewpoint
        self.candidates = candidates
        self.synth = make_synthesizer(synthesis, agent.device)
        self.synth.check(env.config.task, candidates)
        c2w, K = env.cameras(candidates)
        self.c2w = torch.from_numpy(c2w).float()  # (N, 4, 4)
        self.K = torch.from_numpy(K).float()

    @property
    def n(self) -> int:
        return len(self.candidates)

    def choose(self, prior: State | None, real: np.ndarray, real_c2w: np.ndarray, sample: bool,
               rng: np.random.Generator, proprio: np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """A viewpoint index for this step and the policy's probabilities: uniform for vi-random and
        for the random-policy episodes of the prefill (``prior`` None). A sampled choice draws from π mixed
        with ``explore`` of the uniform distribution. ``proprio``: the step's, for a model that takes it."""
        if self.cfg.mode == "random" or self.agent.viewpoint is None or prior is None:
            return int(rng.integers(self.n)), np.full(self.n, 1 / self.n)
        agent = self.agent
        with torch.no_grad(), agent.autocast():
            e_real = agent.wm.encoder.embed_views(torch.from_numpy(real[None]).to(agent.device),
                                                  pose_features(torch.from_numpy(real_c2w[None]).to(agent.device)))
            e_proprio = self.proprio_embedding(None if proprio is None else torch.from_numpy(proprio[None]))
            s = policy_input(prior, e_real, e_proprio)
            probs = agent.viewpoint(s).softmax(-1)[0].cpu().numpy().astype(np.float64)
        probs /= probs.sum()
        if not sample:
            return int(probs.argmax()), probs
        return int(rng.choice(self.n, p=(1 - self.cfg.explore) * probs + self.cfg.explore / self.n)), probs

    def imagine(self, real: np.ndarray, real_c2w: np.ndarray, real_K: np.ndarray, states: np.ndarray, xml: str,
                targets: list[int], proprio: np.ndarray | None = None) -> np.ndarray:
        """Views (M, len(targets), H, W, 3) uint8 imagined from M real views (M, H, W, 3) (and the robot's
        proprioception (M, P), for synthesizers that take it)."""
        M = len(real)
        scene = Scene(torch.from_numpy(real[:, None]), torch.from_numpy(real_c2w[:, None]).float(),
                      torch.from_numpy(real_K[:, None]).float(), states, [xml] * M,
                      None if proprio is None else torch.from_numpy(proprio))
        # synthesizers choose their own precision: the agent's autocast must not reach them
        with torch.no_grad(), torch.autocast(self.agent.device.type, enabled=False):
            return self.synth.synthesize(scene, [self.candidates[i] for i in targets]).cpu().numpy()

    def pool(self, episode: dict[str, np.ndarray], real_K: np.ndarray, xml: str) -> dict[str, np.ndarray]:
        """All N candidates imagined at every ``pool_stride``-th step (from step 1: value learning needs
        the previous posterior)."""
        t = np.arange(1, len(episode["reward"]), self.cfg.pool_stride)
        real = episode["images"][t, 0]
        K = np.repeat(real_K[None], len(t), 0)
        images = self.imagine(real, episode["c2w"][t, 0], K, episode["sim_state"][t], xml, list(range(self.n)),
                              _rows(episode, "proprio", t))
        return {"pool_t": t, "pool_images": images}

    def value_learning(self, batch: dict[str, torch.Tensor], post: State, pool: dict[str, torch.Tensor],
                       rng: np.random.Generator) -> dict[str, float] | None:
        """``value_steps`` cross-entropy steps of π toward the critic's best candidate, on pool states of
        the replay batch (``pool``: batch row ``b``, step ``t`` and candidate images of each)."""
        agent, cfg = self.agent, self.cfg
        if len(pool["b"]) == 0:
            return None
        sums: dict[str, float] = {}
        values_sum = torch.zeros(self.n)
        scale = agent.ac.return_scale.clamp(min=1.0) if cfg.target_units == "return" else None
        for _ in range(cfg.value_steps):
            pick = torch.from_numpy(rng.permutation(len(pool["b"]))[:cfg.value_states])
            b, t = pool["b"][pick.to(pool["b"].device)], pool["t"][pick.to(pool["t"].device)]
            cand = pool["images"][pick].to(agent.device, non_blocking=True)  # only the states used go to the GPU
            with torch.no_grad():
                prev = post.map(lambda x, b=b, t=t: x[b, t - 1])
                with agent.autocast():
                    prior = agent.wm.rssm.img_step(prev, batch["action"][b, t])
                proprio = batch["proprio"][b, t] if "proprio" in batch else None
                s, scores = self.scores(prior, batch["images"][b, t, 0], batch["c2w"][b, t, 0], cand, proprio)
                logits = agent.viewpoint(s)
            visible = pool["visible"][pick] if "visible" in pool else None
            target = target_scores(scores, cfg)
            metrics = value_diagnostics(scores["value"], scores["ema"], logits, visible, target)
            metrics |= value_learning_step(agent.viewpoint, s, target, cfg.target_temperature, scale)
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) / cfg.value_steps
            values_sum += scores["value"].mean(0).cpu() / cfg.value_steps
        sums |= {f"viewpoint/value/{vp.name}": float(x) for vp, x in zip(self.candidates, values_sum, strict=True)}
        return sums

    def scores(self, prior: State, real: torch.Tensor, real_c2w: torch.Tensor, cand: torch.Tensor,
               proprio: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """For S states: π's input s_t (S, ·) and ``candidate_scores`` (each (S, N)) of the N candidates'
        images ``cand`` (S, N, H, W, 3), given each state's prior, real view (S, H, W, 3) and its pose (S, 4, 4),
        and its proprioception (S, P) for a model that takes it."""
        e_real, e_cand, e_proprio = self.embeddings(real, real_c2w, cand, proprio)
        with torch.no_grad(), self.agent.autocast():
            scores = candidate_scores(self.agent, prior, e_real, e_cand, e_proprio)
        return policy_input(prior, e_real, e_proprio), {k: v.float() for k, v in scores.items()}

    def embeddings(self, real: torch.Tensor, real_c2w: torch.Tensor, cand: torch.Tensor,
                   proprio: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The world model's embeddings (no gradients) of S states' real views, of their N candidates' images and
        of their proprioception (None where the model does not take it): the inputs of ``candidate_scores``."""
        agent = self.agent
        with torch.no_grad(), agent.autocast():
            e_real = agent.wm.encoder.embed_views(real.to(agent.device), pose_features(real_c2w.to(agent.device)))
            poses = pose_features(self.c2w.to(agent.device))[None].expand(len(cand), self.n, -1)
            e_cand = agent.wm.encoder.embed_views(cand.to(agent.device), poses)
            return e_real, e_cand, self.proprio_embedding(proprio)

    def proprio_embedding(self, proprio: torch.Tensor | None) -> torch.Tensor | None:
        """The world model's embedding of the proprioception (S, P) on the agent's device (None where the model
        does not take it)."""
        return self.agent.wm.proprio_embedding(None if proprio is None else proprio.to(self.agent.device))

    def pool_of_batch(self, sample: dict[str, np.ndarray], episodes: list[dict[str, np.ndarray]],
                      length: int) -> dict[str, torch.Tensor]:
        """The pool states that fall inside the sampled sequences (at position >= 1 of the sequence); their
        images stay in host memory, and value learning moves the ``value_states`` it draws."""
        rows, steps, images, visible = [], [], [], []
        for b, (e, start) in enumerate(zip(sample["_episode"], sample["_start"], strict=True)):
            ep = episodes[e]
            if "pool_images" not in ep:
                continue
            for j, t in enumerate(ep["pool_t"]):
                if start + 1 <= t < start + length:
                    rows.append(b)
                    steps.append(t - start)
                    images.append(ep["pool_images"][j])
                    visible.append(ep["pool_visible"][j] if "pool_visible" in ep else None)
        device = self.agent.device
        out = {"b": torch.tensor(rows, dtype=torch.long, device=device),
               "t": torch.tensor(steps, dtype=torch.long, device=device),
               "images": torch.from_numpy(np.stack(images)) if images else torch.zeros(0)}  # host: see value_learning
        if images and all(v is not None for v in visible):  # which candidates see the target (recorded since)
            out["visible"] = torch.from_numpy(np.stack(visible))
        return out


def inspect_viewpoints(agent: Dreamer, imaginer: Imaginer, episode: dict[str, np.ndarray], real_K: np.ndarray,
                       xml: str, steps: list[int]) -> list[dict]:
    """For steps of a recorded episode: the imagined view of every candidate, the critic's value of
    each, and the viewpoint policy's probabilities (states re-filtered by the world model)."""
    priors = agent.step_priors(episode, steps)
    rows = []
    for i, t in enumerate(steps):
        real, proprio = episode["images"][t, 0], _rows(episode, "proprio", slice(t, t + 1))
        imagined = imaginer.imagine(real[None], episode["c2w"][t, :1], real_K[None], episode["sim_state"][t:t + 1],
                                    xml, list(range(imaginer.n)), proprio)[0]
        with torch.no_grad():
            s, scores = imaginer.scores(priors.map(lambda x, i=i: x[i:i + 1]), torch.from_numpy(real[None]),
                                        torch.from_numpy(episode["c2w"][t, :1]), torch.from_numpy(imagined[None]),
                                        None if proprio is None else torch.from_numpy(proprio))
            values = scores["value"][0].cpu().numpy()
            if agent.viewpoint is not None:
                probs = agent.viewpoint(s).softmax(-1)[0].float().cpu().numpy()
            else:
                probs = np.full(imaginer.n, 1 / imaginer.n)
        rows.append({"t": t, "real": real, "imagined": imagined, "values": values, "probs": probs})
    return rows


class Probe:
    """A fixed set of replayed pool states, chosen once after the world-model warm-up and scored again after every
    training phase: whether the critic's preferred candidate of the same states holds from phase to phase (its
    flips), whether π agrees with it, and whether the values follow which candidates see the target. Each state
    is the last step of a ``length``-step window of its episode, filtered as a training batch is."""

    FILE = "probe.npz"

    def __init__(self, episode: np.ndarray, t: np.ndarray, images: np.ndarray, visible: np.ndarray | None):
        self.episode, self.t, self.images, self.visible = episode, t, images, visible
        self.last_argmax: np.ndarray | None = None  # the critic's choice at the last scoring (for the flips)

    @classmethod
    def choose(cls, episodes: list[dict[str, np.ndarray]], length: int, size: int,
               rng: np.random.Generator) -> Probe | None:
        """``size`` pool states drawn uniformly from those whose window fits (t >= length - 1); None if none do."""
        where = [(e, j) for e, ep in enumerate(episodes) if "pool_images" in ep
                 for j, t in enumerate(ep["pool_t"]) if t >= length - 1]
        if not where:
            return None
        picks = [where[i] for i in rng.choice(len(where), size=min(size, len(where)), replace=False)]
        has_vis = all("pool_visible" in episodes[e] for e, _ in picks)
        return cls(np.array([e for e, _ in picks]), np.array([episodes[e]["pool_t"][j] for e, j in picks]),
                   np.stack([episodes[e]["pool_images"][j] for e, j in picks]),
                   np.stack([episodes[e]["pool_visible"][j] for e, j in picks]) if has_vis else None)

    def save(self, directory: Path) -> None:
        arrays = {"episode": self.episode, "t": self.t, "images": self.images}
        np.savez(directory / self.FILE, **arrays, **({} if self.visible is None else {"visible": self.visible}))

    @classmethod
    def load(cls, directory: Path) -> Probe | None:
        path = directory / cls.FILE
        if not path.exists():
            return None
        with np.load(path) as f:
            return cls(f["episode"], f["t"], f["images"], f["visible"] if "visible" in f.files else None)

    def candidate_scores(self, imaginer: Imaginer, episodes: list[dict[str, np.ndarray]], length: int,
                         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """π's input s_t at the probe states and ``Imaginer.scores`` of every candidate there (no gradients)."""
        return imaginer.scores(*self.inputs(imaginer, episodes, length))

    def inputs(self, imaginer: Imaginer, episodes: list[dict[str, np.ndarray]], length: int) -> tuple:
        """What ``Imaginer.scores`` takes at the probe states: the prior (filtered over the ``length`` steps up to
        each), the real view and its pose, the candidates' images and the proprioception (or None)."""
        agent = imaginer.agent
        windows = [{k: episodes[e][k][t - length + 1:t + 1] for k in agent.batch_keys}
                   for e, t in zip(self.episode, self.t, strict=True)]
        batch = agent.to_device({k: np.stack([w[k] for w in windows]) for k in agent.batch_keys})
        with torch.no_grad():
            with agent.autocast():
                embed = agent.wm.embed(batch["images"], batch["c2w"], batch.get("proprio"))
                post, _ = agent.wm.rssm.observe(embed, batch["action"], poses=agent.wm.prior_poses(batch["c2w"]))
                prior = agent.wm.rssm.img_step(post.map(lambda x: x[:, -2]), batch["action"][:, -1])
        return (prior, batch["images"][:, -1, 0], batch["c2w"][:, -1, 0], torch.from_numpy(self.images),
                batch["proprio"][:, -1] if "proprio" in batch else None)

    def score(self, imaginer: Imaginer, episodes: list[dict[str, np.ndarray]], length: int) -> dict[str, float]:
        """probe/* metrics of the current agent: ``value_diagnostics`` of the probe states and the share of them
        whose best candidate changed since the last scoring."""
        s, scores = self.candidate_scores(imaginer, episodes, length)
        with torch.no_grad():
            logits = imaginer.agent.viewpoint(s)
        visible = None if self.visible is None else torch.from_numpy(self.visible)
        target = target_scores(scores, imaginer.cfg)
        diagnostics = value_diagnostics(scores["value"], scores["ema"], logits, visible, target)
        out = {k.replace("viewpoint/", "probe/"): float(v) for k, v in diagnostics.items()}
        argmax = scores["value"].argmax(-1).cpu().numpy()
        if self.last_argmax is not None:
            out["probe/argmax_flips"] = float((argmax != self.last_argmax).mean())
        self.last_argmax = argmax
        return out
