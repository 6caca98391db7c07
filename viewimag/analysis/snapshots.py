"""What changes between the agents a run kept at its tests (``snapshots=true``): why a policy found early is lost.

``viewimag snapshots --run RUN --out DIR`` opens every snapshot of a run and measures, on fixed data:

- its greedy return on the same eval episodes (one set of seeds for all snapshots, unlike the tests');
- its world model on the prefill's last episodes and on the greedy episodes of the first snapshot (the early
  policy's states): the reward-prediction error and the posterior–prior KL on each;
- its critic on the early policy's states against the discounted return those states really led to;
- its model's optimism about its own policy: the reward per step it imagines along its actor's rollouts from the
  states of its own greedy episodes, against the reward per step those episodes really got;
- what the replay held: the prefill's share of the replay's steps.

It writes ``snapshots.json``, ``snapshots.md`` and ``snapshots.png`` to DIR.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import torch

from viewimag.errors import UserError
from viewimag.plotting import pyplot, save
from viewimag.run.checkpoint import open_run, snapshots
from viewimag.run.collect import episode_seed
from viewimag.run.episode import run_episode, summary
from viewimag.run.screen import score_episodes

PREFILL_EPISODES = 8  # the prefill's last episodes, scored by every snapshot's world model


def discounted_returns(reward: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = Σ_k γ^k r_{t+k} of an episode's rewards (T,), truncated at its end."""
    out, g = np.zeros(len(reward)), 0.0
    for t in range(len(reward) - 1, -1, -1):
        g = reward[t] + gamma * g
        out[t] = g
    return out


@torch.no_grad()
def critic_on(agent, episode: dict[str, np.ndarray]) -> np.ndarray:
    """The critic's value (T,) of the posterior of each step of a recorded episode, filtered by the world model."""
    with agent.autocast():
        batch = agent.to_device({k: episode[k][None] for k in agent.batch_keys})
        embed = agent.wm.embed(batch["images"], batch["c2w"], batch.get("proprio"))
        post, _ = agent.wm.rssm.observe(embed, batch["action"], poses=agent.wm.prior_poses(batch["c2w"]))
        return agent.ac.state_value(agent.wm.rssm.feature(post))[0].float().cpu().numpy()


@torch.no_grad()
def imagined_reward(agent, episode: dict[str, np.ndarray], every: int = 10) -> float:
    """The mean reward per step the world model imagines along the actor's rollouts (its behaviour learning's
    horizon) from the posteriors of every ``every``-th step of a recorded episode."""
    with agent.autocast():
        batch = agent.to_device({k: episode[k][None] for k in agent.batch_keys})
        embed = agent.wm.embed(batch["images"], batch["c2w"], batch.get("proprio"))
        post, _ = agent.wm.rssm.observe(embed, batch["action"], poses=agent.wm.prior_poses(batch["c2w"]))
        state = post.map(lambda x: x[0, ::every])
        rewards = []
        for _ in range(agent.cfg.behavior.horizon):
            action = agent.ac.actor(agent.wm.rssm.feature(state)).mode()
            state = agent.wm.rssm.img_step(state, action)
            rewards.append(agent.wm.predict_reward(agent.wm.rssm.feature(state)).float())
        return float(torch.stack(rewards).mean())


def measure(run: str | Path, episodes: int = 8, log=print) -> dict:
    """The measures of the module docstring for every snapshot of ``run``."""
    steps = snapshots(run)
    if not steps:
        raise UserError(f"{run}: no snapshots (train with snapshots=true)")
    rows, early, prefill = [], None, None
    for step in steps:
        cfg, _, env, agent, imaginer = open_run(run, step)
        try:
            if prefill is None:
                names = sorted((Path(run) / "episodes").glob("episode-*.npz"))
                lengths = np.cumsum([(len(np.load(p)["reward"]) - 1) * cfg.env.action_repeat for p in names])
                k = int(np.searchsorted(lengths, cfg.prefill) + 1)
                prefill = [dict(np.load(p)) for p in names[max(0, k - PREFILL_EPISODES):k]]
            own = [run_episode(env, agent, episode_seed(cfg.seed, k, "eval"), "greedy", np.random.default_rng(k),
                               imaginer, executed=cfg.executed_actions) for k in range(episodes)]
        finally:
            env.close()
        early = own if early is None else early
        returns = [summary(e)[0] for e in own]
        on_prefill = score_episodes(agent, prefill, cfg.batch_length)
        on_early = score_episodes(agent, early, cfg.batch_length)
        values = np.concatenate([critic_on(agent, e)[:len(e["reward"]) // 2] for e in early])
        realized = np.concatenate([discounted_returns(e["reward"][1:], cfg.agent.behavior.gamma)[:len(e["reward"]) // 2]
                                   for e in early])
        rows.append({
            "env_steps": step, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "success": float(np.mean([summary(e)[1] for e in own])),
            "blocked": float(np.mean([e["blocked"][1:].mean() for e in own])),
            "reward_loss_prefill": float(on_prefill["reward_loss"].mean()),
            "reward_loss_early": float(on_early["reward_loss"].mean()),
            "kl_prefill": float(on_prefill["kl"].mean()), "kl_early": float(on_early["kl"].mean()),
            "value_early": float(values.mean()), "realized_early": float(realized.mean()),
            "imagined_reward": float(np.mean([imagined_reward(agent, e) for e in own])),
            "real_reward": float(np.mean([e["reward"][1:].mean() for e in own])),
            "prefill_share": min(1.0, cfg.prefill / step),
        })
        log(f"[snapshots] {step:,}: return {rows[-1]['return_mean']:.1f}, imagined reward/step "
            f"{rows[-1]['imagined_reward']:.3f} vs real {rows[-1]['real_reward']:.3f}")
    return {"run": str(run), "episodes": episodes, "first": steps[0], "rows": rows}


COLUMNS = [
    ("env_steps", "env steps", "{:,}"), ("return_mean", "greedy return", "{:.1f}"), ("success", "success", "{:.0%}"),
    ("blocked", "hand blocked", "{:.0%}"), ("reward_loss_prefill", "reward loss: prefill", "{:.3f}"),
    ("reward_loss_early", "reward loss: early policy", "{:.3f}"), ("kl_prefill", "KL: prefill", "{:.2f}"),
    ("kl_early", "KL: early policy", "{:.2f}"), ("value_early", "critic on early states", "{:.1f}"),
    ("realized_early", "their real return", "{:.1f}"), ("imagined_reward", "imagined reward/step", "{:.3f}"),
    ("real_reward", "real reward/step", "{:.3f}"), ("prefill_share", "prefill share of replay", "{:.0%}"),
]


def markdown(result: dict) -> str:
    lines = [f"Snapshots of {result['run']}: each agent on the same {result['episodes']} greedy eval episodes; "
             f"'early policy': the greedy episodes of the first snapshot ({result['first']:,} env steps); "
             "critic and real return over the first half of each of those episodes (γ-discounted).", "",
             "| " + " | ".join(c[1] for c in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in result["rows"]:
        lines.append("| " + " | ".join(fmt.format(r[k]) for k, _, fmt in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def figure(result: dict, out: Path) -> Path:
    plt = pyplot()
    x = [r["env_steps"] for r in result["rows"]]
    col = {k: [r[k] for r in result["rows"]] for k in result["rows"][0]}
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    ax[0].errorbar(x, col["return_mean"], col["return_std"], marker="o", capsize=3)
    ax[0].set_title(f"greedy return ({result['episodes']} eval episodes)")
    ax[1].plot(x, col["reward_loss_prefill"], "o-", label="prefill episodes")
    ax[1].plot(x, col["reward_loss_early"], "o-", label=f"early policy's ({result['first']:,})")
    ax[1].set_title("world model: reward-prediction loss")
    ax[2].plot(x, col["value_early"], "o-", label="critic")
    ax[2].plot(x, col["realized_early"], "o--", label="real discounted return")
    ax[2].set_title("critic on the early policy's states")
    ax[3].plot(x, col["imagined_reward"], "o-", label="imagined (actor's rollouts)")
    ax[3].plot(x, col["real_reward"], "o--", label="real (greedy episodes)")
    ax[3].set_title("reward per step of its own policy")
    for a in ax:
        a.set_xlabel("env steps")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
    fig.suptitle(result["run"], fontsize=9)
    return save(fig, out)


def report(run: str | Path, out: str | Path, episodes: int = 8, log=print) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = measure(run, episodes, log)
    (out / "snapshots.json").write_text(json.dumps(result, indent=1))
    (out / "snapshots.md").write_text(markdown(result))
    return figure(result, out / "snapshots.png")


# The command line: ``viewimag snapshots``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory trained with snapshots=true")
    p.add_argument("--out", required=True, help="directory for snapshots.json, .md and .png")
    p.add_argument("--episodes", type=int, default=8, help="greedy eval episodes per snapshot")


def main(args: argparse.Namespace) -> None:
    if args.episodes <= 0:
        raise UserError(f"--episodes {args.episodes}: must be positive")
    print(report(args.run, args.out, args.episodes, log=functools.partial(print, flush=True)))
