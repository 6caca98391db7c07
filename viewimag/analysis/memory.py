"""Whether memory stays flat: a training run's resident memory besides its replay against its updates, process
by process (a resumed run is a new process, whose memory starts anew).

The training loop logs ``system/rss_mb`` and ``system/replay_mb`` with every phase's metrics; the replay grows
with the episodes by design, so what should stay flat is RSS minus the replay. ``provenance.jsonl`` has a line
per start: its ``metrics_rows`` says where that process's rows begin (runs started before it was recorded are
split at the first row past the start's ``env_steps``).

``viewimag memory --runs DIR ...`` writes ``memory.md`` (a row per process: RSS minus replay after ``--since``
updates and at the last row, and the change against the 5% yardstick) and ``memory.png`` (the curves).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from viewimag.analysis.learning import find_runs
from viewimag.errors import UserError
from viewimag.plotting import pyplot, save
from viewimag.run.logger import read_metrics

FLAT = 0.05  # the yardstick: RSS minus replay at the end within 5% of its value after ``since`` updates


def processes(run: Path) -> list[tuple[dict, list[dict]]]:
    """Each process of ``run`` that logged memory: its line of provenance.jsonl (empty if the run has none)
    and its rows of metrics.jsonl that log memory."""
    rows = read_metrics(run / "metrics.jsonl")
    prov = run / "provenance.jsonl"
    starts = read_metrics(prov) if prov.exists() else []  # one JSON object per line, as metrics.jsonl
    bounds = [s["metrics_rows"] if "metrics_rows" in s
              else next((i for i, r in enumerate(rows) if r["step"] > s["env_steps"]), len(rows))
              for s in starts[1:]]
    edges = zip([0, *bounds], [*bounds, len(rows)], strict=True)
    logged = [(start, [r for r in rows[a:b] if "system/rss_mb" in r])
              for start, (a, b) in zip(starts or [{}], edges, strict=True)]
    return [(start, mem) for start, mem in logged if mem]


def besides_replay(row: dict) -> float:
    return row["system/rss_mb"] - row.get("system/replay_mb", 0.0)


def label(run: Path) -> str:
    """sweep/preset/seed for a run of a sweep, else the directory's name."""
    return "/".join(run.parts[-3:]) if run.name.startswith("seed") else run.name


def summarize(runs: dict[Path, list[tuple[dict, list[dict]]]], since: int) -> list[dict]:
    """A row per process of each run (``runs``: run → its ``processes``): updates and RSS minus replay at its first
    row with at least ``since`` updates (its first row if it started later) and at its last row."""
    out = []
    for run, procs in runs.items():
        for k, (start, rows) in enumerate(procs):
            first = next((r for r in rows if r["train/updates"] >= since), rows[0])
            last = rows[-1]
            a, b = besides_replay(first), besides_replay(last)
            ran = ", ".join(start[key] for key in ("cpu", "precision") if key in start) or "?"
            out.append({"run": label(run), "process": k + 1, "processes": len(procs), "ran": ran,
                        "commit": start.get("commit", "?")[:7],
                        "replay_logged": all("system/replay_mb" in r for r in rows),
                        "from_updates": first["train/updates"], "to_updates": last["train/updates"],
                        "from_mb": a, "to_mb": b, "peak_mb": max(map(besides_replay, rows)),
                        "change": b / a - 1, "flat": abs(b / a - 1) <= FLAT})
    return out


def table(rows: list[dict], since: int, unlogged: list[str]) -> str:
    lines = [f"RSS minus the replay's arrays, per process, after {since:,} updates (or the process's first logged "
             f"row) and at its last row; flat: within {FLAT:.0%}.", "",
             "| run | process | commit | ran on | updates | MB besides replay | peak | change | flat |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        raw = "" if r["replay_logged"] else " (raw RSS: no replay logged)"
        lines.append(f"| {r['run']} | {r['process']} of {r['processes']} | {r['commit']} | {r['ran']} | "
                     f"{r['from_updates']:,} → {r['to_updates']:,} | {r['from_mb']:,.0f} → {r['to_mb']:,.0f}{raw} | "
                     f"{r['peak_mb']:,.0f} | {r['change']:+.1%} | {'yes' if r['flat'] else 'no'} |")
    if unlogged:
        lines += ["", f"No memory logged (runs from before `system/rss_mb`): {', '.join(unlogged)}."]
    return "\n".join(lines) + "\n"


def figure(runs: dict[Path, list[tuple[dict, list[dict]]]], out: Path, since: int) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(12, 5))
    colors = plt.get_cmap("tab20" if len(runs) > 10 else "tab10")
    for i, (run, procs) in enumerate(runs.items()):
        color, style = colors(i % colors.N), ("-", "--", ":")[i // colors.N % 3]  # past 20 runs, dashed
        for k, (_, rows) in enumerate(procs):
            ax.plot([r["train/updates"] for r in rows], [besides_replay(r) for r in rows], color=color, ls=style,
                    marker="o" if k else None, markevery=[0], label=label(run) if k == 0 else None)
    ax.axvline(since, color="grey", lw=0.8, ls=":")
    ax.set(xlabel="updates", ylabel="RSS minus replay (MB)",
           title=f"memory besides the replay (a marker: a resumed process; dotted: {since:,} updates)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    fig.tight_layout()
    return save(fig, out)


def report(paths: list[str | Path], out_dir: str | Path, since: int = 300) -> tuple[Path, Path]:
    """memory.md and memory.png for training runs or sweep directories."""
    found = find_runs(paths)
    runs = {run: procs for run in found if (procs := processes(run))}
    if not runs:
        raise UserError(f"no memory in the metrics.jsonl of {', '.join(map(str, paths))} (system/rss_mb is "
                        "logged with every training phase)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "memory.md"
    unlogged = [label(run) for run in found if run not in runs]
    md.write_text("# Memory besides the replay\n\n" + table(summarize(runs, since), since, unlogged))
    return md, figure(runs, out_dir / "memory.png", since)


# The command line: ``viewimag memory``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", nargs="+", required=True, help="training runs or sweep directories")
    p.add_argument("--out", required=True, help="directory for memory.md and memory.png")
    p.add_argument("--since", type=int, default=300, help="updates from which a process's change counts")


def main(args: argparse.Namespace) -> None:
    md, png = report(args.runs, args.out, args.since)
    print(md.read_text())
    print(png)
