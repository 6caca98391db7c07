"""The command line: bad input gets one line, exit code 2, and nothing written."""


import pytest

from tests.helpers import viewimag


@pytest.mark.parametrize("args,says", [
    (["--task", "Stack"], "unknown task 'Stack'; valid: Lift, LiftOccluded, Door"),
    (["--views", "front,top"], "unknown camera 'top'; valid: front, side, bird, agent"),
    (["--views", "5"], "unknown viewpoint set '5'; valid: 3, 22"),
    (["--image-size", "0"], "image-size must be a positive integer (got 0)"),
    (["--horizon", "ten"], "argument --horizon: invalid int value: 'ten'"),
    (["--episodes", "0"], "episodes must be a positive integer"),
])
def test_bad_collect_input(tmp_path, args, says):
    out = tmp_path / "d.h5"
    r = viewimag("collect", "--out", str(out), *args)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and says in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []


def test_bad_viewpoint_file(tmp_path):
    views = tmp_path / "v.json"
    views.write_text('[{"name": "near", "distance": 0}, {"name": "far", "lookat": [50, 0, 1]}]')
    r = viewimag("collect", "--out", str(tmp_path / "d.h5"), "--views", str(views))
    assert r.returncode == 2 and "viewpoint 'near': distance must be > 0" in r.stderr
    views.write_text('[{"name": "far", "lookat": [50, 0, 1]}]')
    r = viewimag("views", "--out", str(tmp_path / "v.png"), "--views", str(views))
    assert r.returncode == 2 and "look-at (50.0, 0.0, 1.0) is outside the scene" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.json"]


def test_existing_output_is_never_overwritten(tmp_path):
    out = tmp_path / "d.h5"
    out.write_bytes(b"precious")
    r = viewimag("collect", "--out", str(out), "--episodes", "1")
    assert r.returncode == 2 and "exists; pass --resume" in r.stderr
    assert out.read_bytes() == b"precious"


def test_export_of_a_nerf_refuses_a_directory_or_its_own_checkpoint_as_output(tmp_path):
    ckpt = tmp_path / "nerf.pt"
    ckpt.write_bytes(b"fp32 weights")
    r = viewimag("export", "--nerf", str(ckpt), "--out", str(tmp_path))
    assert r.returncode == 2 and f"--out {tmp_path}: a directory; name the file to write" in r.stderr, r.stderr
    r = viewimag("export", "--nerf", str(ckpt), "--out", str(tmp_path / "." / "nerf.pt"))
    assert r.returncode == 2 and "is the checkpoint itself: the fp32 weights would be lost" in r.stderr, r.stderr
    assert ckpt.read_bytes() == b"fp32 weights"


def test_views_picture(tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "views.png"
    r = viewimag("views", "--task", "Door", "--views", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    img = imageio.imread(out)
    assert img.shape[0] > 150 and img.shape[1] > 450  # three labelled panels side by side
    assert img[..., :3].std() > 20


def test_help_lists_subcommands():
    r = viewimag("--help")
    assert r.returncode == 0 and all(c in r.stdout for c in ("collect", "views", "bench"))


def test_presets_lists_every_preset_with_a_line_each():
    from viewimag.run import presets as train

    r = viewimag("presets")
    assert r.returncode == 0
    lines = {line.split()[0]: line for line in r.stdout.splitlines() if line.startswith("  ")}
    changes = {key for key, *_ in train.cpu_changes()}
    assert set(lines) == set(train.PRESETS) | set(train.NERF_PRESETS) | set(train.BUDGETS) | changes
    assert {"batch_size", "agent.model.cnn_depth", "agent.behavior.start_stride"} <= changes
    assert "agent.behavior.gamma" not in changes and "32 -> 16" in lines["agent.model.cnn_depth"]
    assert "steps=30000, test_episodes=8" in lines["learn-cpu"]
    assert "Lift, the front view + one imagined view, learned viewpoint of 22" in lines["lift-vi-learn-22-cpu"]
    assert "DreamerV1 as published" in lines["door-multi-front-side"]
    assert "rendered by the simulator (oracle" in lines["lift-vi-learn-22-oracle-cpu"]
    assert "the posed world model" in lines["lift-vi-learn-22-oracle-posed-cpu"]
    assert "the posed world model" not in lines["lift-vi-learn-22-oracle-cpu"]
    oracle, nerf = train.preset("lift-vi-learn-22-oracle-cpu"), train.preset("lift-vi-learn-22-cpu")
    assert oracle.synthesis.name == "oracle" and nerf.synthesis.name == "nerf"
    nerf.synthesis.name = "oracle"
    assert oracle == nerf  # the synthesizer is all that differs


def test_viewpoints_choices_draws_from_the_metrics_alone_and_refuses_a_run_without_choices(tmp_path):
    import json

    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": 200 * i, "train/prefill": 0.0, "viewpoint/chosen/v0": 0.25, "viewpoint/chosen/v1": 0.75}
            for i in range(1, 4)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    r = viewimag("viewpoints", "--run", str(run), "--choices")
    assert r.returncode == 0, r.stderr
    assert (run / "choices.png").stat().st_size > 5_000  # no checkpoint was needed
    (run / "metrics.jsonl").write_text(json.dumps({"step": 200, "train/return": 1.0}) + "\n")
    r = viewimag("viewpoints", "--run", str(run), "--choices", "--out", str(tmp_path / "c.png"))
    assert r.returncode == 2 and "no viewpoint choices after the prefill" in r.stderr
    assert not (tmp_path / "c.png").exists()
