"""The learning report: every seed's curve against the random policy and the signs of collapse, from
run directories written by hand (numbers worked out below)."""

import json

import pytest
import yaml

from viewimag.analysis.learning import arm_curves, find_runs, load, name_arms, report
from viewimag.errors import UserError


def _run(path, tests, phases, random=None, done=None, env=None, train=()):
    path.mkdir(parents=True)
    lines = [{"step": s, "train/return": r, "train/success": ok, "train/prefill": pre} for s, r, ok, pre in train]
    lines += [{"step": s, "behavior/action_saturation": sat, "behavior/value_max": vmax, "behavior/value_bound": 78.0}
             for s, sat, vmax in phases]
    lines += [{"step": s, "test/return": r, "test/success": ok} for s, r, ok in tests]
    (path / "metrics.jsonl").write_text("\n".join(json.dumps(m) for m in lines) + "\n")
    env = env or {"task": "Lift", "views": "front", "horizon": 200}
    (path / "config.yaml").write_text("# ran on cpu in fp32\n" + yaml.safe_dump({"test_episodes": 8, "env": env}))
    if random is not None:
        (path / "eval-random.json").write_text(json.dumps({"return_mean": random}))
    if done is not None:
        (path / "done.json").write_text(json.dumps({"steps": 30000, "env_steps": 30000, "wall_min": done}))


def test_learning_report_per_seed(tmp_path):
    sweep = tmp_path / "sweep"
    _run(sweep / "lift-x-cpu" / "seed0", [(10000, 1.0, 0.0), (20000, 80.0, 0.5), (30000, 30.0, 0.0)],
         [(10000, 0.1, 5.0), (20000, 0.3, 90.0)], random=4.0, done=70.5,
         # exploring episodes after the 20,000 test up to the 30,000 one count (60 and 90); prefill, earlier and
         # later ones do not
         train=[(5000, 100.0, 1.0, 1.0), (20000, 20.0, 0.0, 0.0), (25000, 60.0, 1.0, 0.0), (30000, 90.0, 0.0, 0.0),
                (30200, 5.0, 0.0, 0.0)])
    _run(sweep / "lift-x-cpu" / "seed1", [(10000, 2.0, 0.0), (20000, 50.0, 0.25), (30000, 60.0, 0.375)],
         [(10000, 0.05, 1.0), (20000, 0.15, 10.0)])
    md, js, png = report([sweep], tmp_path / "out")
    rows = {r["seed"]: r for r in json.loads(js.read_text())}
    a, b = rows["seed0"], rows["seed1"]
    assert (a["final_return"], a["final_vs_random"], a["best_return"], a["best_at"]) == (30.0, 7.5, 80.0, 20000)
    assert a["fell_below_half_best"] and not b["fell_below_half_best"]  # 30 < 40; 60 is the best
    assert (a["max_saturation"], a["critic_above_bound"], a["wall_min"], a["finished"]) == (0.3, 1, 70.5, True)
    assert (a["explore_return"], a["explore_success"], a["explore_episodes"]) == (75.0, 0.5, 2)
    assert b["explore_episodes"] == 0
    assert b["random_return"] == 4.0 and b["final_vs_random"] == 15.0  # the preset's baseline, from seed0
    assert (b["final_success"], b["best_success"], b["finished"]) == (0.375, 0.375, False)
    assert "| lift-x-cpu | seed1 (unfinished) | 30,000 | 60.0 | 15.0× |" in md.read_text()
    assert "| no | – |" in md.read_text() and "| yes | 75.0 / 50% (2) |" in md.read_text()
    assert "Test episodes per point: 8" in md.read_text() and png.stat().st_size > 10_000
    _run(tmp_path / "lone", [(10000, 1.0, 0.0)], [(10000, 0.1, 1.0)])
    with pytest.raises(UserError, match="no random-policy baseline for lone"):
        report([tmp_path / "lone"], tmp_path / "out2")


def test_a_preset_without_a_baseline_takes_that_of_the_same_environment_through_other_views(tmp_path):
    sweep = tmp_path / "sweep"
    _run(sweep / "lift-single-front-cpu" / "seed0", [(30000, 40.0, 0.5)], [], random=4.0)
    _run(sweep / "lift-multi-front-side-cpu" / "seed0", [(30000, 20.0, 0.0)], [],
         env={"task": "Lift", "views": "front,side", "horizon": 200})
    _run(sweep / "lift-long-cpu" / "seed0", [(30000, 20.0, 0.0)], [],
         env={"task": "Lift", "views": "front", "horizon": 500})  # another environment: no baseline
    with pytest.raises(UserError, match="no random-policy baseline for lift-long-cpu"):
        report([sweep], tmp_path / "out")
    (sweep / "lift-long-cpu" / "seed0" / "eval-random.json").write_text(json.dumps({"return_mean": 10.0}))
    _run(sweep / "lift-single-front-cpu" / "seed1", [], [])  # started, no test point yet
    md, js, _ = report([sweep], tmp_path / "out")
    assert "Started, not yet tested: lift-single-front-cpu/seed1." in md.read_text()
    rows = {r["preset"]: r for r in json.loads(js.read_text())}
    assert rows["lift-multi-front-side-cpu"]["final_vs_random"] == 5.0 and rows["lift-long-cpu"]["random_return"] == 10
    assert "lift-multi-front-side-cpu: that of lift-single-front-cpu (the same environment" in md.read_text()


def test_one_preset_in_two_sweeps_is_two_arms_compared_over_seeds(tmp_path):
    """Final returns 60, 80, 100 (base) and 30, 40, 50 (cheap): means 80 and 40, ratio 0.5; t-intervals by hand
    (t_0.975 with 2 degrees of freedom 4.303, sd 20 and 10 over sqrt(3)); Fieller's interval by its formula."""
    for sweep, finals in (("base", (60.0, 80.0, 100.0)), ("cheap", (30.0, 40.0, 50.0))):
        for seed, final in enumerate(finals):
            _run(tmp_path / sweep / "lift-single-front-cpu" / f"seed{seed}", [(10000, 1.0, 0.0), (30000, final, 0.5)],
                 [], random=4.0)
    md, js, _ = report([tmp_path / "base", tmp_path / "cheap"], tmp_path / "out")
    rows = json.loads(js.read_text())
    assert [r["preset"] for r in rows] == ["lift-single-front-cpu (base)"] * 3 + ["lift-single-front-cpu (cheap)"] * 3
    t = 4.302652729911275
    half_base, half_cheap = t * 20 / 3**0.5, t * 10 / 3**0.5
    # Fieller: (40 - θ 80)^2 <= t^2 (100/3 + θ^2 400/3), a quadratic in θ
    a, b, c = 80**2 - t**2 * 400 / 3, -2 * 40 * 80, 40**2 - t**2 * 100 / 3
    lo, hi = sorted(((-b - s * (b * b - 4 * a * c) ** 0.5) / (2 * a)) for s in (1, -1))
    text = md.read_text()
    assert f"| lift-single-front-cpu (base) | 3 | 80.0 ({80 - half_base:.1f}, {80 + half_base:.1f}) | – |" in text
    assert (f"| lift-single-front-cpu (cheap) | 3 | 40.0 ({40 - half_cheap:.1f}, {40 + half_cheap:.1f}) "
            f"| 0.50× [{lo:.2f}, {hi:.2f}] |") in text
    md, _, _ = report([tmp_path / "base"], tmp_path / "one")  # one arm: no comparison, the preset's own name
    assert "Arms" not in md.read_text() and "| lift-single-front-cpu | seed0 (unfinished) |" in md.read_text()


def test_the_arms_overlay_averages_the_steps_every_seed_has_reached(tmp_path):
    """Seeds at 10k/20k/30k returning (1, 20, 60), (3, 40, 90) and one still at 20k with (2, 30): the arm's curve
    stops at 20k, mean (2, 30), range 1-3 and 20-40."""
    for seed, tests in enumerate(([(10000, 1.0, 0.0), (20000, 20.0, 0.0), (30000, 60.0, 0.5)],
                                  [(10000, 3.0, 0.0), (20000, 40.0, 0.0), (30000, 90.0, 0.5)],
                                  [(10000, 2.0, 0.0), (20000, 30.0, 0.0)])):
        _run(tmp_path / "a" / "lift-single-front-cpu" / f"seed{seed}", tests, [], random=4.0)
    _run(tmp_path / "b" / "lift-single-front-cpu" / "seed0", [(10000, 5.0, 0.0)], [], random=4.0)
    runs = [load(r) for r in find_runs([tmp_path / "a", tmp_path / "b"])]
    name_arms(runs)
    curves = arm_curves(runs)
    steps, mean, lo, hi = curves["lift-single-front-cpu (a)"]
    assert steps.tolist() == [10000, 20000] and mean.tolist() == [2.0, 30.0]
    assert (lo.tolist(), hi.tolist()) == ([1.0, 20.0], [3.0, 40.0])
    assert curves["lift-single-front-cpu (b)"][1].tolist() == [5.0]
    _, _, png = report([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert png.stat().st_size > 10_000
