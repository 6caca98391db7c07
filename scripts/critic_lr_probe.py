"""How fast the critic tracks its targets at several learning rates, from a run's checkpoint: the critic
alone trains for N updates on λ-returns of trajectories the (frozen) actor imagines from replayed
states, as in training; printed: the mean value against the mean λ-return on a held-out batch.

Usage: .venv/bin/python scripts/critic_lr_probe.py RUN_DIR [N] [LR ...]
"""

from __future__ import annotations

import copy
import shutil
import sys
import tempfile

import numpy as np
import torch

from viewimag.agent.actor_critic import lambda_return
from viewimag.run.checkpoint import load_checkpoint, open_run
from viewimag.run.replay import EpisodeReplay


def held_out(agent, replay, rng, cfg):
    sample = replay.sample(cfg.batch_size, cfg.batch_length, rng)
    batch = agent.to_device({k: sample[k] for k in agent.batch_keys})
    with torch.no_grad(), agent.autocast():
        _, post, _ = agent.wm.loss(batch)
    return post.map(lambda x: x.detach().reshape(-1, x.shape[-1]))


def targets(ac, agent, start):
    with torch.no_grad(), agent.autocast():
        traj = ac.imagine(start, agent.wm.rssm)
        reward = agent.wm.predict_reward(traj.feats)
        value = ac.state_value(traj.feats, target=True)
    returns = lambda_return(reward[:-1], value[:-1], value[-1], ac.cfg.gamma, ac.cfg.lam)
    return traj.feats[:-1].detach(), returns, value[:-1]


def main() -> None:
    source, updates = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 100
    rates = [float(x) for x in sys.argv[3:]] or [8e-5, 3e-4, 1e-3]
    torch.set_num_threads(1)
    # a copy: restoring a replay removes the episode files its checkpoint does not list (a live run's newest)
    run = tempfile.mkdtemp(prefix="critic-probe-") + "/run"
    shutil.copytree(source, run)
    cfg, state, env, agent, _ = open_run(run)
    env.close()
    replay = EpisodeReplay(f"{run}/episodes")
    replay.restore(load_checkpoint(f"{run}/checkpoint.pt")["episodes"])
    test = held_out(agent, replay, np.random.default_rng(123), cfg)
    print(f"{source} at env step {state['counters']['env_steps']:,}: {updates} critic-only updates per learning rate")
    print("| value lr | mean value before | after | mean λ-return (held-out) | after / return |\n|---|---|---|---|---|")
    for lr in rates:
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        ac = copy.deepcopy(agent.ac)
        for group in ac.value_opt.param_groups:
            group["lr"] = lr
        feats, returns, _ = targets(ac, agent, test)
        before = ac.state_value(feats).mean().item()
        for _ in range(updates):
            start = held_out(agent, replay, rng, cfg)
            f, r, v = targets(ac, agent, start)
            discount = ac.cfg.gamma ** torch.arange(r.shape[0], dtype=r.dtype)[:, None]
            out = ac.value(f.float())
            loss = (discount * ac.head.nll(out, r)).mean()
            if ac.cfg.value_reg:
                loss = loss + ac.cfg.value_reg * (discount * ac.head.nll(out, v)).mean()
            ac.value_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(ac.value.parameters(), ac.cfg.grad_clip)
            ac.value_opt.step()
            ac._follow_target()
        feats, returns, _ = targets(ac, agent, test)
        after = ac.state_value(feats).mean().item()
        print(f"| {lr:g} | {before:.2f} | {after:.2f} | {returns.mean().item():.2f} | "
              f"{after / returns.mean().item():.2f} |", flush=True)


if __name__ == "__main__":
    main()
