"""The paper's claims, tested on sweeps' runs: each claim is a ratio of test returns between two arms
(final and area under the curve), with a 95% bootstrap interval over seeds and a verdict.

An arm is a preset's runs in one sweep. The claims take the arms that imagine with a learned
synthesizer; an arm imagining with the oracle (the simulator's own render: a real second camera) is
an upper bound, scored beside them and never as the paper's ratio. Where sweeps hold two arms of one
variant, a claim takes the first sweep's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewimag.analysis.results import arms
from viewimag.errors import UserError

RESAMPLES = 10_000


@dataclass(frozen=True)
class Claim:
    text: str
    better: str  # the arm the paper finds better (a variant: "vi-learn-22", "multi-front-side", ...)
    worse: str
    paper: str  # the paper's number or word


CLAIMS = [
    Claim("vi-learn-22 beats single-view", "vi-learn-22", "single-front", "2.2x"),
    Claim("vi-learn-22 beats fixed multi-view", "vi-learn-22", "multi-front-side", "1.4x"),
    Claim("vi-random-22 beats single-view", "vi-random-22", "single-front", "better"),
    Claim("vi-random-22 falls short of fixed multi-view", "multi-front-side", "vi-random-22", "better"),
    Claim("value learning beats a uniform viewpoint", "vi-learn-22", "vi-random-22", "better"),
    Claim("22 candidates beat 3", "vi-learn-22", "vi-learn-3", "better"),
]


def variant(preset: str) -> str:
    """'door-vi-learn-22-cpu' -> 'vi-learn-22'; 'lift-single-front' -> 'single-front'; the oracle arm
    'lift-vi-learn-22-oracle-cpu' -> 'vi-learn-22' (its synthesizer tells it apart)."""
    return "-".join(preset.removesuffix("-cpu").removesuffix("-oracle").split("-")[1:])


def final_and_auc(runs: list[tuple], length: int) -> tuple[np.ndarray, np.ndarray]:
    """Per seed, over its first ``length`` test points: the last test return, and the area under the
    test-return curve divided by its span (the mean return over training, trapezoid rule)."""
    finals = np.array([r[1][length - 1] for r in runs], dtype=float)
    steps = runs[0][0][:length].astype(float)
    if length < 2:
        return finals, finals.copy()
    values = np.stack([r[1][:length] for r in runs]).astype(float)
    auc = ((values[:, 1:] + values[:, :-1]) / 2 * np.diff(steps)).sum(1) / (steps[-1] - steps[0])
    return finals, auc


def bootstrap_ratio(better: np.ndarray, worse: np.ndarray, rng: np.random.Generator,
                    resamples: int = RESAMPLES) -> tuple[float, float, float]:
    """mean(better) / mean(worse) and its 95% percentile interval, each arm's seeds resampled with
    replacement on their own (the arms' seeds are independent runs)."""
    b = better[rng.integers(0, len(better), (resamples, len(better)))].mean(1)
    w = worse[rng.integers(0, len(worse), (resamples, len(worse)))].mean(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = b / w
    lo, hi = np.percentile(ratios[np.isfinite(ratios)], [2.5, 97.5]) if np.isfinite(ratios).any() else (np.nan,) * 2
    return float(better.mean() / worse.mean()) if worse.mean() else float("nan"), float(lo), float(hi)


def verdict(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "not resolved (a return of 0)"
    if lo > 1:
        return "holds"
    if hi < 1:
        return "does not hold"
    return "not resolved at this budget (interval spans 1)"


def claims(sweeps: list[dict], seed: int = 0) -> list[dict]:
    """Every claim whose two arms are in the sweeps, per task, with final and AUC ratios; the oracle
    arms of vi-learn-22 as upper-bound rows."""
    rng = np.random.default_rng(seed)
    found = {label: {"variant": variant(name), "synthesis": sweep["synthesis"].get(name),
                     "task": name.split("-")[0], "runs": sweep["curves"][name]}
             for label, (sweep, name) in arms(sweeps).items()}
    rows = []
    for task in dict.fromkeys(a["task"] for a in found.values()):
        def pick(v: str, oracle: bool = False, task: str = task) -> str | None:
            return next((k for k, a in found.items() if a["task"] == task and a["variant"] == v
                         and (a["synthesis"] == "oracle") == oracle), None)

        cases = [(c, pick(c.better), pick(c.worse), False) for c in CLAIMS]
        cases += [(Claim(f"{c.text}, imagining with the oracle (upper bound)", c.better, c.worse, c.paper),
                   pick(c.better, oracle=True), pick(c.worse), True) for c in CLAIMS[:2]]
        for claim, better, worse, oracle in cases:
            if better is None or worse is None:
                continue
            both = found[better]["runs"] + found[worse]["runs"]
            length = min(len(r[0]) for r in both)  # compared at the test steps every seed of both arms reached
            if any(not np.array_equal(r[0][:length], both[0][0][:length]) for r in both):
                raise UserError(f"{better} and {worse} were tested at different steps: their returns do not compare")
            row = {"task": task, "claim": claim.text, "better": better, "worse": worse, "paper": claim.paper,
                   "oracle": oracle, "seeds": [len(found[better]["runs"]), len(found[worse]["runs"])],
                   "env_steps": int(both[0][0][length - 1])}
            (fb, ab), (fw, aw) = (final_and_auc(found[k]["runs"], length) for k in (better, worse))
            for key, b, w in (("final", fb, fw), ("auc", ab, aw)):
                ratio, lo, hi = bootstrap_ratio(b, w, rng)
                # one seed gives no interval over seeds: its resamples are all the same run
                ruling = verdict(lo, hi) if min(len(b), len(w)) > 1 else "not resolved (one seed)"
                row[key] = {"ratio": ratio, "lo": lo, "hi": hi, "verdict": ruling}
            rows.append(row)
    return rows


def write_claims(rows: list[dict], out: str | Path) -> tuple[Path, Path]:
    """The claims table as Markdown and JSON."""
    out = Path(out)
    lines = [f"Ratios of test return (better arm / worse arm), 95% bootstrap intervals over seeds "
             f"({RESAMPLES:,} resamples, each arm's seeds on their own); final: the last test point, AUC: the "
             "mean over the curve. A claim holds where the interval lies above 1.", "",
             "| task | claim | paper | seeds | env steps | final ratio [95%] | verdict (final) | AUC ratio [95%] "
             "| verdict (AUC) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, a = r["final"], r["auc"]
        lines.append(f"| {r['task']} | {r['claim']} ({r['better']} / {r['worse']}) | {r['paper']} | "
                     f"{r['seeds'][0]} / {r['seeds'][1]} | {r['env_steps']:,} | "
                     f"{f['ratio']:.2f} [{f['lo']:.2f}, {f['hi']:.2f}] | {f['verdict']} | "
                     f"{a['ratio']:.2f} [{a['lo']:.2f}, {a['hi']:.2f}] | {a['verdict']} |")
    md, js = out.with_suffix(".md"), out.with_suffix(".json")
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps(rows, indent=2))
    return md, js
