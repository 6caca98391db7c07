"""Pictures of the viewpoint policy at work: the critic's value of every candidate viewpoint next
to its imagined view, and the policy's choice; and how its choices changed over a run."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from viewimag.plotting import pyplot, save

if TYPE_CHECKING:
    import torch


def viewpoint_figure(rows: list[dict], names: list[str], out: str | Path, title: str = "") -> Path:
    """``rows``: per state ``t``, ``real`` (H, W, 3), ``imagined`` (N, H, W, 3), ``values`` (N,),
    ``probs`` (N,). The policy's choice is framed in red, the critic's best candidate in green."""
    plt = pyplot()
    N = len(names)
    fig, axes = plt.subplots(len(rows), N + 1, figsize=(1.05 * (N + 1), 1.45 * len(rows)), squeeze=False)
    for r, row in enumerate(rows):
        ax = axes[r, 0]
        ax.imshow(row["real"])
        ax.set_title(f"real, t={row['t']}", fontsize=7)
        choice, best = int(np.argmax(row["probs"])), int(np.argmax(row["values"]))
        for i in range(N):
            ax = axes[r, i + 1]
            ax.imshow(row["imagined"][i])
            ax.set_title(f"{names[i]}\nV={row['values'][i]:.2f} π={row['probs'][i]:.2f}", fontsize=6)
            for spine in ax.spines.values():
                spine.set_visible(i in (choice, best))
                spine.set_color("red" if i == choice else "limegreen")
                spine.set_linewidth(2.5)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title + "\nred: the policy's choice; green: the critic's best candidate", fontsize=8)
    fig.tight_layout()
    return save(fig, out)


def choice_phases(metrics: list[dict], phases: int = 10) -> tuple[list[str], list[tuple[int, int]], np.ndarray]:
    """How often each candidate was chosen in consecutive phases of a run's training episodes (the
    prefill's choices, uniform by construction, left out): the candidates' names, each phase's first
    and last environment step, and the shares (phases, N), each row the mean of its episodes'
    ``viewpoint/chosen/*``. The episodes are split into ``phases`` groups of (nearly) equal count."""
    rows = [m for m in metrics if any(k.startswith("viewpoint/chosen/") for k in m) and not m.get("train/prefill")]
    if not rows:
        return [], [], np.zeros((0, 0))
    names = [k.removeprefix("viewpoint/chosen/") for k in rows[0] if k.startswith("viewpoint/chosen/")]
    groups = np.array_split(np.arange(len(rows)), min(phases, len(rows)))  # none empty
    shares = np.array([[np.mean([rows[i][f"viewpoint/chosen/{n}"] for i in g]) for n in names] for g in groups])
    return names, [(rows[g[0]]["step"], rows[g[-1]]["step"]) for g in groups], shares


def choices_figure(metrics: list[dict], title: str = ""):
    """A matplotlib figure of π's choices over a run: the share of each candidate per phase of training
    (:func:`choice_phases`); and, where a policy learns, its entropy on the value-learning states, the
    entropy of each episode's choices, and how often its most likely candidate is the critic's best.
    None for a run without view-imagination or with only prefill episodes."""
    names, spans, shares = choice_phases(metrics)
    if not names:
        return None
    learn = [m for m in metrics if "viewpoint/policy_entropy" in m]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2 if learn else 1, figsize=(11 if learn else 5.5, 3.2), squeeze=False)
    a = axes[0, 0]
    im = a.imshow(shares, aspect="auto", cmap="viridis", vmin=0)
    a.set_xticks(range(len(names)), names, rotation=90, fontsize=6)
    a.set_yticks(range(len(spans)), [f"{lo / 1000:.1f}k-{hi / 1000:.1f}k" for lo, hi in spans], fontsize=6)
    a.set_ylabel("training episodes (env steps)", fontsize=7)
    a.set_title("share of steps at each viewpoint (prefill left out)", fontsize=8)
    fig.colorbar(im, ax=a, fraction=0.04)
    if learn:
        b = axes[0, 1]
        b.plot([m["step"] for m in learn], [m["viewpoint/policy_entropy"] for m in learn], lw=1,
               label="π's entropy (value-learning states)")
        episodes = [m for m in metrics if "viewpoint/episode_entropy" in m and not m.get("train/prefill")]
        b.plot([m["step"] for m in episodes], [m["viewpoint/episode_entropy"] for m in episodes], ".", ms=3,
               label="entropy of an episode's choices")
        b.axhline(np.log(len(names)), color="gray", ls="--", lw=1, label="uniform")
        b.set_xlabel("environment steps")
        b.set_ylabel("nats")
        agree = [m for m in learn if "viewpoint/agreement" in m]
        if agree:
            c = b.twinx()
            c.plot([m["step"] for m in agree], [m["viewpoint/agreement"] for m in agree], color="tab:red", lw=1,
                   alpha=0.7)
            c.axhline(1 / len(names), color="tab:red", ls=":", lw=1)
            c.set_ylim(0, 1)
            c.set_ylabel("π's argmax = critic's best (red; dotted: chance)", fontsize=7)
        b.legend(fontsize=6, loc="lower left")
        b.set_title("the viewpoint policy", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


SIGNAL_KEYS = ("value_spread", "value_gap", "ema_gap", "ema_gap_centred", "argmax_entropy", "agreement",
               "ema_agreement", "argmax_sees", "policy_sees", "target_sees", "uniform_sees", "value_vis_corr")


def signal_rows(metrics: list[dict], prefix: str) -> list[dict]:
    """The training phases' rows that carry value learning's diagnostics (``prefix``: viewpoint or probe)."""
    return [m for m in metrics if f"{prefix}/value_spread" in m]


def signal_summary(metrics: list[dict], last: int = 3) -> dict[str, float]:
    """The diagnostics averaged over the last ``last`` phases, for the batch (viewpoint/) and the probe set."""
    out = {}
    for prefix in ("viewpoint", "probe"):
        rows = signal_rows(metrics, prefix)[-last:]
        for key in (*SIGNAL_KEYS, "argmax_flips"):
            values = [m[f"{prefix}/{key}"] for m in rows if f"{prefix}/{key}" in m]
            if values:
                out[f"{prefix}/{key}"] = float(np.mean(values))
    return out


def signal_figure(metrics: list[dict], candidates: int, out: str | Path, title: str = "") -> Path:
    """Whether value learning's target is signal, over a run: the candidates' spread and best-minus-second gap
    against the online-vs-EMA critic gap (the noise floor); the argmax's entropy against log N and π's agreement
    with it; the probe set's flips; how often the argmax (π's top pick, its target's) sees the target against a
    uniform choice."""
    batch, probe = signal_rows(metrics, "viewpoint"), signal_rows(metrics, "probe")
    if not batch:
        raise ValueError("no value-learning diagnostics in these metrics (a vi-learn run logs them)")
    plt = pyplot()
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))

    def line(a, rows, key, **kw):
        rows = [m for m in rows if key in m]
        if rows:  # a run made before the key was logged has no line (nor a legend entry) for it
            a.plot([m["step"] for m in rows], [m[key] for m in rows], **kw)

    def legend(a, **kw):
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, **kw)

    line(ax[0], batch, "viewpoint/value_spread", label="spread (std over candidates)")
    line(ax[0], batch, "viewpoint/value_gap", label="best − second")
    line(ax[0], batch, "viewpoint/ema_gap", ls="--", color="k", label="|online − EMA|")
    line(ax[0], batch, "viewpoint/ema_gap_centred", ls=":", color="k",
         label="the same, each state centred (noise floor)")
    ax[0].set_title("candidate values (return units)", fontsize=9)
    line(ax[1], batch, "viewpoint/argmax_entropy", label="argmax entropy (batch)")
    ax[1].axhline(np.log(candidates), color="gray", ls=":", label="log N (every candidate alike)")
    b = ax[1].twinx()
    line(b, batch, "viewpoint/agreement", color="tab:red", label="π = argmax")
    line(b, batch, "viewpoint/ema_agreement", color="tab:purple", label="EMA argmax = argmax")
    b.axhline(1 / candidates, color="tab:red", ls=":", lw=1)
    b.set_ylim(0, 1)
    legend(b, loc="upper right")
    ax[1].set_title("is there a best candidate? (red dotted: chance)", fontsize=9)
    line(ax[2], probe, "probe/argmax_flips", marker=".", label="probe: argmax changed since last phase")
    line(ax[2], probe, "probe/agreement", marker=".", label="probe: π = argmax")
    ax[2].axhline(1 - 1 / candidates, color="gray", ls=":", label="flips of a random argmax")
    ax[2].set_ylim(0, 1)
    ax[2].set_title("a fixed probe set of states", fontsize=9)
    line(ax[3], batch, "viewpoint/argmax_sees", label="argmax's view sees the target")
    line(ax[3], batch, "viewpoint/policy_sees", label="π's top pick sees it")
    line(ax[3], batch, "viewpoint/target_sees", label="π's target's top (score=kl) sees it")
    line(ax[3], batch, "viewpoint/uniform_sees", ls="--", label="a uniform view sees it")
    line(ax[3], batch, "viewpoint/value_vis_corr", label="corr(value, visibility) per state")
    ax[3].set_title("does value follow visibility?", fontsize=9)
    for a in ax:
        a.set_xlabel("env steps")
        legend(a, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save(fig, out)


def signal_report(run: str | Path, out: str | Path | None = None) -> tuple[dict[str, float], Path]:
    """``signal_figure`` of a run (to ``out``, default RUN/value_signal.png) from its metrics.jsonl and config alone,
    and ``signal_summary`` beside it (.json)."""
    import json

    import yaml

    from viewimag.envs.tasks import resolve_views
    from viewimag.errors import UserError
    from viewimag.run.logger import read_metrics

    run = Path(run)
    if not (run / "metrics.jsonl").exists() or not (run / "config.yaml").exists():
        raise UserError(f"{run}: not a training run directory (no metrics.jsonl and config.yaml)")
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    metrics = read_metrics(run / "metrics.jsonl")
    n = len(resolve_views(cfg["agent"]["viewpoint"]["candidates"], cfg["env"]["task"]))
    try:
        png = signal_figure(metrics, n, out or run / "value_signal.png", str(run))
    except ValueError as e:
        raise UserError(f"{run}: {e}") from None
    summary = signal_summary(metrics)
    png.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    return summary, png


def viewpoints_report(run: str | Path, seed: int, states: int, out: str | Path | None = None) -> Path:
    """``viewpoint_figure`` of ``states`` steps spread over one greedy episode of a view-imagination run (to ``out``,
    default RUN/viewpoints.png)."""
    from viewimag.errors import UserError
    from viewimag.run.checkpoint import greedy_episode
    from viewimag.run.imagine import inspect_viewpoints

    if states <= 0:
        raise UserError(f"--states {states}: must be positive")
    agent, imaginer, cfg, episode, extra = greedy_episode(run, seed)
    if imaginer is None:
        raise UserError(f"{run}: not a view-imagination run (agent.viewpoint.mode=none)")
    T = len(episode["reward"])
    steps = [int(t) for t in np.linspace(1, T - 1, states).round()]
    rows = inspect_viewpoints(agent, imaginer, episode, extra["real_K"], extra["xml"], steps)
    title = f"{run}\ncritic value of every candidate viewpoint (env step {extra['env_steps']:,})"
    return viewpoint_figure(rows, [c.name for c in imaginer.candidates], out or Path(run) / "viewpoints.png", title)


def choices_report(run: str | Path, out: str | Path | None = None) -> Path:
    """``choices_figure`` of a run from its metrics.jsonl alone (a run restored from results/ has no checkpoint),
    to ``out`` (default RUN/choices.png)."""
    from viewimag.errors import UserError
    from viewimag.run.logger import read_metrics

    metrics = Path(run) / "metrics.jsonl"
    if not metrics.exists():
        raise UserError(f"{run}: no metrics.jsonl (not a training run directory)")
    fig = choices_figure(read_metrics(metrics), f"{run}: the viewpoints chosen over training")
    if fig is None:
        raise UserError(f"{run}: no viewpoint choices after the prefill in its metrics.jsonl "
                        "(not a view-imagination run, or still in its prefill)")
    return save(fig, out or Path(run) / "choices.png")


def value_anatomy(values: np.ndarray, kl: np.ndarray, visible: np.ndarray, prior_value: np.ndarray,
                  reward_error: np.ndarray | None = None, extra: dict[str, np.ndarray] | None = None) -> dict:
    """What the candidates' scores (S, N) are made of, against which candidates see the target (S, N) and the
    prior's value (S,): over the states where some but not all candidates see it, the mean gain over the prior's
    value of the candidates that see it and of those that do not, and their paired difference per state (with a
    95% half-width); the same of the KL; how often the top candidate by value, by KL, a uniform one and the best
    fixed one see the target; and the share of the candidates' within-state spread that is a constant offset per
    candidate (1: the score ranks the viewpoints alike in every state, whatever their views show); given each
    candidate's ``reward_error`` (S, N), the same of it, its top candidate the one with the smallest error; the
    same of each score (S, N) of ``extra``, its top candidate the one with the highest."""
    vis = visible.astype(bool)
    rows = np.flatnonzero(vis.any(1) & ~vis.all(1))
    out: dict[str, float] = {"states": int(len(vis)), "mixed_states": int(len(rows)),
                             "prior_value": float(prior_value.mean()), "value": float(values.mean())}
    extra = extra or {}
    scores = {"value": values, "kl": kl} | ({} if reward_error is None else {"reward_error": reward_error}) | extra
    gains = {"value_gain": values - prior_value[:, None]} | {k: x for k, x in scores.items() if k != "value"}
    for name, x in gains.items():
        sees = np.array([x[i][vis[i]].mean() for i in rows])
        hidden = np.array([x[i][~vis[i]].mean() for i in rows])
        diff = sees - hidden
        out |= {f"{name}_sees": float(sees.mean()), f"{name}_hidden": float(hidden.mean()),
                f"{name}_paired": float(diff.mean()),
                f"{name}_paired_95": float(1.96 * diff.std() / np.sqrt(len(diff)))}
    pick = np.arange(len(vis))
    out |= {"top_value_sees": float(vis[pick, values.argmax(1)].mean()),
            "top_kl_sees": float(vis[pick, kl.argmax(1)].mean()), "uniform_sees": float(vis.mean()),
            "best_fixed_sees": float(vis.mean(0).max())}
    if reward_error is not None:
        out["top_reward_sees"] = float(vis[pick, reward_error.argmin(1)].mean())
    out |= {f"top_{name}_sees": float(vis[pick, x.argmax(1)].mean()) for name, x in extra.items()}
    for name, x in scores.items():
        c = x - x.mean(1, keepdims=True)
        out[f"{name}_offset_share"] = float(1 - ((c - c.mean(0)) ** 2).sum() / max((c ** 2).sum(), 1e-12))
    return out


def reward_errors(agent, post, actions: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
    """(S, N) squared error of the rewards each candidate's posterior ``post`` (S, N, ·) predicts, at its step and
    along an open-loop rollout (posterior means) of the K recorded ``actions`` (S, K, A) after it, against the
    recorded ``rewards`` (S, K + 1)."""
    import torch

    S, N = post.mean.shape[:2]
    state = post.map(lambda x: x.reshape(S * N, -1))
    preds = []
    with torch.no_grad():
        for k in range(actions.shape[1] + 1):
            state = state._replace(stoch=state.mean)
            preds.append(agent.wm.predict_reward(torch.cat([state.mean, state.deter], -1)).float().reshape(S, N))
            if k < actions.shape[1]:
                step = actions[:, None, k].expand(S, N, -1).reshape(S * N, -1).to(state.mean)
                state = agent.wm.rssm.img_step(state, step)
    return ((torch.stack(preds, -1) - rewards[:, None].to(preds[0])) ** 2).sum(-1)


def information_scores(agent, prior, real_embed: torch.Tensor, cand_embed: torch.Tensor, cand_poses: torch.Tensor,
                       proprio_embed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Two more information scores (S, N) of the candidates (the arguments as ``candidate_scores`` takes them, and
    the candidates' pose features (N, POSE_DIM)): what a candidate's view tells beyond the real view,
    KL(s_t(o_t, õ_t(v_i)) ‖ s_t(o_t, ·)), the second view's slot empty as view masking trains it (kl_beyond_real;
    meaningful for a model trained with ``view_dropout``); and, for a model whose prior takes the pose, the KL
    from the prior at the candidate's own pose instead of the not-yet-chosen (zero) pose (kl_posed)."""
    import torch

    from viewimag.agent.rssm import gaussian_kl
    from viewimag.agent.viewpoint import candidate_posteriors

    with torch.no_grad():
        shared, post = candidate_posteriors(agent, prior, real_embed, cand_embed, proprio_embed)
        _, alone = candidate_posteriors(agent, prior, real_embed, torch.zeros_like(cand_embed[:, :1]), proprio_embed)
        out = {"kl_beyond_real": gaussian_kl(post, alone)}
        rssm = agent.wm.rssm
        if rssm.pose_dim:
            poses = cand_poses.to(shared.deter)[None].expand(*shared.deter.shape[:2], -1)
            out["kl_posed"] = gaussian_kl(post, rssm.prior_at(shared.deter, poses))
    return out


def anatomy_report(run: str | Path, episodes: int = 40, states: int = 512, horizon: int = 5,
                   held_out: int = 0) -> dict:
    """``value_anatomy`` of a run's checkpoint on up to ``states`` pool states of its last ``episodes`` replay
    episodes (their recorded visibility; those at least ``horizon`` steps before their episode's end), with the
    reward error over ``horizon`` steps, the EMA critic's values and the ``information_scores``, written to
    RUN/value_anatomy.json. ``held_out`` > 0: on that many new episodes of the run's prefill policy instead (a
    screen's held-out episodes, the same seeds: a screen's replay keeps no candidate images)."""
    import json

    import torch

    from viewimag.agent.networks import pose_features
    from viewimag.agent.viewpoint import candidate_posteriors
    from viewimag.errors import UserError
    from viewimag.run.checkpoint import open_run
    from viewimag.run.imagine import Probe
    from viewimag.run.screen import held_out_episodes

    if held_out < 0:
        raise UserError(f"--held-out {held_out}: a number of episodes, >= 0")

    def replayed(name: str) -> dict[str, np.ndarray]:
        with np.load(Path(run) / "episodes" / name) as f:
            return {k: f[k] for k in f.files}

    cfg, state, env, agent, imaginer = open_run(run)
    try:
        if imaginer is None:
            raise UserError(f"{run}: not a view-imagination run (agent.viewpoint.mode=none)")
        loaded = (held_out_episodes(env, agent, imaginer, cfg, held_out) if held_out
                  else [replayed(name) for name in state["episodes"][-episodes:]])
    finally:
        env.close()
    # pool steps with ``horizon`` steps after them: a prefix of each (ascending) pool_t, so its images keep their rows
    probe = Probe.choose([{**e, "pool_t": e["pool_t"][e["pool_t"] + horizon < len(e["reward"])]}
                          if "pool_t" in e else e for e in loaded], cfg.batch_length, states, np.random.default_rng(0))
    if probe is None or probe.visible is None:
        which = f"its {held_out} held-out episodes" if held_out else f"its last {episodes} episodes"
        raise UserError(f"{run}: {which} have no pool with recorded visibility")
    inputs = probe.inputs(imaginer, loaded, cfg.batch_length)
    _, scores = imaginer.scores(*inputs)
    embeds = imaginer.embeddings(*inputs[1:])
    _, post = candidate_posteriors(agent, inputs[0], *embeds)
    extra = {"ema": scores["ema"]} | information_scores(agent, inputs[0], *embeds[:2],
                                                        pose_features(imaginer.c2w.to(agent.device)), embeds[2])
    after = [(loaded[e], t) for e, t in zip(probe.episode, probe.t, strict=True)]
    actions = torch.from_numpy(np.stack([ep["action"][t + 1:t + 1 + horizon] for ep, t in after]))
    rewards = torch.from_numpy(np.stack([ep["reward"][t:t + 1 + horizon] for ep, t in after]))
    errors = reward_errors(agent, post, actions, rewards).cpu().numpy()
    result = value_anatomy(*(scores[k].cpu().numpy() for k in ("value", "kl")), probe.visible,
                           scores["prior_value"].cpu().numpy(), errors,
                           {k: x.float().cpu().numpy() for k, x in extra.items()})
    result |= {"run": str(run), "env_steps": state["counters"]["env_steps"], "episodes": len(loaded),
               "held_out": held_out > 0}
    (Path(run) / "value_anatomy.json").write_text(json.dumps(result, indent=1))
    return result


# The command line: ``viewimag viewpoints``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory of a vi-learn / vi-random training run")
    p.add_argument("--states", type=int, default=4, help="states of the episode shown")
    p.add_argument("--seed", type=int, default=0, help="which test episode")
    p.add_argument("--choices", action="store_true",
                   help="instead: the share of each viewpoint chosen per phase of training and the policy's entropy "
                        "and agreement with the critic, from metrics.jsonl (no checkpoint needed; <run>/choices.png)")
    p.add_argument("--signal", action="store_true",
                   help="instead: value learning's diagnostics over training (spread, gap, noise floor, argmax, "
                        "probe flips, visibility), from metrics.jsonl (<run>/value_signal.png and .json)")
    p.add_argument("--anatomy", action="store_true",
                   help="instead: what the checkpoint's candidate values and KL are made of, on pool states of its "
                        "last episodes, against which candidates see the target (<run>/value_anatomy.json)")
    p.add_argument("--held-out", type=int, default=0, metavar="K",
                   help="with --anatomy: on K new episodes of the run's prefill policy (a screen's held-out "
                        "episodes) instead of its replay's last ones")
    p.add_argument("--out", help=".png or .pdf (default: <run>/viewpoints.png, or <run>/choices.png)")


def main(args: argparse.Namespace) -> None:
    if args.choices:
        print(choices_report(args.run, args.out))
    elif args.anatomy:
        print("\n".join(f"{k:<26} {v:.3f}" if isinstance(v, float) else f"{k:<26} {v}"
                        for k, v in anatomy_report(args.run, held_out=args.held_out).items()))
    elif args.signal:
        summary, png = signal_report(args.run, args.out)
        print("\n".join(f"{k:<28} {v:.3f}" for k, v in summary.items()))
        print(png)
    else:
        print(viewpoints_report(args.run, args.seed, args.states, args.out))
