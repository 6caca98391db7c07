"""Figure 1 and the results table from sweep directories, on planted metrics with known answers."""

import itertools
import json

import numpy as np
import pytest
import yaml
from scipy import stats

from tests.helpers import plant, viewimag
from viewimag.analysis.claims import (
    against_paper,
    bootstrap_ratio,
    claims,
    fieller_ratio,
    seeds_to_decide,
    verdict,
    write_claims,
)
from viewimag.analysis.results import draw, load_sweep, mean_band, table, write_table
from viewimag.analysis.results import panels as panels_of


def test_band_is_the_t_interval_over_seeds(tmp_path):
    plant(tmp_path / "s", "fig1-middle-cpu", {"door-single-front-cpu": [[1, 2, 3], [3, 4, 7], [2, 3, 5]]})
    runs = load_sweep(tmp_path / "s")["curves"]["door-single-front-cpu"]
    steps, mean, half = mean_band(runs)
    assert steps.tolist() == [1000, 2000, 3000] and mean.tolist() == [2, 3, 5]
    assert half[2] == pytest.approx(stats.t.ppf(0.975, 2) * np.std([3, 7, 5], ddof=1) / np.sqrt(3))


def _synthesis(out, preset, name):
    """The run's config.yaml of each seed: imagining with synthesizer ``name``."""
    for run in (out / preset).glob("seed*"):
        (run / "config.yaml").write_text(yaml.safe_dump({"agent": {"viewpoint": {"mode": "learn"}},
                                                         "synthesis": {"name": name}}))


def test_table_reports_final_with_its_t_interval_best_and_success(tmp_path):
    plant(tmp_path / "m", "fig1-middle-cpu", {"door-single-front-cpu": [[10, 20], [10, 20]],
                                                "door-vi-learn-22-cpu": [[30, 60], [40, 64], [20, 50]]})
    learn = table([load_sweep(tmp_path / "m")])["runs"]["door-vi-learn-22-cpu"]
    assert learn["final_return"] == pytest.approx(58) and learn["best_return"] == pytest.approx(58)
    assert learn["final_return_ci95"] == pytest.approx(stats.t.ppf(0.975, 2) * np.std([60, 64, 50], ddof=1) / 3 ** .5)
    assert learn["success_rate"] == pytest.approx(2 / 3) and learn["env_steps"] == 2000  # success: return > 50


def test_bootstrap_interval_matches_the_exact_resampling_distribution():
    better, worse = np.array([30.0, 60.0, 45.0]), np.array([10.0, 25.0, 15.0])
    ratio, lo, hi = bootstrap_ratio(better, worse, np.random.default_rng(0))
    # every one of the 27 x 27 equally likely resamples, enumerated
    exact = np.array([np.mean(b) / np.mean(w) for b in itertools.product(better, repeat=3)
                      for w in itertools.product(worse, repeat=3)])
    assert ratio == pytest.approx(45 / (50 / 3))
    assert (lo, hi) == pytest.approx(tuple(np.percentile(exact, [2.5, 97.5])), rel=0.03)
    assert bootstrap_ratio(better, np.array([0.0, 0.0, 3.0]), np.random.default_rng(0))[1:] == (-np.inf, np.inf)


def test_fieller_interval_is_the_set_of_ratios_a_t_test_accepts():
    better, worse = np.array([30.0, 60.0, 45.0]), np.array([10.0, 25.0, 15.0, 18.0])
    ratio, lo, hi = fieller_ratio(better, worse)
    # the reference: invert the t-test of mean(better) - θ mean(worse) = 0 on a fine grid of θ
    theta = np.linspace(0, 20, 400_001)
    se = np.sqrt(better.var(ddof=1) / 3 + theta ** 2 * worse.var(ddof=1) / 4)
    accepted = theta[np.abs(better.mean() - theta * worse.mean()) / se <= stats.t.ppf(0.975, 2)]
    assert ratio == pytest.approx(45 / 17) and (lo, hi) == pytest.approx((accepted[0], accepted[-1]), abs=1e-4)
    # a worse arm whose mean its own interval does not tell from 0: every ratio is accepted
    assert fieller_ratio(better, np.array([1.0, 10.0, -5.0]))[1:] == (-np.inf, np.inf)
    assert verdict(lo, hi).startswith("not resolved at this budget")  # 0.43 to 13.9: 3 and 4 seeds of wide spread
    assert verdict(1.2, 2.0) == "holds" and verdict(0.2, 0.9) == "does not hold"
    assert verdict(-np.inf, np.inf).startswith("not resolved (unbounded")


def test_the_paper_ratio_is_ruled_out_exactly_where_the_t_test_at_that_ratio_rejects():
    better, worse = np.array([10.0, 11.0, 9.0]), np.array([9.0, 11.5, 9.5])  # a ratio near 1, 3 seeds each
    _, lo, hi = fieller_ratio(better, worse)
    assert verdict(lo, hi).startswith("not resolved at this budget")  # direction unresolved...

    def rejected(theta: float) -> bool:  # the reference: the t-test of mean(better) - θ mean(worse) = 0
        se = np.sqrt(better.var(ddof=1) / 3 + theta ** 2 * worse.var(ddof=1) / 3)
        return abs(better.mean() - theta * worse.mean()) / se > stats.t.ppf(0.975, 2)

    for factor in (2.2, 1.4, 0.5, 1.0):
        result = against_paper(lo, hi, factor)
        assert result.startswith("consistent") != rejected(factor), (factor, result)
    assert against_paper(lo, hi, 2.2).startswith("ruled out")  # ...but the paper's 2.2x is excluded
    assert against_paper(lo, hi, 0.5).startswith("exceeded")
    assert against_paper(-np.inf, np.inf, 2.2).startswith("not tested") and against_paper(lo, hi, None) == "–"


def test_seeds_to_decide_is_the_fewest_seeds_whose_samples_of_these_means_and_spreads_decide_the_claim():
    better, worse = np.array([30.0, 60.0, 45.0]), np.array([10.0, 25.0, 15.0])  # unresolved at 3 seeds

    def like(arm: np.ndarray, n: int) -> np.ndarray:  # n seeds with exactly the arm's mean and standard deviation
        z = np.arange(n) - (n - 1) / 2
        return arm.mean() + arm.std(ddof=1) * z / z.std(ddof=1)

    def decided(n: int) -> bool:
        return verdict(*fieller_ratio(like(better, n), like(worse, n))[1:]) in ("holds", "does not hold")

    n = seeds_to_decide(better, worse)
    assert not decided(3) and n > 3 and decided(n) and not decided(n - 1)
    assert seeds_to_decide(np.array([5.0, 6.0, 7.0]), np.array([5.0, 6.0, 7.0])) is None  # equal means: never
    assert seeds_to_decide(np.array([100.0, 101.0, 99.0]), np.array([10.0, 11.0, 9.0])) == 2  # decided at once


def test_verdicts_at_three_seeds_keep_their_error_rate_where_the_bootstrap_does_not():
    """Both arms from one distribution (no true difference), 3 seeds each: Fieller's interval excludes 1
    in about 5% of trials or fewer; the percentile bootstrap's, far more often."""
    rng = np.random.default_rng(0)
    trials = [(rng.normal(60, 15, 3), rng.normal(60, 15, 3)) for _ in range(2000)]
    fieller = np.mean([verdict(*fieller_ratio(b, w)[1:]) in ("holds", "does not hold") for b, w in trials])
    boot = np.mean([verdict(*bootstrap_ratio(b, w, rng, 2000)[1:]) in ("holds", "does not hold")
                    for b, w in trials[:500]])
    assert fieller <= 0.06 and boot >= 0.12, (fieller, boot)


def test_claims_score_every_claim_whose_arms_ran_and_keep_the_oracle_apart(tmp_path):
    plant(tmp_path / "r", "fig1-lift-cpu", {"lift-single-front-cpu": [[0, 10], [0, 12], [0, 14]],
                                             "lift-multi-front-side-cpu": [[0, 22], [0, 26], [0, 24]]})
    plant(tmp_path / "n", "fig1-lift-nerf-cpu", {"lift-vi-learn-22-cpu": [[20, 60], [20, 60], [20, 60]],
                                                  "lift-vi-random-22-cpu": [[0, 1], [0, 2], [0, 3]]})
    plant(tmp_path / "o", "fig1-lift-oracle-cpu", {"lift-vi-learn-22-oracle-cpu": [[0, 80]] * 3})
    _synthesis(tmp_path / "n", "lift-vi-learn-22-cpu", "nerf")
    _synthesis(tmp_path / "n", "lift-vi-random-22-cpu", "nerf")
    _synthesis(tmp_path / "o", "lift-vi-learn-22-oracle-cpu", "oracle")
    plant(tmp_path / "x", "fig1-lift-x", {"lift-vi-learn-22-cpu": [[0, 5]]})  # the same preset in a 2nd sweep
    rows = {r["claim"]: r for r in claims([load_sweep(tmp_path / d) for d in "rnox"])}
    assert "22 candidates beat 3" not in rows  # no vi-learn-3 arm
    single = rows["vi-learn-22 beats single-view"]
    assert single["better"] == "lift-vi-learn-22-cpu [fig1-lift-nerf-cpu]" and single["paper"] == "2.2x"
    assert single["final"]["ratio"] == pytest.approx(5.0) and single["final"]["verdict"] == "holds"
    assert single["final"]["paper_factor"].startswith("exceeded")  # 5x, its interval above the paper's 2.2x
    assert rows["vi-random-22 beats single-view"]["final"]["paper_factor"] == "–"  # the paper gives no ratio
    assert (single["final"]["lo"], single["final"]["hi"]) == pytest.approx(
        fieller_ratio(np.array([60.0] * 3), np.array([10.0, 12, 14]))[1:])
    # AUC: the mean over the curve (trapezoid over two points): 40 against 6
    assert single["auc"]["ratio"] == pytest.approx(40 / 6)
    assert rows["vi-learn-22 beats fixed multi-view"]["final"]["ratio"] == pytest.approx(2.5)
    assert rows["vi-random-22 beats single-view"]["final"]["verdict"] == "does not hold"
    # 24 against a mean of 2 that its 3 seeds do not tell from 0 (t = 4.30): no bound on the ratio
    short = rows["vi-random-22 falls short of fixed multi-view"]["final"]
    assert short["verdict"].startswith("not resolved (unbounded")
    oracle = rows["vi-learn-22 beats single-view, imagining with the oracle (upper bound)"]
    assert oracle["oracle"] and oracle["final"]["ratio"] == pytest.approx(80 / 12) and oracle["seeds"] == [3, 3]
    assert oracle["final"]["verdict"] == "holds"
    md, js = write_claims(list(rows.values()), tmp_path / "claims")
    assert ("| lift | vi-learn-22 beats single-view (lift-vi-learn-22-cpu [fig1-lift-nerf-cpu] / "
            "lift-single-front-cpu) | 2.2x | 3 / 3 | 2,000 | 5.00 | [") in md.read_text()
    assert "unbounded" in md.read_text()
    json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"{c} is not strict JSON"))


def test_claims_compare_the_seeds_that_reached_the_furthest_common_step(tmp_path):
    # vi-learn's seed 1 is still running (2 test points): the claim compares at 3,000 steps without it
    plant(tmp_path / "h", "fig1-lift-h", {"lift-single-front-cpu": [[0, 10, 20], [0, 12, 22]],
                                           "lift-vi-learn-22-cpu": [[0, 40, 50], [0, 30]]})
    row = next(r for r in claims([load_sweep(tmp_path / "h")]) if r["worse"] == "lift-single-front-cpu")
    assert row["env_steps"] == 3000 and row["seeds"] == [1, 2] and row["final"]["ratio"] == pytest.approx(50 / 21)
    assert row["final"]["verdict"] == "not resolved (one seed)"  # no interval over seeds
    results = table([load_sweep(tmp_path / "h")])["runs"]["lift-vi-learn-22-cpu"]
    assert (results["seeds"], results["running"], results["final_return"]) == (1, 1, 50)
    assert "| lift-vi-learn-22-cpu | 1 (+1 running) | 3,000 | 50.0 ± n/a (one seed) |" in \
        write_table(table([load_sweep(tmp_path / "h")]), tmp_path / "t")[0].read_text()
    # test schedules that differ: compared at the steps both have
    metrics = tmp_path / "h" / "lift-vi-learn-22-cpu" / "seed1" / "metrics.jsonl"
    metrics.write_text(metrics.read_text().replace('"step": 2000', '"step": 2500'))
    metrics = tmp_path / "h" / "lift-vi-learn-22-cpu" / "seed0" / "metrics.jsonl"
    metrics.write_text(metrics.read_text().replace('"step": 3000', '"step": 3500'))
    row = next(r for r in claims([load_sweep(tmp_path / "h")]) if r["worse"] == "lift-single-front-cpu")
    assert row["env_steps"] == 2000 and row["seeds"] == [1, 2] and row["final"]["ratio"] == pytest.approx(40 / 11)


def test_claims_prefer_one_sweeps_pair_and_take_the_occluded_fixed_multi_view(tmp_path):
    plant(tmp_path / "a", "cpu-a", {"lift-single-front-cpu": [[0, 10]], "lift-vi-learn-22-cpu": [[0, 20]]})
    plant(tmp_path / "b", "cpu-b", {"lift-single-front-cpu": [[0, 40]], "lift-vi-learn-22-cpu": [[0, 30]]})
    rows = [r for r in claims([load_sweep(tmp_path / d) for d in "ab"]) if r["worse"].startswith("lift-single")]
    assert [r["final"]["ratio"] for r in rows] == [pytest.approx(2.0)]  # a's pair, never a's vi-learn over b's single
    plant(tmp_path / "o", "cpu-occluded", {"liftoccluded-multi-front-best-cpu": [[0, 10]],
                                            "liftoccluded-vi-learn-22-cpu": [[0, 30]]})
    row = next(r for r in claims([load_sweep(tmp_path / "o")]) if r["claim"] == "vi-learn-22 beats fixed multi-view")
    assert row["task"] == "liftoccluded" and row["final"]["ratio"] == pytest.approx(3.0)
    # two sweeps of one grid keep apart: labelled with their directories
    plant(tmp_path / "c", "cpu-a", {"lift-single-front-cpu": [[0, 50]]})
    labels = set(table([load_sweep(tmp_path / d) for d in "ac"])["runs"])
    assert labels == {f"lift-single-front-cpu [{tmp_path / d}]" for d in "ac"} | {"lift-vi-learn-22-cpu"}


def test_viewpoint_choices_pool_the_steps_of_all_seeds(tmp_path):
    plant(tmp_path / "o", "cpu-occluded", {"liftoccluded-vi-learn-22-cpu": [[5, 40], [5, 20]],
                                            "liftoccluded-single-front-cpu": [[5, 10]]})
    run = tmp_path / "o" / "liftoccluded-vi-learn-22-cpu"
    for seed, (steps, sees) in enumerate([(100, 0.9), (300, 0.5)]):
        (run / f"seed{seed}" / "choice_visibility.json").write_text(json.dumps(
            {"steps": steps, "chosen_sees": sees, "oracle_sees": 1.0, "uniform_sees": 0.2, "best_fixed_sees": 0.4}))
    results = table([load_sweep(tmp_path / "o")])
    choice = results["runs"]["liftoccluded-vi-learn-22-cpu"]["viewpoint"]
    assert choice["chosen_sees"] == pytest.approx((100 * 0.9 + 300 * 0.5) / 400)  # 0.6, not the seeds' mean 0.7
    assert "viewpoint" not in results["runs"]["liftoccluded-single-front-cpu"]
    md, _ = write_table(results, tmp_path / "t")
    assert "| liftoccluded-vi-learn-22-cpu | 60% | 100% | 20% | 40% |" in md.read_text()


def test_plot_command_writes_png_pdf_and_tables(tmp_path):
    plant(tmp_path / "m", "fig1-middle-cpu", {"door-single-front-cpu": [[1, 2], [2, 3]],
                                                "door-vi-learn-3-cpu": [[2, 4], [3, 5]]})
    r = viewimag("plot", "--runs", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    for name in ("figure1.png", "figure1.pdf", "results.md", "results.json"):
        assert (tmp_path / "m" / name).stat().st_size > 0
    assert "| door-vi-learn-3-cpu | 2 | 2,000 | 4.5 ± 6.4 | 4.5 | 0% |" in r.stdout
    r = viewimag("plot", "--runs", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "not a sweep directory" in r.stderr


def test_a_combined_sweep_draws_one_panel_per_paper_panel(tmp_path):
    plant(tmp_path / "d", "fig1-door-cpu", {"door-single-front-cpu": [[1, 2]], "door-vi-learn-22-cpu": [[3, 4]],
                                              "door-vi-random-3-cpu": [[5, 6]]})
    panels = panels_of(load_sweep(tmp_path / "d"))
    # middle: single, multi, learn-22, learn-3; right: learn-22, learn-3, random-22, random-3
    assert [p["grid"] for p in panels] == ["fig1-middle-cpu", "fig1-right-cpu"]
    assert sorted(panels[0]["curves"]) == ["door-single-front-cpu", "door-vi-learn-22-cpu"]
    assert sorted(panels[1]["curves"]) == ["door-vi-learn-22-cpu", "door-vi-random-3-cpu"]
    plant(tmp_path / "m", "fig1-middle-cpu", {"door-single-front-cpu": [[1, 2]]})
    assert [p["grid"] for p in panels_of(load_sweep(tmp_path / "m"))] == ["fig1-middle-cpu"]  # a sweep of one panel


def test_the_panels_share_one_return_axis(tmp_path):
    # the middle panel's runs return ~1, the right panel's ~100: one shared axis must cover both
    plant(tmp_path / "d", "fig1-door-cpu", {"door-single-front-cpu": [[1, 2], [1, 3]],
                                              "door-vi-random-3-cpu": [[90, 100], [95, 110]]})
    fig = draw(panels_of(load_sweep(tmp_path / "d")))
    middle, right = fig.axes[:2]
    assert middle.get_ylim() == right.get_ylim()
    lo, hi = middle.get_ylim()
    assert lo <= 1 and hi >= 110
    assert middle.get_ylabel() == "test return" and right.get_ylabel() == ""
    # the axis spans the seeds' returns (1..110) with a margin, not the 2-seed band (t = 12.7: up to 168)
    half = stats.t.ppf(0.975, 1) * np.std([100, 110], ddof=1) / np.sqrt(2)
    assert 105 + half > 160 and hi < 125 and lo > -15


def test_plot_compares_nerf_runs_held_out_curves(tmp_path):
    def plant(name, curve):  # {iteration: (mean gain, weakest)}, among training rows that plot ignores
        run = tmp_path / name
        run.mkdir()
        lines = [{"iteration": i, "loss": 0.1} for i in (50, 100)]
        lines += [{"iteration": i, "heldout_gain_mean": m, "heldout_gain_min": w} for i, (m, w) in curve.items()]
        (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
        return str(run)

    a = plant("base", {250: (0.5, -0.3), 500: (1.0, 0.0)})
    b = plant("variant", {250: (0.7, -0.1), 500: (0.9, 0.2), 750: (1.5, 0.6)})
    r = viewimag("plot", "--runs", a, b, "--out", str(tmp_path / "ab"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ab.png").stat().st_size > 0
    lines = r.stdout.splitlines()
    assert lines[3].split() == ["base", "500", "+1.00", "+0.00", "|"]
    # Last scores at 750; against base at 250 and 500: (+0.2 - 0.1) / 2 = +0.05, ahead at one of the two.
    assert lines[4].split("|")[0].split() == ["variant", "750", "+1.50", "+0.60"]
    assert lines[4].split("|")[1].strip() == "+0.05 dB over 2 points, ahead at 1"
    (tmp_path / "untracked").mkdir()
    (tmp_path / "untracked" / "metrics.jsonl").write_text(json.dumps({"iteration": 50, "loss": 0.1}) + "\n")
    r = viewimag("plot", "--runs", a, str(tmp_path / "untracked"))
    assert r.returncode == 2 and "no held-out scores" in r.stderr
