"""vi-learn-3 on Lift end to end, at a tiny size, with the oracle and with a small NeRF (one that takes the
proprioception): it trains, tests, checkpoints, and a run killed with SIGKILL resumes (viewpoint policy and
optimizer included)."""

import json
from concurrent.futures import Future

import pytest
import torch
import yaml

from tests.helpers import TINY, kill_then_resume, viewimag

VI_TINY = TINY  # the tiny budget sizes the viewpoint policy and its pools too
STEPS = 240


def _args(run, *extra):
    return ["train", "--preset", "lift-vi-learn-3-cpu", "--run", str(run), f"steps={STEPS}", *VI_TINY, *extra]


@pytest.fixture(scope="module")
def tiny_nerf(tmp_path_factory):
    d = tmp_path_factory.mktemp("nerf")
    r = viewimag("collect", "--task", "Lift", "--views", "front,3", "--horizon", "20", "--episodes", "1",
                 "--workers", "1", "--out", str(d / "lift.h5"))
    assert r.returncode == 0, r.stderr
    r = viewimag("train-nerf", "--data", str(d / "lift.h5"), "--out", str(d / "run"), "iterations=6",
                 "batch_states=2", "rays_per_view=16", "model.latent_dim=32", "model.encoder_depth=8",
                 "model.plane_res=8", "model.hidden=16", "model.workspace_samples=8", "model.room_samples=8",
                 "model.room_res=[16,16,8]", "model.pixel_channels=4", "model.proprio=true", timeout=600)
    assert r.returncode == 0, r.stderr
    return d / "run" / "nerf.pt"  # it takes the proprioception: the agent loop must hand it over


def test_vi_learn_with_the_oracle_resumes_bit_exactly_after_sigkill(tmp_path):
    straight = tmp_path / "straight"
    r = viewimag(*_args(straight, "synthesis.name=oracle"), timeout=600)
    assert r.returncode == 0, r.stderr
    metrics = [json.loads(line) for line in (straight / "metrics.jsonl").read_text().splitlines()]
    assert any("viewpoint/value_loss" in m for m in metrics)
    assert any("viewpoint/chosen/v3_00" in m for m in metrics)
    state = torch.load(straight / "checkpoint.pt", weights_only=False)
    assert "viewpoint" in state["optim"] and any(k.startswith("viewpoint.") for k in state["agent"])
    killed = tmp_path / "killed"
    kill_then_resume(_args(killed, "synthesis.name=oracle"), killed, straight)
    r = viewimag("viewpoints", "--run", str(straight), "--states", "2")
    assert r.returncode == 0 and (straight / "viewpoints.png").stat().st_size > 0, r.stderr
    r = viewimag("saliency", "--run", str(straight), "--states", "2", "--out", str(tmp_path / "s.png"))
    assert r.returncode == 0 and (tmp_path / "s.png").stat().st_size > 0, r.stderr
    r = viewimag("visibility", "--run", str(straight), "--episodes", "1")
    assert r.returncode == 0, r.stderr
    v = json.loads((straight / "choice_visibility.json").read_text())
    assert v["steps"] == 21 and abs(sum(v["chosen_share"].values()) - 1) < 1e-9
    assert v["chosen_sees"] <= v["oracle_sees"] and v["uniform_sees"] <= v["oracle_sees"]


def test_vi_learn_takes_the_proprioception_for_every_arm_alike(tmp_path):
    """agent.proprio=true in a vi arm (all arms alike): it trains with value learning and its viewpoints report runs."""
    run = tmp_path / "proprio"
    r = viewimag(*_args(run, "synthesis.name=oracle", "agent.proprio=true", f"steps={STEPS // 2}"), timeout=600)
    assert r.returncode == 0, r.stderr
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("viewpoint/value_loss" in m for m in metrics)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert any(k.startswith("wm.proprio_encoder.") for k in state["agent"])
    r = viewimag("viewpoints", "--run", str(run), "--states", "2")
    assert r.returncode == 0 and (run / "viewpoints.png").stat().st_size > 0, r.stderr
    for extra in ([], ["--held-out", "1"]):  # the replay's pools, then a new episode's
        r = viewimag("viewpoints", "--run", str(run), "--anatomy", *extra)
        assert r.returncode == 0, r.stderr
        a = json.loads((run / "value_anatomy.json").read_text())
        assert a["held_out"] == bool(extra) and a["states"] > 0
        assert 0 <= a["top_kl_beyond_real_sees"] <= 1 and a["uniform_sees"] <= a["best_fixed_sees"]
    r = viewimag("viewpoints", "--run", str(run), "--anatomy", "--held-out", "-1")
    assert r.returncode != 0 and "--held-out -1" in r.stderr and "Traceback" not in r.stderr


def test_vi_learn_with_a_small_nerf_trains_and_resumes_after_sigkill(tiny_nerf, tmp_path):
    run = tmp_path / "nerf"
    kill_then_resume(_args(run, f"synthesis.checkpoint={tiny_nerf}"), run)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("viewpoint/value_loss" in m for m in metrics) and any("test/return" in m for m in metrics)


def test_vi_needs_a_matching_nerf(tiny_nerf, tmp_path):
    r = viewimag(*_args(tmp_path / "a"))
    assert r.returncode == 2 and "needs synthesis.checkpoint=PATH" in r.stderr
    r = viewimag("train", "--preset", "lift-vi-learn-22-cpu", "--run", str(tmp_path / "b"),
                 f"synthesis.checkpoint={tiny_nerf}", *VI_TINY)
    assert r.returncode == 2 and "not trained on the candidate viewpoints v22_00" in r.stderr, r.stderr
    r = viewimag("train", "--preset", "door-vi-learn-3-cpu", "--run", str(tmp_path / "c"),
                 f"synthesis.checkpoint={tiny_nerf}", *VI_TINY)
    assert r.returncode == 2 and "trained on Lift, not Door" in r.stderr, r.stderr
    r = viewimag("train", "--preset", "lift-vi-learn-3-cpu", "--run", str(tmp_path / "d"), "env.views=front,side",
                 "synthesis.name=oracle", *VI_TINY)
    assert r.returncode == 2 and "view-imagination takes one real view" in r.stderr


class _Recorder:
    """A sweep backend that runs nothing: it records each command and answers success."""

    def __init__(self):
        self.commands = []

    def submit(self, command, log):
        self.commands.append(command)
        done = Future()
        done.set_result(0)
        return done

    def close(self):
        pass


def test_a_sweep_refuses_a_nerf_that_cannot_imagine_a_run_before_starting_any(tiny_nerf, tmp_path):
    """The NeRF knows front and the 3-set: a grid with vi-learn-22 is refused before its single-view run
    starts; with that arm's candidates set to views the NeRF knows (preset_overrides), every run is submitted,
    the override on the vi arm's command alone."""
    from viewimag.run.sweep import load_grid, sweep

    spec = {"name": "nerf", "presets": ["lift-single-front-cpu", "lift-vi-learn-22-cpu"],
            "overrides": [*VI_TINY, f"synthesis.checkpoint={tiny_nerf}"]}
    path, out = tmp_path / "grid.yaml", tmp_path / "sweep"
    path.write_text(yaml.safe_dump(spec))
    r = viewimag("sweep", "--grid", str(path), "--seeds", "1", "--out", str(out), "--workers", "1")
    assert r.returncode == 2 and "not trained on the candidate viewpoints v22_00" in r.stderr, r.stderr
    assert not (out / "lift-single-front-cpu").exists()
    pick = "agent.viewpoint.candidates=v3_00,v3_02"
    path.write_text(yaml.safe_dump(spec | {"preset_overrides": {"lift-vi-learn-22-cpu": [pick]}}))
    backend = _Recorder()
    state = sweep(load_grid(str(path), []), 1, out, backend, log=lambda _: None, poll=0.01)
    assert len(state["done"]) == 2 and [pick in c for c in backend.commands] == [False, True]
