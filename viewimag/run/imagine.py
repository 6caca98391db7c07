"""View-Imagination in the loop: at each step the viewpoint policy (or a uniform draw) picks one
candidate viewpoint, the synthesizer imagines it from the real view, and the agent sees both.
At the end of a collected episode, every ``pool_stride``-th step has all N candidates imagined at
once (one batched call): these pool states are what value learning scores, and since the
synthesizer is frozen while the agent trains, each is imagined once and reused by every update
that samples it.
"""

from __future__ import annotations

import numpy as np
import torch

from viewimag.agent.dreamer import Dreamer
from viewimag.agent.networks import pose_features
from viewimag.agent.rssm import State
from viewimag.agent.viewpoint import candidate_values, policy_input, value_learning_step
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
               rng: np.random.Generator) -> tuple[int, np.ndarray]:
        """A viewpoint index for this step and the policy's probabilities: uniform for vi-random and
        for the random-policy episodes of the prefill (``prior`` None). A sampled choice draws from π mixed
        with ``explore`` of the uniform distribution."""
        if self.cfg.mode == "random" or self.agent.viewpoint is None or prior is None:
            return int(rng.integers(self.n)), np.full(self.n, 1 / self.n)
        agent = self.agent
        with torch.no_grad(), agent.autocast():
            e_real = agent.wm.encoder.embed_views(torch.from_numpy(real[None]).to(agent.device),
                                                  pose_features(torch.from_numpy(real_c2w[None]).to(agent.device)))
            probs = agent.viewpoint(policy_input(prior, e_real)).softmax(-1)[0].cpu().numpy().astype(np.float64)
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
        for _ in range(cfg.value_steps):
            pick = torch.from_numpy(rng.permutation(len(pool["b"]))[:cfg.value_states])
            b, t = pool["b"][pick.to(pool["b"].device)], pool["t"][pick.to(pool["t"].device)]
            cand = pool["images"][pick].to(agent.device, non_blocking=True)  # only the states used go to the GPU
            S = len(pick)
            with torch.no_grad(), agent.autocast():
                prev = post.map(lambda x, b=b, t=t: x[b, t - 1])
                prior = agent.wm.rssm.img_step(prev, batch["action"][b, t])
                e_real = agent.wm.encoder.embed_views(batch["images"][b, t, 0], pose_features(batch["c2w"][b, t, 0]))
                poses = pose_features(self.c2w.to(agent.device))[None].expand(S, self.n, -1)
                e_cand = agent.wm.encoder.embed_views(cand, poses)
                values = candidate_values(agent, prior, e_real, e_cand).float()
            metrics = value_learning_step(agent.viewpoint, policy_input(prior, e_real), values, cfg.target_temperature)
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v / cfg.value_steps
            values_sum += values.mean(0).cpu() / cfg.value_steps
        sums |= {f"viewpoint/value/{vp.name}": float(x) for vp, x in zip(self.candidates, values_sum, strict=True)}
        return sums

    def pool_of_batch(self, sample: dict[str, np.ndarray], episodes: list[dict[str, np.ndarray]],
                      length: int) -> dict[str, torch.Tensor]:
        """The pool states that fall inside the sampled sequences (at position >= 1 of the sequence); their
        images stay in host memory, and value learning moves the ``value_states`` it draws."""
        rows, steps, images = [], [], []
        for b, (e, start) in enumerate(zip(sample["_episode"], sample["_start"], strict=True)):
            ep = episodes[e]
            if "pool_images" not in ep:
                continue
            for j, t in enumerate(ep["pool_t"]):
                if start + 1 <= t < start + length:
                    rows.append(b)
                    steps.append(t - start)
                    images.append(ep["pool_images"][j])
        device = self.agent.device
        return {"b": torch.tensor(rows, dtype=torch.long, device=device),
                "t": torch.tensor(steps, dtype=torch.long, device=device),
                "images": torch.from_numpy(np.stack(images)) if images else torch.zeros(0)}  # host: see value_learning


def inspect_viewpoints(agent: Dreamer, imaginer: Imaginer, episode: dict[str, np.ndarray], real_K: np.ndarray,
                       xml: str, steps: list[int]) -> list[dict]:
    """For steps of a recorded episode: the imagined view of every candidate, the critic's value of
    each, and the viewpoint policy's probabilities (states re-filtered by the world model)."""
    priors = agent.step_priors(episode, steps)
    rows = []
    for i, t in enumerate(steps):
        real = episode["images"][t, 0]
        imagined = imaginer.imagine(real[None], episode["c2w"][t, :1], real_K[None], episode["sim_state"][t:t + 1],
                                    xml, list(range(imaginer.n)), _rows(episode, "proprio", slice(t, t + 1)))[0]
        with torch.no_grad(), agent.autocast():
            prior = priors.map(lambda x, i=i: x[i:i + 1])
            real_pose = pose_features(torch.from_numpy(episode["c2w"][t, :1]).to(agent.device))
            e_real = agent.wm.encoder.embed_views(torch.from_numpy(real[None]).to(agent.device), real_pose)
            poses = pose_features(imaginer.c2w.to(agent.device))[None]
            e_cand = agent.wm.encoder.embed_views(torch.from_numpy(imagined[None]).to(agent.device), poses)
            values = candidate_values(agent, prior, e_real, e_cand)[0].float().cpu().numpy()
            if agent.viewpoint is not None:
                probs = agent.viewpoint(policy_input(prior, e_real)).softmax(-1)[0].float().cpu().numpy()
            else:
                probs = np.full(imaginer.n, 1 / imaginer.n)
        rows.append({"t": t, "real": real, "imagined": imagined, "values": values, "probs": probs})
    return rows
