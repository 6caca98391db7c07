"""The paper's Figure 1 and results table from sweep directories (``viewimag sweep``)."""

from __future__ import annotations

import argparse
import functools
import json
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

from viewimag.errors import UserError
from viewimag.plotting import pyplot, save
from viewimag.run.logger import read_metrics
from viewimag.run.presets import built_in_panels

# The columns of viewimag visibility --run (choice_visibility.json) that the table shows.
CHOICE_COLUMNS = {"chosen_sees": "chosen viewpoint", "oracle_sees": "some candidate (oracle)",
                  "uniform_sees": "uniform choice", "best_fixed_sees": "best fixed candidate"}


def load_sweep(directory: str | Path) -> dict:
    """{"grid", "presets", "curves": {preset: [(steps, returns, successes) per seed]},
    "choices": {preset: [choice_visibility.json of each seed that has one (viewimag visibility --run)]},
    "synthesis": {preset: the synthesizer its runs imagine with (None: no imagined view)},
    "panels": {title: presets} (empty: one panel)}."""
    directory = Path(directory)
    manifest = directory / "sweep.json"
    if not manifest.exists():
        raise UserError(f"{directory}: not a sweep directory (no sweep.json)")
    info = json.loads(manifest.read_text())
    curves: dict[str, list] = {}
    choices: dict[str, list] = {}
    synthesis: dict[str, str | None] = {}
    for name in info["presets"]:
        for run in sorted((directory / name).glob("seed*")):
            if not (run / "metrics.jsonl").exists():
                continue
            if name not in synthesis and (run / "config.yaml").exists():
                cfg = yaml.safe_load((run / "config.yaml").read_text())
                imagines = cfg["agent"]["viewpoint"]["mode"] != "none"
                synthesis[name] = cfg["synthesis"]["name"] if imagines else None
            tests = [m for m in read_metrics(run / "metrics.jsonl") if "test/return" in m]
            if tests:
                curves.setdefault(name, []).append((np.array([m["step"] for m in tests]),
                                                    np.array([m["test/return"] for m in tests]),
                                                    np.array([m["test/success"] for m in tests])))
            if (run / "choice_visibility.json").exists():
                choices.setdefault(name, []).append(json.loads((run / "choice_visibility.json").read_text()))
    return {"grid": info["grid"], "presets": info["presets"], "curves": curves, "choices": choices,
            "synthesis": synthesis, "dir": str(directory),
            "panels": info.get("panels") or built_in_panels(info["grid"])}  # older manifests: the named grid's


def panels(sweep: dict) -> list[dict]:
    """A sweep as figure panels: one, or one per panel its grid names (fig1-door-cpu: the paper's middle
    and right panels; a grid file's ``panels``)."""
    return [sweep | {"grid": name, "presets": [p for p in sweep["presets"] if p in drawn],
                     "curves": {p: c for p, c in sweep["curves"].items() if p in drawn}}
            for name, drawn in sweep["panels"].items()] or [sweep]


def aligned(runs: list[tuple], upto: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The seeds whose curves reach ``upto`` (default: the furthest test step any seed reached), at the
    test steps up to it that all of them share: (steps, returns (seeds, T), successes (seeds, T)). A seed
    still running is left out, so that it does not pull the finished ones back to its own step."""
    upto = max(r[0][-1] for r in runs) if upto is None else upto
    kept = [r for r in runs if r[0][-1] >= upto]
    steps = functools.reduce(np.intersect1d, [r[0][r[0] <= upto] for r in kept])
    at = [np.isin(r[0], steps) for r in kept]
    return (steps, np.stack([r[1][m] for r, m in zip(kept, at, strict=True)]),
            np.stack([r[2][m] for r, m in zip(kept, at, strict=True)]))


def t_half_width(values: np.ndarray) -> np.ndarray:
    """Half the width of the 95% t-interval of the mean over the seeds along axis 0 (two seeds or more)."""
    from scipy import stats

    return stats.t.ppf(0.975, len(values) - 1) * values.std(0, ddof=1) / np.sqrt(len(values))


def mean_band(runs: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean test return over the seeds that reached the furthest test step (:func:`aligned`), and a 95%
    t-interval (zero for one seed)."""
    steps, values, _ = aligned(runs)
    mean = values.mean(0)
    if len(values) < 2:
        return steps, mean, np.zeros_like(mean)
    return steps, mean, t_half_width(values)


def draw(sweeps: list[dict]):
    """One panel per sweep: test return against environment steps, mean and 95% band over seeds, and
    each seed as a thin line. The panels share their y axis, so that a return reads the same in each;
    it spans the seeds' returns, so a wide band of few seeds (t = 12.7 for 2) is clipped, not the data."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(sweeps), figsize=(5.2 * len(sweeps), 3.8), squeeze=False, sharey=True)
    names = list(dict.fromkeys(name for sweep in sweeps for name in sweep["presets"]))
    colour = {name: f"C{i % 10}" for i, name in enumerate(names)}  # a run has one colour in every panel
    seen: list[np.ndarray] = []
    for ax, sweep in zip(axes[0], sweeps, strict=True):
        for name in sweep["presets"]:
            runs = sweep["curves"].get(name)
            if not runs:
                continue
            steps, mean, half = mean_band(runs)
            ax.plot(steps, mean, color=colour[name], label=f"{name} ({seeds_text(runs)})")
            ax.fill_between(steps, mean - half, mean + half, color=colour[name], alpha=0.2)
            for seed_steps, returns, _ in runs:
                ax.plot(seed_steps, returns, color=colour[name], lw=0.6, alpha=0.5)
                seen.append(returns)
        ax.set_title(sweep["grid"], fontsize=10)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("test return")
    if seen:
        lo, hi = float(min(r.min() for r in seen)), float(max(r.max() for r in seen))
        pad = 0.08 * max(hi - lo, 1.0)
        axes[0, 0].set_ylim(lo - pad, hi + pad)
    fig.tight_layout()
    return fig


def figure(sweeps: list[dict], out: str | Path) -> list[Path]:
    """:func:`draw` as PNG and PDF."""
    fig = draw(sweeps)
    out = Path(out)
    pdf = out.with_suffix(".pdf")
    pdf.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(pdf)
    return [save(fig, out.with_suffix(".png")), pdf]  # save() closes the figure


def arms(sweeps: list[dict]) -> dict[str, tuple[dict, str]]:
    """{label: (sweep, preset)}: one arm per preset and sweep; a preset in several sweeps (e.g. with
    another synthesizer) is labelled with its grid, or with its directory where two sweeps share the grid."""
    names = Counter(name for sweep in sweeps for name in sweep["curves"])
    grids = Counter((name, sweep["grid"]) for sweep in sweeps for name in sweep["curves"])

    def label(sweep: dict, name: str) -> str:
        if names[name] == 1:
            return name
        return f"{name} [{sweep['grid'] if grids[name, sweep['grid']] == 1 else sweep['dir']}]"

    return {label(sweep, name): (sweep, name) for sweep in sweeps for name in sweep["curves"]}


def seeds_text(runs: list[tuple]) -> str:
    """'3 seeds', or '1 seed, 2 running' where seeds have not reached the furthest test step yet."""
    n = len(aligned(runs)[1])
    running = f", {len(runs) - n} running" if len(runs) > n else ""
    return f"{n} seed{'s' if n > 1 else ''}{running}"


def table(sweeps: list[dict]) -> dict:
    """Per arm: the final test return (mean and 95% t-interval over the seeds that reached the furthest
    test step; no interval for one seed), the best of the mean curve, and the success rate; the paper's
    ratios are claims.py's."""
    rows = {}
    for key, (sweep, name) in arms(sweeps).items():
        runs = sweep["curves"][name]
        steps, mean, half = mean_band(runs)
        successes = aligned(runs)[2]
        rows[key] = {"seeds": len(successes), "running": len(runs) - len(successes), "final_return": float(mean[-1]),
                     "final_return_ci95": float(half[-1]) if len(successes) > 1 else None,
                     "best_return": float(mean.max()), "env_steps": int(steps[-1]),
                     "success_rate": float(successes[:, -1].mean())}
        if seen := sweep["choices"].get(name):  # steps of all seeds' test episodes pooled
            n = sum(c["steps"] for c in seen)
            rows[key]["viewpoint"] = {k: sum(c[k] * c["steps"] for c in seen) / n for k in CHOICE_COLUMNS}
    return {"runs": rows}


def cells(r: dict) -> list[str]:
    """A table row of :func:`table` as text: seeds, env steps, final return ± interval, best, success."""
    seeds = f"{r['seeds']} (+{r['running']} running)" if r["running"] else str(r["seeds"])
    ci = "n/a (one seed)" if r["final_return_ci95"] is None else f"{r['final_return_ci95']:.1f}"
    return [seeds, f"{r['env_steps']:,}", f"{r['final_return']:.1f} ± {ci}", f"{r['best_return']:.1f}",
            f"{r['success_rate']:.0%}"]


def write_table(results: dict, out: str | Path) -> tuple[Path, Path]:
    out = Path(out)
    lines = ["| run | seeds | env steps | final test return ± 95% t-interval | best (mean curve) | success |",
             "|---|---|---|---|---|---|"]
    for name, r in results["runs"].items():
        lines.append(f"| {name} | " + " | ".join(cells(r)) + " |")
    chose = {name: r["viewpoint"] for name, r in results["runs"].items() if "viewpoint" in r}
    if chose:
        lines += ["", "Fraction of greedy test steps in which the target is visible (viewimag visibility --run):", "",
                  "| run | " + " | ".join(CHOICE_COLUMNS.values()) + " |", "|---" * (len(CHOICE_COLUMNS) + 1) + "|"]
        lines += [f"| {name} | " + " | ".join(f"{v[k]:.0%}" for k in CHOICE_COLUMNS) + " |"
                  for name, v in chose.items()]
    md, js = out.with_suffix(".md"), out.with_suffix(".json")
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps(results, indent=2))
    return md, js


def plot(runs: list[str], out: str | None = None) -> list[str]:
    """``viewimag plot``: for sweep directories, Figure 1, the results table and the claims (the lines to print:
    the files written and the tables); for train-nerf runs, their held-out curves compared."""
    from viewimag.analysis.claims import claims, write_claims

    if all((Path(d) / "metrics.jsonl").exists() and not (Path(d) / "sweep.json").exists() for d in runs):
        from viewimag.analysis.nerf_eval import compare_runs

        return compare_runs(runs, out)
    sweeps = [load_sweep(d) for d in runs]
    if not any(s["curves"] for s in sweeps):
        raise UserError(f"no test returns yet in {', '.join(runs)}")
    path = Path(out or Path(runs[0]) / "figure1")
    lines = [str(p) for p in figure([panel for s in sweeps for panel in panels(s)], path)]
    lines += [str(p) for p in write_table(table(sweeps), path.parent / "results")]
    lines.append((path.parent / "results.md").read_text())
    if rows := claims(sweeps):
        md, _ = write_claims(rows, path.parent / "claims")
        lines.append(md.read_text())
    return lines


# The command line: ``viewimag plot``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", nargs="+", required=True,
                   help="sweep directories (viewimag sweep --out), or train-nerf run directories")
    p.add_argument("--out", help="figure path without suffix (default: <first sweep>/figure1, or <first "
                                 "run>/heldout_compare.png)")


def main(args: argparse.Namespace) -> None:
    for line in plot(args.runs, args.out):
        print(line)
