"""Sweeps: a grid runs every (preset x seed) on local processes and on a local Ray instance, skips
finished runs, survives a failing one, and refuses bad input before anything starts."""

import json
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from importlib.util import find_spec
from pathlib import Path

import pytest
import yaml

from tests.helpers import TINY, viewimag
from viewimag.errors import UserError

SWEEP_TINY = [*TINY, "steps=80", "test_every=80"]  # 2 random episodes, pretraining, one test


def _grid(tmp_path, presets=("lift-single-front-cpu", "lift-single-side-cpu")):
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({"name": "tiny", "presets": list(presets), "overrides": SWEEP_TINY}))
    return path


def test_local_sweep_runs_skips_finished_and_survives_a_failed_run(tmp_path):
    grid, out = _grid(tmp_path), tmp_path / "sweep"
    (out / "lift-single-side-cpu" / "seed0").mkdir(parents=True)
    (out / "sweep.json").write_text(json.dumps({"grid": "tiny", "presets": ["lift-single-front-cpu",
                                                                            "lift-single-side-cpu"]}))
    (out / "lift-single-side-cpu" / "seed0" / "checkpoint.pt").write_bytes(b"corrupt")  # this run fails
    r = viewimag("sweep", "--grid", str(grid), "--seeds", "1", "--out", str(out), "--workers", "2", "--poll", "1",
                 timeout=600)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED lift-single-side-cpu seed 0" in r.stdout and "corrupt or unreadable checkpoint" in r.stdout
    assert "1 done, 0 running, 0 queued, 1 failed" in r.stdout
    assert json.loads((out / "lift-single-front-cpu" / "seed0" / "done.json").read_text())["env_steps"] == 80
    (out / "lift-single-side-cpu" / "seed0" / "checkpoint.pt").unlink()
    r = viewimag("sweep", "--grid", str(grid), "--seeds", "1", "--out", str(out), "--poll", "1", timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 runs to do, 1 already done" in r.stdout and "2 done, 0 running, 0 queued, 0 failed" in r.stdout


def test_named_cpu_grids_carry_their_budget(tmp_path):
    from viewimag.run.presets import preset
    from viewimag.run.sweep import load_grid, trials

    grid = load_grid("fig1-door-cpu", ["seed=3"])
    middle, right = load_grid("fig1-middle-cpu", []).presets, load_grid("fig1-right-cpu", []).presets
    assert grid.presets == list(dict.fromkeys(middle + right)) and len(grid.presets) == 6
    assert grid.budget == "cpu-grid" and grid.overrides_for("door-vi-learn-3-cpu") == ["seed=3"]
    cfg = grid.config("door-vi-learn-3-cpu")
    assert (cfg.steps, cfg.test_episodes, cfg.synthesis.name, cfg.seed) == (30_000, 8, "oracle", 3)
    command = trials(grid, 1, tmp_path)[0].command(grid.overrides_for(grid.presets[0]), grid.budget)
    assert command[command.index("--budget") + 1] == "cpu-grid"  # each run is told its budget
    assert preset("door-single-front-cpu").steps == 200_000  # the preset itself keeps its size
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump({"name": "g", "presets": ["lift-single-front-cpu"], "budget": "huge"}))
    with pytest.raises(UserError, match="unknown budget 'huge'"):
        load_grid(str(path), [])


def test_a_grid_file_keeps_its_overrides_and_the_command_lines(tmp_path):
    from viewimag.run.sweep import load_grid

    grid = load_grid(str(_grid(tmp_path)), ["seed=3"])
    assert grid.name == "tiny" and grid.overrides_for("lift-single-side-cpu") == [*SWEEP_TINY, "seed=3"]
    grid = load_grid(str(Path(__file__).parents[1] / "grids/cpu-occluded-nerf.yaml"), [])  # the repository's
    assert grid.presets == ["liftoccluded-vi-learn-22-cpu"] and "synthesis.name=nerf" in grid.overrides


def test_a_grid_file_names_its_panels_and_the_sweep_directory_keeps_them(tmp_path):
    from viewimag.analysis.results import load_sweep, panels
    from viewimag.run.sweep import check_out_dir, load_grid

    spec = {"name": "tiny", "presets": ["lift-single-front-cpu", "lift-single-side-cpu", "lift-single-bird-cpu"],
            "panels": {"one": ["lift-single-front-cpu", "lift-single-side-cpu"],
                       "two": ["lift-single-front-cpu", "lift-single-bird-cpu"]}}
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(spec))
    grid = load_grid(str(path), [])
    check_out_dir(tmp_path / "s", grid, 1)
    drawn = panels(load_sweep(tmp_path / "s"))
    assert [(p["grid"], p["presets"]) for p in drawn] == list(spec["panels"].items())
    assert load_grid("fig1-door-cpu", []).panels["fig1-right-cpu"][-1] == "door-vi-random-3-cpu"  # built in
    path.write_text(yaml.safe_dump(spec | {"panels": {"one": ["lift-single-front-cpu", "door-single-front-cpu"]}}))
    with pytest.raises(UserError, match="panel 'one' draws door-single-front-cpu, not among the grid's presets"):
        load_grid(str(path), [])


def test_a_grid_file_gives_one_preset_its_own_overrides(tmp_path):
    """preset_overrides apply to that preset's runs alone, after the grid's and before the command line's; they
    set its budget and its command, the sweep directory records them, and one naming a preset outside the grid
    is refused."""
    from viewimag.run.sweep import budgets, check_out_dir, load_grid, plan, trials

    spec = {"name": "tiny", "presets": ["lift-single-front-cpu", "lift-single-side-cpu"], "overrides": SWEEP_TINY,
            "preset_overrides": {"lift-single-side-cpu": ["steps=160", "env.image_size=32"]}}
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(spec))
    grid = load_grid(str(path), ["seed=3"])
    assert grid.overrides_for("lift-single-front-cpu") == [*SWEEP_TINY, "seed=3"]
    assert grid.overrides_for("lift-single-side-cpu") == [*SWEEP_TINY, "steps=160", "env.image_size=32", "seed=3"]
    assert budgets(grid) == {"lift-single-front-cpu": 80, "lift-single-side-cpu": 160}
    assert budgets(load_grid(str(path), ["steps=240"]))["lift-single-side-cpu"] == 240  # the command line wins
    front, side = trials(grid, 1, tmp_path / "s")
    assert "steps=160" in side.command(grid.overrides_for(side.preset))
    assert "steps=160" not in front.command(grid.overrides_for(front.preset))
    assert plan(grid, 1, tmp_path / "s")[1] == "  lift-single-side-cpu's runs also take: steps=160 env.image_size=32"
    check_out_dir(tmp_path / "s", grid, 1)
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["preset_overrides"] == spec["preset_overrides"]
    path.write_text(yaml.safe_dump(spec | {"preset_overrides": {"door-single-front-cpu": ["steps=10"]}}))
    with pytest.raises(UserError, match="preset_overrides name door-single-front-cpu, not among the grid's presets"):
        load_grid(str(path), [])
    path.write_text(yaml.safe_dump(spec | {"preset_overrides": {"lift-single-side-cpu": ["stpes=10"]}}))
    with pytest.raises(UserError, match="stpes"):
        load_grid(str(path), [])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_head(monkeypatch):
    """A local Ray head on a free port in its own temp dir, with token authentication (Ray's default since
    2.61) and its token in that dir; this test process and its children hold the token. ``ray start``
    fails now and then on a loaded machine (a port taken between our probe and its bind): three tries."""
    pytest.importorskip("ray")
    ray = [sys.executable, "-m", "ray.scripts.scripts"]
    temp = Path(tempfile.mkdtemp(prefix="vi-ray-"))  # short: Ray's socket paths must fit in 107 characters
    (temp / "auth_token").write_text(secrets.token_hex(32))
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(temp / "auth_token"))
    for _ in range(3):
        port = _free_port()
        r = subprocess.run([*ray, "start", "--head", "--port", str(port), "--num-cpus", "1", "--temp-dir", str(temp),
                            "--include-dashboard", "false", "--disable-usage-stats"],
                           capture_output=True, text=True, timeout=180)
        if r.returncode == 0:
            break
        subprocess.run([*ray, "stop", "--force"], capture_output=True, timeout=180)
    else:
        pytest.fail(f"ray start failed three times; its last stderr:\n{r.stderr[-3000:]}")
    yield f"127.0.0.1:{port}"
    subprocess.run([*ray, "stop", "--force"], capture_output=True, timeout=180)
    shutil.rmtree(temp, ignore_errors=True)


def test_ray_sweep_on_a_local_instance(tmp_path, ray_head, monkeypatch):
    grid, out = _grid(tmp_path, ("lift-single-front-cpu",)), tmp_path / "sweep"
    r = viewimag("sweep", "--grid", str(grid), "--seeds", "1", "--out", str(out), "--backend", "ray",
                 "--address", ray_head, "--poll", "1", timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "lift-single-front-cpu" / "seed0" / "done.json").exists()
    assert "1 done, 0 running, 0 queued, 0 failed" in r.stdout
    if find_spec("ray._private.authentication"):  # Ray without token auth lets any token connect
        (tmp_path / "wrong_token").write_text(secrets.token_hex(32))
        monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "wrong_token"))
        r = viewimag("sweep", "--grid", str(grid), "--seeds", "2", "--out", str(out), "--backend", "ray",
                     "--address", ray_head, timeout=300)
        assert r.returncode == 2 and f"the Ray cluster at {ray_head} refused this machine's token" in r.stderr
        assert not (out / "lift-single-front-cpu" / "seed1").exists()


@pytest.mark.parametrize("args,says", [
    (["--grid", "fig9"], "unknown grid 'fig9'; valid: fig1-left"),
    (["--grid", "fig1-left-cpu", "agent.model.depth=2"], "unknown config key 'agent.model.depth'"),
    (["--grid", "fig1-left-cpu", "--backend", "ray"], "--backend ray needs --address"),
    (["--grid", "fig1-left-cpu", "--backend", "ray", "--address", f"127.0.0.1:{_free_port()}"],
     "no Ray cluster answers at 127.0.0.1:"),
    (["--grid", "fig1-left-cpu", "--workers", "8", "--threads", "2"], "would oversubscribe"),
    (["--grid", "fig1-left-cpu", "--only", "lift-single-top-cpu"], "--only lift-single-top-cpu: not a preset of grid"),
    (["--grid", "fig1-left-cpu", "--seeds", "2", "--only", "lift-single-side-cpu:2"], "a seed below --seeds 2"),
])
def test_bad_sweep_input(tmp_path, args, says):
    r = viewimag("sweep", "--out", str(tmp_path / "s"), *args, timeout=120)
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert not (tmp_path / "s").exists()


def test_a_sweep_lists_its_runs_in_order_with_their_state_and_runs_only_those_asked(tmp_path):
    from viewimag.run.sweep import budgets, load_grid, trials

    grid, out = load_grid("fig1-left-cpu", []), tmp_path / "s"
    steps = budgets(grid)["lift-single-front-cpu"]
    (out / "lift-single-front-cpu/seed0").mkdir(parents=True)
    manifest = json.dumps({"grid": "fig1-left-cpu", "presets": grid.presets})
    (out / "sweep.json").write_text(manifest)
    (out / "lift-single-front-cpu/seed0/done.json").write_text(json.dumps({"steps": steps, "wall_min": 78.1}))
    (out / "lift-single-side-cpu/seed0").mkdir(parents=True)  # killed while writing its last line
    (out / "lift-single-side-cpu/seed0/metrics.jsonl").write_text('{"step": 12000}\n{"step": 14000, "te')
    (out / "lift-single-bird-cpu/seed1").mkdir(parents=True)
    (out / "lift-single-bird-cpu/seed1/done.json").write_text(json.dumps({"steps": steps // 2}))  # another budget
    r = viewimag("sweep", "--grid", "fig1-left-cpu", "--seeds", "2", "--out", str(out), "--list")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"[sweep] fig1-left-cpu -> {out}: 6 runs, 1 done, 2 started, 3 not started",
        "  lift-single-front-cpu seed 0: done (78.1 min)",
        "  lift-single-side-cpu seed 0: started (env step 12,000 logged)",
        "  lift-single-bird-cpu seed 0: not started",
        "  lift-single-front-cpu seed 1: not started",
        "  lift-single-side-cpu seed 1: not started",
        "  lift-single-bird-cpu seed 1: started"]
    assert (out / "sweep.json").read_text() == manifest  # listing writes nothing
    chosen = trials(grid, 3, out, ["lift-single-bird-cpu", "lift-single-front-cpu:2"])
    assert [(t.preset, t.seed) for t in chosen] == [("lift-single-bird-cpu", 0), ("lift-single-bird-cpu", 1),
                                                   ("lift-single-front-cpu", 2), ("lift-single-bird-cpu", 2)]


def test_kept_results_restore_only_finished_runs_and_never_over_a_run_here(tmp_path):
    scripts = Path(__file__).parents[1] / "scripts"
    sweep = tmp_path / "machine" / "s"
    for run, files in {"a/seed0": ["metrics.jsonl", "done.json"], "a/seed1": ["metrics.jsonl"],
                       "b/seed0": ["metrics.jsonl", "done.json", "checkpoint.pt"]}.items():
        (sweep / run).mkdir(parents=True)
        for f in files:
            (sweep / run / f).write_text(f"{run}/{f}")
    (sweep / "sweep.json").write_text("{}")
    subprocess.run([scripts / "keep-results.sh", tmp_path / "kept", sweep], check=True)
    fresh = tmp_path / "fresh" / "s"  # another machine: only the repository's copy
    (fresh / "b/seed0").mkdir(parents=True)
    (fresh / "b/seed0/metrics.jsonl").write_text("this machine's run")
    r = subprocess.run([scripts / "restore-results.sh", tmp_path / "kept", fresh], check=True,
                       capture_output=True, text=True)
    assert r.stdout.split() == ["restored", str(fresh / "a/seed0")]
    assert (fresh / "sweep.json").read_text() == "{}"
    assert sorted(p.name for p in (fresh / "a/seed0").iterdir()) == ["done.json", "metrics.jsonl"]
    assert not (fresh / "a/seed1").exists()  # unfinished: no done.json, it restarts from its first step
    assert (fresh / "b/seed0/metrics.jsonl").read_text() == "this machine's run"


def test_a_sweep_directory_of_another_grid_is_refused(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"grid": "fig1-left-cpu", "presets": []}))
    r = viewimag("sweep", "--grid", "fig1-middle-cpu", "--out", str(out), "synthesis.name=oracle")
    assert r.returncode == 2 and "holds the sweep of grid 'fig1-left-cpu', not 'fig1-middle-cpu'" in r.stderr


def test_seed_zero_of_every_preset_comes_first_and_a_grid_may_grow_at_its_end(tmp_path):
    from viewimag.run.sweep import Grid, check_out_dir, trials

    grid = Grid("g", ["a", "b"])
    assert [(t.preset, t.seed) for t in trials(grid, 2, tmp_path)] == [("a", 0), ("b", 0), ("a", 1), ("b", 1)]
    check_out_dir(tmp_path / "s", grid, 2)
    check_out_dir(tmp_path / "s", Grid("g", ["a", "b", "c"]), 2)  # an arm added at the end
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["presets"] == ["a", "b", "c"]
    with pytest.raises(UserError, match="may add presets at its end"):
        check_out_dir(tmp_path / "s", Grid("g", ["b", "a", "c"]), 2)


def test_local_runs_are_spread_over_the_gpus_and_a_run_given_none_sees_none(tmp_path):
    from viewimag.run.sweep import LocalBackend, run_trial

    show = [sys.executable, "-c", "import os, time; time.sleep(0.3); print(os.environ.get('CUDA_VISIBLE_DEVICES'))"]
    backend = LocalBackend(2, 1, gpus=["2", "5"])
    futures = [backend.submit(show, str(tmp_path / f"{k}.log")) for k in range(4)]
    assert [f.result() for f in futures] == [0] * 4
    backend.close()
    seen = [(tmp_path / f"{k}.log").read_text().strip() for k in range(4)]
    assert sorted(seen) == ["2", "2", "5", "5"]  # two workers, one GPU each, reused as runs finish
    assert run_trial(show, str(tmp_path / "none.log"), 1, gpus="") == 0  # Ray gave the trial no GPU
    assert (tmp_path / "none.log").read_text().strip() == ""


def test_a_run_another_process_is_training_is_left_to_it_not_failed(tmp_path):
    """A run whose lock another process holds (here this test, as a train started by hand would) is not started
    a second time, nor counted as failed; once the lock is gone the same command runs it."""
    import os

    from viewimag.run.checkpoint import lock_run

    grid, out = _grid(tmp_path), tmp_path / "sweep"
    run = out / "lift-single-front-cpu" / "seed0"
    run.mkdir(parents=True)
    (out / "sweep.json").write_text(json.dumps({"grid": "tiny", "presets": ["lift-single-front-cpu",
                                                                            "lift-single-side-cpu"]}))
    held = lock_run(run)
    args = ("sweep", "--grid", str(grid), "--seeds", "1", "--out", str(out), "--poll", "1",
            "--only", "lift-single-front-cpu:0")
    r = viewimag(*args, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"lift-single-front-cpu seed 0 is running in another process (pid {os.getpid()})" in r.stdout
    assert "0 runs to do" in r.stdout and "failed" not in r.stdout.split("runs to do")[1].replace("0 failed", "")
    assert not (run / "done.json").exists()
    held.close()
    r = viewimag(*args, timeout=600)
    assert r.returncode == 0 and "1 runs to do" in r.stdout and (run / "done.json").exists(), r.stdout + r.stderr
