"""Whether agents learn: every seed's test curve against the random policy, and the signs of collapse
(saturated actions, a critic above what the imagined rewards allow), from run directories. Beside each
seed's last test point (its greedy policy, a few test episodes) stands what the same agent did while
training since the test point before (the actor's samples with exploration noise, and with view-imagination
viewpoints sampled from π; more episodes): a last test far below it is the greedy policy or the test's few
episodes, a low one in both is a collapse.

``viewimag learning --runs DIR ...`` takes training runs or sweep directories (every ``<preset>/seed<k>``
run in them). An arm is a preset's seeds; a preset found in more than one sweep is an arm per sweep, named
``<preset> (<sweep>)``, and with two arms or more a table compares each arm's final test return with the
first arm's (Fieller's interval over seeds, as ``viewimag plot``'s claims) and the figure overlays the
arms' mean curves. Each run's random baseline is
its ``eval-random.json`` (``viewimag eval --policy random``) or, for a run without one, the first one found
among the runs of the same preset, else among runs of the same environment seen through other views (a random
policy does not look at what it sees).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from viewimag.analysis.claims import fieller_ratio
from viewimag.analysis.results import aligned, t_half_width
from viewimag.errors import UserError
from viewimag.plotting import pyplot, save
from viewimag.run.logger import read_metrics


def find_runs(paths: list[str | Path]) -> list[Path]:
    """Training run directories: the paths themselves, or the ``*/seed*`` runs of sweep directories."""
    runs = []
    for path in map(Path, paths):
        if (path / "metrics.jsonl").exists():
            runs.append(path)
        else:
            found = sorted(p.parent for p in path.glob("*/seed*/metrics.jsonl"))
            if not found:
                raise UserError(f"{path}: neither a training run (metrics.jsonl) nor a sweep of them")
            runs += found
    return runs


def load(run: Path) -> dict:
    metrics = read_metrics(run / "metrics.jsonl")
    tests = [m for m in metrics if "test/return" in m]
    phases = [m for m in metrics if "behavior/action_saturation" in m]
    explored = [m for m in metrics if "train/return" in m and not m.get("train/prefill")]
    done = json.loads((run / "done.json").read_text()) if (run / "done.json").exists() else {}
    random = json.loads((run / "eval-random.json").read_text()) if (run / "eval-random.json").exists() else None
    name = run.parent.name if run.name.startswith("seed") else run.name
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    env = json.dumps({k: v for k, v in cfg["env"].items() if k != "views"}, sort_keys=True)
    sweep = run.parent.parent.name if run.name.startswith("seed") else run.parent.name
    return {"run": str(run), "preset": name, "sweep": sweep, "seed": run.name, "done": bool(done),
            "wall_min": done.get("wall_min"),
            "steps": np.array([m["step"] for m in tests]), "returns": np.array([m["test/return"] for m in tests]),
            "success": np.array([m["test/success"] for m in tests]), "env": env,
            "train_steps": np.array([m["step"] for m in explored]),
            "train_returns": np.array([m["train/return"] for m in explored]),
            "train_success": np.array([m["train/success"] for m in explored]),
            "test_episodes": cfg["test_episodes"],
            "phase_steps": np.array([m["step"] for m in phases]),
            "saturation": np.array([m["behavior/action_saturation"] for m in phases]),
            "value_max": np.array([m.get("behavior/value_max", np.nan) for m in phases]),
            "value_bound": np.array([m.get("behavior/value_bound", np.nan) for m in phases]),
            "random": random}


def summarise(run: dict, random_return: float) -> dict:
    r, steps = run["returns"], run["steps"]
    best = int(np.argmax(r)) if len(r) else 0
    # after its best point, did the curve fall below half of it?
    fell = bool(len(r) and (r[best:] < 0.5 * r[best]).any())
    # the exploring episodes that ended after the test point before the last one, up to the last
    since = steps[-2] if len(steps) > 1 else -1
    recent = (run["train_steps"] > since) & (run["train_steps"] <= (steps[-1] if len(steps) else -1))
    return {"preset": run["preset"], "seed": run["seed"], "test_episodes": run["test_episodes"],
            "env_steps": int(steps[-1]) if len(steps) else 0,
            "finished": run["done"], "final_return": float(r[-1]) if len(r) else float("nan"),
            "best_return": float(r[best]) if len(r) else float("nan"),
            "best_at": int(steps[best]) if len(r) else 0, "random_return": random_return,
            "final_vs_random": float(r[-1] / random_return) if len(r) and random_return > 0 else float("nan"),
            "final_success": float(run["success"][-1]) if len(r) else float("nan"),
            "best_success": float(run["success"].max()) if len(r) else float("nan"),
            "fell_below_half_best": fell,
            "explore_return": float(run["train_returns"][recent].mean()) if recent.any() else float("nan"),
            "explore_success": float(run["train_success"][recent].mean()) if recent.any() else float("nan"),
            "explore_episodes": int(recent.sum()),
            "max_saturation": float(run["saturation"].max()) if len(run["saturation"]) else float("nan"),
            "critic_above_bound": int(np.sum(run["value_max"] > run["value_bound"])),
            "phases": len(run["phase_steps"]), "wall_min": run["wall_min"]}


def baselines(runs: list[dict]) -> tuple[dict[str, float], dict[str, str]]:
    """The random policy's mean test return per preset (the first run of the preset that has one, else
    of a preset with the same environment but other views), and {preset: the preset it was taken from}."""
    out: dict[str, float] = {}
    by_env: dict[str, tuple[str, float]] = {}
    for run in runs:
        if run["random"] is not None:
            out.setdefault(run["preset"], run["random"]["return_mean"])
            by_env.setdefault(run["env"], (run["preset"], run["random"]["return_mean"]))
    borrowed = {}
    for run in runs:
        if run["preset"] not in out and run["env"] in by_env:
            borrowed[run["preset"]], out[run["preset"]] = by_env[run["env"]]
    return out, borrowed


def name_arms(runs: list[dict]) -> None:
    """A preset whose seeds lie in more than one sweep directory becomes an arm per sweep: ``<preset> (<sweep>)``."""
    sweeps: dict[str, set[str]] = {}
    for run in runs:
        sweeps.setdefault(run["preset"], set()).add(run["sweep"])
    for run in runs:
        if len(sweeps[run["preset"]]) > 1:
            run["preset"] = f"{run['preset']} ({run['sweep']})"


def arms_table(rows: list[dict]) -> list[str]:
    """Each arm's final test return over its seeds (mean, 95% t-interval) and its ratio to the first arm's."""
    arms = {}
    for r in rows:
        arms.setdefault(r["preset"], []).append(r["final_return"])
    first_arm = next(iter(arms))
    first = np.array(arms[first_arm])
    lines = ["| arm | seeds | final test return: mean (95% interval) | / the first arm (Fieller 95%) |",
             "|---|---|---|---|"]
    for arm, finals in arms.items():
        x = np.array(finals)
        half = t_half_width(x) if len(x) > 1 else np.inf
        ratio = "–"
        if arm != first_arm and len(x) > 1 and len(first) > 1:
            m, lo, hi = fieller_ratio(x, first)
            ratio = f"{m:.2f}× [{lo:.2f}, {hi:.2f}]" if np.isfinite(lo) else f"{m:.2f}× (unbounded)"
        lines.append(f"| {arm} | {len(x)} | {x.mean():.1f} ({x.mean() - half:.1f}, {x.mean() + half:.1f}) | {ratio} |")
    return lines


def exploring_cell(row: dict) -> str:
    """The table cell of a seed's exploring episodes since the test before its last."""
    if not row["explore_episodes"]:
        return "–"
    return f"{row['explore_return']:.1f} / {row['explore_success']:.0%} ({row['explore_episodes']})"


def report(paths: list[str | Path], out: str | Path) -> tuple[Path, Path, Path]:
    """The per-seed table (markdown and json) and the figure of a set of runs, written to ``out``/."""
    runs = [load(p) for p in find_runs(paths)]
    name_arms(runs)
    random, borrowed = baselines(runs)
    waiting = [f"{r['preset']}/{r['seed']}" for r in runs if not len(r["returns"])]
    runs = [r for r in runs if len(r["returns"])]  # a run not yet tested needs no baseline yet
    if not runs:
        raise UserError(f"no test returns yet in {', '.join(map(str, paths))}")
    missing = sorted({r["preset"] for r in runs} - set(random))
    if missing:
        raise UserError(f"no random-policy baseline for {', '.join(missing)}: run viewimag eval --run RUN "
                        "--policy random --episodes 20 on one of its runs")
    rows = [summarise(r, random[r["preset"]]) for r in runs]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| preset | seed | env steps | final test return | × random | best (at step) | final / best success "
             "| fell below half its best | exploring since the test before: return / success (episodes) "
             "| max saturated share | critic above bound (phases) | wall min |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['seed']}{'' if r['finished'] else ' (unfinished)'} | {r['env_steps']:,} "
                     f"| {r['final_return']:.1f} | {r['final_vs_random']:.1f}× | {r['best_return']:.1f} "
                     f"({r['best_at']:,}) | {r['final_success']:.0%} / {r['best_success']:.0%} "
                     f"| {'yes' if r['fell_below_half_best'] else 'no'} | {exploring_cell(r)} "
                     f"| {r['max_saturation']:.2f} | {r['critic_above_bound']} of {r['phases']} "
                     f"| {'-' if r['wall_min'] is None else r['wall_min']} |")
    episodes = sorted({r["test_episodes"] for r in rows})
    lines += ["", f"Test episodes per point: {', '.join(map(str, episodes))}. Random policy (mean test return, "
              "`eval-random.json`): " + ", ".join(f"{k} {v:.2f}" for k, v in random.items())
              + "".join(f"; {k}: that of {v} (the same environment; a random policy ignores the views)"
                        for k, v in borrowed.items())]
    if len({r["preset"] for r in rows}) > 1:
        lines += ["", "Arms (each seed's last test point):", "", *arms_table(rows)]
    if waiting:
        lines += ["", f"Started, not yet tested: {', '.join(waiting)}."]
    md, js = out / "learning.md", out / "learning.json"
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps(rows, indent=2))
    return md, js, figure(runs, random, out / "learning.png")


def arm_curves(runs: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per arm, at the test steps every one of its seeds has reached: (steps, mean, lowest, highest) of the
    seeds' test returns."""
    out = {}
    for arm in dict.fromkeys(r["preset"] for r in runs):
        seeds = [(r["steps"], r["returns"], r["success"]) for r in runs if r["preset"] == arm]
        steps, at, _ = aligned(seeds, upto=min(s[0][-1] for s in seeds))
        out[arm] = (steps, at.mean(0), at.min(0), at.max(0))
    return out


def kilo_steps(axis) -> None:
    axis.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")


def figure(runs: list[dict], random: dict[str, float], out: Path) -> Path:
    """Per preset: every seed's test return (top, one scale for all presets) and saturated share (bottom),
    with the random policy's return and 10x / 20x of it; with two arms or more, a last column overlays
    the arms' mean over seeds and the range of their seeds."""
    plt = pyplot()
    presets = list(dict.fromkeys(r["preset"] for r in runs))
    cols = len(presets) + (len(presets) > 1)
    fig, axes = plt.subplots(2, cols, figsize=(5.5 * cols, 6.5), squeeze=False, sharex="col")
    for col, preset in enumerate(presets):
        top, bottom = axes[0, col], axes[1, col]
        for run in (r for r in runs if r["preset"] == preset):
            line, = top.plot(run["steps"], run["returns"], marker="o", lw=1.2, label=run["seed"])
            bottom.plot(run["phase_steps"], run["saturation"], color=line.get_color(), lw=1.0)
        for k, style in ((1, "-"), (10, "--"), (20, ":")):
            top.axhline(k * random[preset], color="grey", ls=style, lw=0.8,
                        label="random policy" if k == 1 else f"{k}x random")
        top.set_title(preset)
        top.set_ylabel("test return")
        top.legend(fontsize=7)
        bottom.axhline(0.2, color="grey", ls="--", lw=0.8)
        bottom.set_ylabel("saturated share of imagined actions")
        bottom.set_xlabel("env steps")
        kilo_steps(bottom)
        bottom.set_ylim(0, 1)
    if len(presets) > 1:
        top = axes[0, -1]
        for arm, (steps, mean, lo, hi) in arm_curves(runs).items():
            line, = top.plot(steps, mean, marker="o", lw=1.5, label=f"{arm}: mean")
            top.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        top.set_title("arms: mean over seeds, band from lowest to highest seed", fontsize=9)
        top.set_ylabel("test return")
        top.set_xlabel("env steps")
        kilo_steps(top)
        top.tick_params(labelbottom=True)
        top.legend(fontsize=7)
        axes[1, -1].set_visible(False)
    low = min(ax.get_ylim()[0] for ax in axes[0])
    high = max(ax.get_ylim()[1] for ax in axes[0])
    for ax in axes[0]:
        ax.set_ylim(low, high)
    return save(fig, out)


# The command line: ``viewimag learning``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", nargs="+", required=True, help="training runs or sweep directories")
    p.add_argument("--out", required=True, help="directory for learning.md, learning.json and learning.png")


def main(args: argparse.Namespace) -> None:
    for path in report(args.runs, args.out):
        print(path)
