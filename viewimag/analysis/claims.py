"""The paper's claims, tested on sweeps' runs: each claim is a ratio of test returns between two arms
(final and area under the curve) with a 95% interval over seeds and a verdict.

The verdict rests on Fieller's interval for a ratio of two independent means (t quantiles of
min(seeds) - 1 degrees of freedom): at three seeds a percentile bootstrap of the ratio is far too
narrow (a resample of 3 seeds takes 10 distinct means), so it is reported beside it and rules
nothing. An arm is a preset's runs in one sweep. The claims take the arms that imagine with a learned
synthesizer; an arm imagining with the oracle (the simulator's own render: a real second camera) is an
upper bound, scored beside them and never as the paper's ratio. Where sweeps hold two arms of one
variant, a claim prefers the pair from one sweep.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewimag.analysis.results import aligned, arms

RESAMPLES = 10_000
FIXED_MULTI = "multi-"  # the fixed multi-view arm of a task: multi-front-side (Lift, Door), multi-front-best (occluded)


@dataclass(frozen=True)
class Claim:
    text: str
    better: str  # the arm the paper finds better (a variant: "vi-learn-22", "single-front", or FIXED_MULTI)
    worse: str
    paper: str  # the paper's number or word
    with_oracle: bool = False  # also scored with the oracle arm in place of vi-learn-22 (an upper bound)

    @property
    def factor(self) -> float | None:
        """The paper's ratio where it states one ("2.2x" -> 2.2); None for a direction ("better")."""
        return float(self.paper.removesuffix("x")) if self.paper.endswith("x") else None


CLAIMS = [
    Claim("vi-learn-22 beats single-view", "vi-learn-22", "single-front", "2.2x", with_oracle=True),
    Claim("vi-learn-22 beats fixed multi-view", "vi-learn-22", FIXED_MULTI, "1.4x", with_oracle=True),
    Claim("vi-random-22 beats single-view", "vi-random-22", "single-front", "better"),
    Claim("vi-random-22 falls short of fixed multi-view", FIXED_MULTI, "vi-random-22", "better"),
    Claim("value learning beats a uniform viewpoint", "vi-learn-22", "vi-random-22", "better"),
    Claim("22 candidates beat 3", "vi-learn-22", "vi-learn-3", "better"),
]


def variant(preset: str) -> str:
    """'door-vi-learn-22-cpu' -> 'vi-learn-22'; 'lift-single-front' -> 'single-front'; the oracle arm
    'lift-vi-learn-22-oracle-cpu' -> 'vi-learn-22' (its synthesizer tells it apart)."""
    return "-".join(preset.removesuffix("-cpu").removesuffix("-oracle").split("-")[1:])


def final_and_auc(steps: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per seed (rows of ``returns`` at ``steps``): the last test return, and the area under the
    test-return curve divided by its span (the mean return over training, trapezoid rule)."""
    finals = returns[:, -1].astype(float)
    if len(steps) < 2:
        return finals, finals.copy()
    auc = ((returns[:, 1:] + returns[:, :-1]) / 2 * np.diff(steps)).sum(1) / (steps[-1] - steps[0])
    return finals, auc


def mean_ratio(better: np.ndarray, worse: np.ndarray) -> float:
    """mean(better) / mean(worse); NaN where the worse arm's mean is 0."""
    return float(better.mean() / worse.mean()) if worse.mean() else math.nan


def fieller_ratio(better: np.ndarray, worse: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """mean(better) / mean(worse) and Fieller's interval: the ratios θ that a t-test of
    mean(better) - θ mean(worse) = 0 does not reject, with min(seeds) - 1 degrees of freedom (conservative
    for unequal variances). Unbounded (-inf, inf) where mean(worse) is itself within its interval of 0."""
    lo, hi = _fieller(better.mean(), worse.mean(), better.var(ddof=1) / len(better), worse.var(ddof=1) / len(worse),
                      min(len(better), len(worse)) - 1, level)
    return mean_ratio(better, worse), lo, hi


def _fieller(mb: float, mw: float, vb: float, vw: float, dof: int, level: float) -> tuple[float, float]:
    """Fieller's interval for mb / mw from the means' variances vb, vw and the t quantile of ``dof``."""
    from scipy import stats

    t2 = stats.t.ppf(0.5 + level / 2, dof) ** 2
    a = mw ** 2 - t2 * vw  # the quadratic (mb - θ mw)^2 - t2 (vb + θ^2 vw) <= 0 in θ
    if a <= 0:
        return -math.inf, math.inf
    half = math.sqrt(t2 * (mb ** 2 * vw + vb * a))  # the discriminant's root, >= 0 where a > 0
    return float((mb * mw - half) / a), float((mb * mw + half) / a)


def seeds_to_decide(better: np.ndarray, worse: np.ndarray, level: float = 0.95, most: int = 100) -> int | None:
    """The fewest seeds per arm at which Fieller's interval would exclude 1, were each arm's mean and
    standard deviation over seeds what they are now: a projection for planning, not a result. None where
    more than ``most`` would be needed (or the means are equal)."""
    mb, mw, sb, sw = better.mean(), worse.mean(), better.var(ddof=1), worse.var(ddof=1)
    for n in range(2, most + 1):
        lo, hi = _fieller(mb, mw, sb / n, sw / n, n - 1, level)
        if math.isfinite(lo) and (lo > 1 or hi < 1):
            return n
    return None


def bootstrap_ratio(better: np.ndarray, worse: np.ndarray, rng: np.random.Generator,
                    resamples: int = RESAMPLES) -> tuple[float, float, float]:
    """mean(better) / mean(worse) and its 95% percentile interval, each arm's seeds resampled with
    replacement on their own; unbounded where some resample divides by a mean of 0."""
    b = better[rng.integers(0, len(better), (resamples, len(better)))].mean(1)
    w = worse[rng.integers(0, len(worse), (resamples, len(worse)))].mean(1)
    ratio = mean_ratio(better, worse)
    if (w == 0).any():
        return ratio, -math.inf, math.inf
    lo, hi = np.percentile(b / w, [2.5, 97.5])
    return ratio, float(lo), float(hi)


def verdict(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "not resolved (unbounded: the worse arm's mean is not distinguishable from 0)"
    if lo > 1:
        return "holds"
    if hi < 1:
        return "does not hold"
    return "not resolved at this budget (interval spans 1)"


def against_paper(lo: float, hi: float, factor: float | None) -> str:
    """Whether the paper's ratio ``factor`` lies in the interval [lo, hi]: a claim unresolved in its
    direction can still rule out the paper's size of effect."""
    if factor is None:
        return "–"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "not tested (unbounded)"
    if hi < factor:
        return f"ruled out: {factor:g}x lies above the interval"
    if lo > factor:
        return f"exceeded: the interval lies above {factor:g}x"
    return f"consistent: {factor:g}x lies in the interval"


def compared(better: list[tuple], worse: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Two arms at the test steps they share up to the furthest step both reached, each with the seeds
    that reached it (a seed still running is left out): (steps, better's returns, worse's returns); None
    where they share no test step."""
    upto = min(max(r[0][-1] for r in arm) for arm in (better, worse))
    (sb, rb, _), (sw, rw, _) = aligned(better, upto), aligned(worse, upto)
    steps = np.intersect1d(sb, sw)
    if len(steps) == 0:
        return None
    return steps, rb[:, np.isin(sb, steps)], rw[:, np.isin(sw, steps)]


def claims(sweeps: list[dict], seed: int = 0) -> list[dict]:
    """Every claim whose two arms are in the sweeps, per task, with final and AUC ratios; the oracle
    arms of vi-learn-22 as upper-bound rows."""
    rng = np.random.default_rng(seed)
    found = {label: {"variant": variant(name), "synthesis": sweep["synthesis"].get(name), "dir": sweep["dir"],
                     "task": name.split("-")[0], "runs": sweep["curves"][name]}
             for label, (sweep, name) in arms(sweeps).items()}
    rows = []
    for task in dict.fromkeys(a["task"] for a in found.values()):
        def matches(v: str, oracle: bool = False, task: str = task) -> list[str]:
            return [k for k, a in found.items() if a["task"] == task and (a["synthesis"] == "oracle") == oracle
                    and (a["variant"].startswith(v) if v == FIXED_MULTI else a["variant"] == v)]

        def pair(claim: Claim, oracle: bool = False) -> tuple[str, str] | None:
            pairs = [(b, w) for b in matches(claim.better, oracle) for w in matches(claim.worse)]
            same = [(b, w) for b, w in pairs if found[b]["dir"] == found[w]["dir"]]
            return (same or pairs or [None])[0]

        cases = [(c, pair(c), False) for c in CLAIMS]
        cases += [(Claim(f"{c.text}, imagining with the oracle (upper bound)", c.better, c.worse, c.paper),
                   pair(c, oracle=True), True) for c in CLAIMS if c.with_oracle]
        for claim, arms_, oracle in cases:
            if arms_ is None:
                continue
            better, worse = arms_
            row = {"task": task, "claim": claim.text, "better": better, "worse": worse, "paper": claim.paper,
                   "oracle": oracle}
            common = compared(found[better]["runs"], found[worse]["runs"])
            if common is None:
                rows.append(row | {"seeds": [0, 0], "env_steps": None, "note": "no test step in common"})
                continue
            steps, rb, rw = common
            row |= {"seeds": [len(rb), len(rw)], "env_steps": int(steps[-1])}
            (fb, ab), (fw, aw) = final_and_auc(steps, rb), final_and_auc(steps, rw)
            for key, b, w in (("final", fb, fw), ("auc", ab, aw)):
                if min(len(b), len(w)) < 2:  # one seed gives no interval over seeds
                    ratio = mean_ratio(b, w)
                    row[key] = {"ratio": ratio, "lo": None, "hi": None, "boot_lo": None, "boot_hi": None,
                                "verdict": "not resolved (one seed)", "seeds_to_decide": None,
                                "paper_factor": "–" if claim.factor is None else "not tested (one seed)"}
                    continue
                ratio, lo, hi = fieller_ratio(b, w)
                _, boot_lo, boot_hi = bootstrap_ratio(b, w, rng)
                row[key] = {"ratio": ratio, "lo": lo, "hi": hi, "boot_lo": boot_lo, "boot_hi": boot_hi,
                            "verdict": verdict(lo, hi), "paper_factor": against_paper(lo, hi, claim.factor),
                            "seeds_to_decide": seeds_to_decide(b, w)}
            rows.append(row)
    return rows


def _interval(lo: float | None, hi: float | None) -> str:
    if lo is None:
        return "n/a"
    return "unbounded" if not (math.isfinite(lo) and math.isfinite(hi)) else f"[{lo:.2f}, {hi:.2f}]"


def _json_safe(x):
    """Non-finite floats as strings ("inf", "nan"): strict JSON has no Infinity or NaN."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return str(x) if isinstance(x, float) and not math.isfinite(x) else x


HEADER = ["task", "claim", "paper", "seeds", "env steps", "final ratio", "95% Fieller", "95% bootstrap",
          "verdict (final)", "paper's ratio (final)", "seeds to decide (final)", "AUC ratio", "95% Fieller",
          "95% bootstrap", "verdict (AUC)", "paper's ratio (AUC)", "seeds to decide (AUC)"]
CAPTION = ("Ratios of test return (better arm / worse arm) at the furthest test step both arms reached, over the "
           "seeds that reached it; final: the last test point, AUC: the mean over the curve. 95% intervals over "
           "seeds: Fieller's (t quantiles), which the verdict reads (a claim holds where it lies above 1; the paper's "
           "ratio, where it gives one, is ruled out where it lies above it), and the "
           f"percentile bootstrap ({RESAMPLES:,} resamples, each arm's seeds on their own), too narrow at 3 seeds "
           "to rule on. Seeds to decide, a projection for planning and not a result: the fewest seeds per arm at "
           "which Fieller's interval would exclude 1, were each arm's mean and spread over seeds what they are now.")


def cells(r: dict) -> list[str]:
    """A row of :func:`claims` as the text of HEADER's columns."""
    head = [r["task"], f"{r['claim']} ({r['better']} / {r['worse']})", r["paper"], f"{r['seeds'][0]} / {r['seeds'][1]}"]
    if r["env_steps"] is None:
        return head + ["–", r["note"]] + [""] * (len(HEADER) - len(head) - 2)
    parts = [f"{r['env_steps']:,}"]
    for k in ("final", "auc"):
        v = r[k]
        n = v["seeds_to_decide"]
        parts += [f"{v['ratio']:.2f}", _interval(v["lo"], v["hi"]), _interval(v["boot_lo"], v["boot_hi"]), v["verdict"],
                  v["paper_factor"], "n/a" if v["lo"] is None else str(n) if n else "over 100"]
    return head + parts


def write_claims(rows: list[dict], out: str | Path) -> tuple[Path, Path]:
    """The claims table as Markdown and JSON."""
    out = Path(out)
    lines = [CAPTION, "", "| " + " | ".join(HEADER) + " |", "|---" * len(HEADER) + "|"]
    lines += ["| " + " | ".join(cells(r)) + " |" for r in rows]
    md, js = out.with_suffix(".md"), out.with_suffix(".json")
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps(_json_safe(rows), indent=2))
    return md, js
