"""One episode of a training run's agent (prefill, exploring or greedy), with view-imagination's choices, and
what is drawn of episodes: their frames, GIFs and captioned filmstrips."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from viewimag.agent.dreamer import Dreamer
from viewimag.envs.policies import make_policy
from viewimag.envs.tasks import ViewEnv
from viewimag.run.figures import label_frames
from viewimag.run.imagine import Imaginer


def run_episode(env: ViewEnv, agent: Dreamer, seed: int, mode: str, rng: np.random.Generator,
                imaginer: Imaginer | None = None, pool: bool = False,
                prefill: tuple[str, float, float] = ("random", 0.0, 0.0),
                executed: bool = False) -> dict[str, np.ndarray]:
    """One episode of ``mode``: ``prefill`` (the data policy ``prefill`` = (name, noise, wander): random, expert
    or mixed, or with probability ``wander`` a random walk), ``explore`` (the actor's samples plus exploration
    noise) or ``greedy`` (the actor's mode).

    With an ``imaginer`` (view-imagination) every observation is the real view plus the view
    imagined at the chosen viewpoint, and the choice is recorded; ``pool`` adds the value-learning
    pool (all candidates imagined at every ``pool_stride``-th step). ``executed``: record (and carry into the next
    prior) the action as the hand box executed it, not as the actor chose it."""
    if mode not in ("prefill", "explore", "greedy"):
        raise ValueError(f"run_episode: mode {mode!r} is not prefill, explore or greedy")
    obs, info = env.reset(seed=seed)
    carry, prior = agent.initial(), None
    real_K = env.cameras()[1].astype(np.float32)
    xml = env.episode_xml() if imaginer is not None else ""
    steps: dict[str, list] = defaultdict(list)

    def observe(obs, action, reward, success, blocked, task_reward):
        nonlocal prior
        images, c2w = obs["images"], env.cameras()[0].astype(np.float32)
        prior = None if mode == "prefill" else agent.prior(carry)
        if imaginer is not None:
            t = len(steps["viewpoint"])
            if t % imaginer.cfg.hold == 0:  # a new choice; else the last one is held (agent.viewpoint.hold)
                sample = imaginer.cfg.sample_train if mode == "explore" else imaginer.cfg.sample_test
                v, probs = imaginer.choose(prior, images[0], c2w[0], sample, rng, obs["proprio"])
            else:
                v, probs = steps["viewpoint"][-1], steps["viewpoint_probs"][-1]
            state = env.state()
            imagined = imaginer.imagine(images[:1], c2w[:1], real_K[:1], state[None], xml, [v], obs["proprio"][None])[0]
            images = np.concatenate([images, imagined])
            c2w = np.concatenate([c2w, imaginer.c2w[v][None].numpy()])
            steps["viewpoint"].append(v)
            steps["viewpoint_probs"].append(probs.astype(np.float32))
            steps["sim_state"].append(state)
        steps["proprio"].append(obs["proprio"])
        steps["images"].append(images)
        steps["c2w"].append(c2w)
        steps["action"].append(action)
        steps["reward"].append(np.float32(reward))  # what the agent learns from
        steps["task_reward"].append(np.float32(task_reward))  # what it is scored on (without shaping penalties)
        steps["success"].append(success)
        steps["blocked"].append(blocked)  # the hand box shortened the step's action

    observe(obs, np.zeros(env.action_dim, np.float32), 0.0, info["success"], False, 0.0)
    policy = None
    if mode == "prefill":  # (no draw without wander: the episodes of a run without it stay as they were)
        name = "wander" if prefill[2] and rng.random() < prefill[2] else prefill[0]
        policy = make_policy(name, env, rng, prefill[1])
    done = False
    while not done:
        if policy is not None:
            action = policy(obs).astype(np.float32)
        else:
            a, carry = agent.act(torch.from_numpy(steps["images"][-1][None]), torch.from_numpy(steps["c2w"][-1][None]),
                                 carry, explore=mode == "explore", prior=prior,
                                 proprio=torch.from_numpy(obs["proprio"][None]))
            action = a[0].float().cpu().numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        if executed:
            action = info["executed"]
            if policy is None:
                carry = carry._replace(action=torch.from_numpy(action[None]).to(carry.action))
        observe(obs, action, reward, info["success"], info["blocked"], info["task_reward"])
        done = terminated or truncated
    episode = {k: np.stack(v) for k, v in steps.items()}
    if pool and imaginer is not None:
        episode |= imaginer.pool(episode, real_K[0], xml)
        # which candidates see the target at the pool's steps: what value learning's diagnostics compare with
        episode["pool_visible"] = env.visible_in(episode["sim_state"][episode["pool_t"]], imaginer.candidates)
    return episode


def summary(episode: dict[str, np.ndarray]) -> tuple[float, bool]:
    """The episode's task return (without env.hand_box_penalty) and whether it succeeded."""
    return float(episode.get("task_reward", episode["reward"]).sum()), bool(episode["success"].any())


def viewpoint_stats(episode: dict[str, np.ndarray], imaginer: Imaginer | None) -> dict[str, float]:
    """How often each candidate was chosen within the episode, and the entropy of those choices."""
    if imaginer is None:
        return {}
    frac = np.bincount(episode["viewpoint"], minlength=imaginer.n) / len(episode["viewpoint"])
    entropy = float(-(frac[frac > 0] * np.log(frac[frac > 0])).sum())
    return {"viewpoint/episode_entropy": entropy} | {
        f"viewpoint/chosen/{vp.name}": float(f) for vp, f in zip(imaginer.candidates, frac, strict=True)}


def episode_frames(episode: dict[str, np.ndarray], imaginer: Imaginer | None) -> np.ndarray:
    """Video frames (T, H', W', 3): the views side by side, and for view-imagination the chosen
    viewpoint's name under the imagined view."""
    frames = np.concatenate(list(episode["images"].transpose(1, 0, 2, 3, 4)), 2)
    if imaginer is None:
        return frames
    return label_frames(frames, [f"real | imagined: {imaginer.candidates[v].name}" for v in episode["viewpoint"]])


def save_gif(frames: np.ndarray, path: Path, fps: int = 10) -> Path:
    """Frames (T, H, W, 3) uint8."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(frames), duration=1000 / fps, loop=0)
    return path


def save_episodes(frames: list[np.ndarray], returns: list[float], successes: list[bool], gif: Path,
                  title: str) -> None:
    """Episodes' frames (each (T, H, W, 3)) as one GIF, and a PNG beside it of eight frames of each of the
    first four episodes, captioned with their return and success."""
    import imageio.v2 as imageio

    save_gif(np.concatenate(frames), gif)
    rows = []
    for k, (f, ret, success) in enumerate(list(zip(frames, returns, successes, strict=True))[:4]):
        picks = np.linspace(0, len(f) - 1, 8).round().astype(int)
        row = np.concatenate(list(label_frames(f[picks], [f"step {t}" for t in picks])), 1)
        caption = f"{title}, episode {k + 1}: return {ret:.1f}, {'success' if success else 'no success'}"
        rows.append(label_frames(row[None], [caption], scale=1)[0])
    imageio.imwrite(gif.with_suffix(".png"), np.concatenate(rows, 0))
