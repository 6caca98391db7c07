"""The multi-view dataset: the file contract, exact re-rendering, validation, interruption and resume."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from viewimag.analysis import nerf_eval
from viewimag.envs.dataset import EPISODE_FIELDS, MultiViewDataset
from viewimag.envs.render import StateRenderer
from viewimag.envs.tasks import EnvConfig
from viewimag.errors import UserError
from viewimag.run.collect import CollectConfig, collect, episode_seed
from viewimag.synthesis.base import SynthesisConfig, make_synthesizer

ENV = dict(task="Door", horizon=8)


@pytest.fixture(scope="module")
def views_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("views") / "v3.json"
    path.write_text('[{"name": "left", "lookat": [-0.15, -0.2, 1.0], "distance": 1.4, "azimuth": 120, '
                    '"elevation": -30}, {"name": "side", "camera": "side"}]')
    return path


def env_config(views_file, **kw):
    return EnvConfig(**{**ENV, "views": str(views_file), **kw})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, views_file):
    out = tmp_path_factory.mktemp("data") / "door.h5"
    collect(env_config(views_file), CollectConfig(str(out), episodes=2, workers=1, seed=7), log=lambda _: None)
    return out


def test_file_contract(dataset):
    with h5py.File(dataset) as f:
        assert f.attrs["format"] == "viewimag-multiview" and f.attrs["task"] == "Door"
        assert list(f.attrs["viewpoint_names"]) == ["left", "side"]
        assert list(f.attrs["image_size"]) == [64, 64] and "opengl" in f.attrs["camera_convention"]
        assert sorted(k for k in f) == ["episode_0", "episode_1"]
        g = f["episode_1"]
        T = 4  # horizon 8 control steps, action repeat 2
        assert g["images"].shape == (T + 1, 2, 64, 64, 3) and g["images"].dtype == np.uint8
        assert g["images"].chunks == (1, 2, 64, 64, 3) and g["images"].compression == "gzip"
        assert g["actions"].shape == (T, 7) and g["rewards"].shape == (T,) and g["success"].shape == (T,)
        assert g["proprio"].shape[0] == T + 1 and g["states"].shape[0] == T + 1
        assert g["c2w"].shape == (2, 4, 4) and g["intrinsics"].shape == (2, 3, 3)
        assert "<mujoco" in g.attrs["model_xml"]


def test_images_re_render_exactly_from_saved_states(dataset):
    with MultiViewDataset(dataset) as data:
        assert data.state_layout[0] == ("time", 1)
        for i in range(len(data)):
            ep = data.episode(i)
            replay = StateRenderer(ep.model_xml, *data.image_size)
            for t in (0, len(ep.actions)):
                np.testing.assert_array_equal(replay.render(ep.states[t], data.viewpoints), ep.images[t])
            c2w, K = replay.renderer.cameras(replay.data, data.viewpoints)
            np.testing.assert_allclose(c2w, ep.c2w, atol=1e-9)
            np.testing.assert_allclose(K, ep.intrinsics)
            replay.close()
            # The random policy's actions follow from the episode's seed alone.
            expected = np.random.default_rng(episode_seed(7, i)).uniform(-1, 1, (len(ep.actions), 7))
            np.testing.assert_allclose(ep.actions, expected.astype(np.float32))


def test_loader_rejects_truncated_foreign_and_mismatched_files(dataset, tmp_path):
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(dataset.read_bytes()[: dataset.stat().st_size // 2])
    with pytest.raises(UserError, match=f"{truncated}: .*(truncated or corrupt)"):
        MultiViewDataset(truncated)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(UserError, match=f"{foreign}: not a viewimag multi-view dataset"):
        MultiViewDataset(foreign)
    for field, value in [("c2w", np.zeros((3, 4, 4))), ("images", np.zeros((2, 2, 64, 64, 3), np.uint8))]:
        bad = tmp_path / f"bad_{field}.h5"
        shutil.copy(dataset, bad)
        with h5py.File(bad, "a") as f:
            del f["episode_0"][field]
            f["episode_0"][field] = value
        with pytest.raises(UserError, match=f"{bad}: episode_0/{field} has shape"):
            MultiViewDataset(bad)
    missing = tmp_path / "missing.h5"
    shutil.copy(dataset, missing)
    with h5py.File(missing, "a") as f:
        del f["episode_1"]["states"]
    with pytest.raises(UserError, match=r"episode_1: missing \['states'\]"):
        MultiViewDataset(missing)


def test_depth_of_named_viewpoints_is_recorded_and_checked(tmp_path, views_file, dataset):
    """--depth side: each step's depth image of that viewpoint (metres along its optical axis, as MuJoCo renders
    it from the saved state); the other fields as without depth; bad names and missing depth are clear errors."""
    out = tmp_path / "depth.h5"
    with pytest.raises(UserError, match=r"--depth names viewpoints \['top'\].*valid: left, side"):
        collect(env_config(views_file), CollectConfig(str(out), episodes=1, workers=1, seed=7, depth="top"))
    assert not out.exists()
    collect(env_config(views_file), CollectConfig(str(out), episodes=1, workers=1, seed=7, depth="side"),
            log=lambda _: None)
    with MultiViewDataset(out) as data, MultiViewDataset(dataset) as plain:
        assert data.depth_views == [1] and plain.depth_views == []
        ep, ref = data.episode(0), plain.episode(0)
        assert ep.depth.shape == (5, 1, 64, 64) and ep.depth.dtype == np.float16 and ref.depth is None
        np.testing.assert_array_equal(ep.images, ref.images)
        sim = StateRenderer(ep.model_xml, 64, 64)
        sim.render(ep.states[3], data.viewpoints)  # sets the state
        np.testing.assert_allclose(ep.depth[3, 0], sim.renderer.depth(sim.data, data.viewpoints[1]), rtol=1e-3)
        sim.close()
        assert 0.3 < ep.depth.min() and ep.depth.max() < 10
    with h5py.File(out, "a") as f:
        del f["episode_0"]["depth"]
    with pytest.raises(UserError, match=r"episode_0: missing \['depth'\]"):
        MultiViewDataset(out)


def test_every_kth_step_records_those_observations_and_all_actions(tmp_path, views_file, dataset):
    """--every 3 over 4 agent steps: the observations of steps 0 and 3 exactly as a full recording has them,
    every action and reward; the file says so, resume checks it, and bad frames are a clear error."""
    out = tmp_path / "every3.h5"
    collect(env_config(views_file), CollectConfig(str(out), episodes=2, workers=1, seed=7, every=3), log=lambda _: None)
    with MultiViewDataset(out) as data, MultiViewDataset(dataset) as full:
        assert data.frame_every == 3 and full.frame_every == 1
        for i in range(2):
            ep, ref = data.episode(i), full.episode(i)
            np.testing.assert_array_equal(ep.frames, [0, 3])
            assert ref.frames is None and len(ep.actions) == len(ref.actions) == 4
            for name in ("images", "states", "proprio"):
                np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name)[[0, 3]])
            for name in ("actions", "rewards", "success", "c2w"):
                np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name))
        assert data.row(1, 3) == 1 and full.row(1, 3) == 3
        with pytest.raises(UserError, match=r"episode_1: step 2 was not recorded \(steps 0\.\.3, one in 3\)"):
            data.row(1, 2)
        with pytest.raises(UserError, match=r"step 5 was not recorded \(steps 0\.\.4\)"):
            full.row(1, 5)
        # eval-nerf's stride counts agent steps: every 3rd step of both files is the same 2 steps per episode
        mirror, mean = make_synthesizer(SynthesisConfig("test_synthesis:Mirror")), np.zeros((2, 64, 64, 3), np.uint8)
        framed, ref = (nerf_eval.evaluate(mirror, d, mean, real_view="left", stride=3, log=len) for d in (data, full))
        assert framed["steps"] == ref["steps"] == 4 and framed["viewpoints"] == ref["viewpoints"]
        with pytest.raises(UserError, match=r"records one step in 3 .* must be a multiple of 3 \(got 2\)"):
            nerf_eval.evaluate(mirror, data, mean, real_view="left", stride=2, log=len)
    with pytest.raises(UserError, match="collected with --every 3, this run has --every 1"):
        collect(env_config(views_file), CollectConfig(str(out), episodes=3, workers=1, seed=7, resume=True))
    with pytest.raises(UserError, match="every must be a positive integer"):
        collect(env_config(views_file), CollectConfig(str(tmp_path / "x.h5"), episodes=1, workers=1, every=0))
    with h5py.File(out, "a") as f:
        del f["episode_1"]["frames"]
        f["episode_1"]["frames"] = np.array([3, 0], np.int32)
    with pytest.raises(UserError, match=r"episode_1/frames must be increasing agent steps in 0\.\.4"):
        MultiViewDataset(out)


def test_existing_output_needs_resume_and_matching_settings(dataset, views_file):
    before = dataset.read_bytes()
    with pytest.raises(UserError, match="exists; pass --resume"):
        collect(env_config(views_file), CollectConfig(str(dataset), episodes=2, workers=1, seed=7))
    with pytest.raises(UserError, match="seed=7, this run has 8"):
        collect(env_config(views_file), CollectConfig(str(dataset), episodes=3, workers=1, seed=8, resume=True))
    assert dataset.read_bytes() == before


def test_kill_during_collection_then_resume(tmp_path, views_file):
    """kill -9 mid-collection keeps whole episodes only; --resume completes the same dataset."""
    out = tmp_path / "door.h5"
    cmd = [sys.executable, "-m", "viewimag.cli", "collect", "--task", "Door", "--views", str(views_file),
           "--horizon", "8", "--episodes", "3", "--workers", "1", "--seed", "7", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = tmp_path / "door.h5.partial"
    deadline = time.time() + 120
    while not list(staging.glob("episode_*.h5")) and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = sorted(p.name for p in staging.glob("episode_*.h5"))
    assert kept and not out.exists()
    for part in staging.glob("episode_*.h5"):
        with h5py.File(part) as f:  # every kept episode is whole
            assert all(name in f[part.stem] for name in EPISODE_FIELDS)
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"({len(kept)} already done)" in done.stdout
    assert not staging.exists()
    with MultiViewDataset(out) as data:
        assert len(data) == 3
        for i in range(3):
            expected = np.random.default_rng(episode_seed(7, i)).uniform(-1, 1, (4, 7)).astype(np.float32)
            np.testing.assert_allclose(data.episode(i).actions, expected)


def test_two_workers_give_the_same_episodes(tmp_path, views_file, dataset):
    out = tmp_path / "two.h5"
    collect(env_config(views_file), CollectConfig(str(out), episodes=2, workers=2, seed=7), log=lambda _: None)
    with MultiViewDataset(out) as a, MultiViewDataset(dataset) as b:
        for i in range(2):
            np.testing.assert_array_equal(a.episode(i).images, b.episode(i).images)
            np.testing.assert_array_equal(a.episode(i).states, b.episode(i).states)


def test_resume_adds_episodes_to_a_finished_file(tmp_path, views_file, dataset):
    out = tmp_path / "grow.h5"
    shutil.copy(dataset, out)
    collect(env_config(views_file), CollectConfig(str(out), episodes=3, workers=1, seed=7, resume=True),
            log=lambda _: None)
    with MultiViewDataset(out) as grown, MultiViewDataset(dataset) as orig:
        assert len(grown) == 3
        np.testing.assert_array_equal(grown.episode(1).images, orig.episode(1).images)
    assert os.listdir(tmp_path) == ["grow.h5"]


def test_resume_of_a_file_collected_before_settings_were_added(tmp_path, views_file, dataset):
    """A file written before an env setting existed was collected at that setting's default: it can
    grow at the default, not with the setting changed."""
    out = tmp_path / "old.h5"
    shutil.copy(dataset, out)
    with h5py.File(out, "a") as f:
        old = json.loads(f.attrs["env_config"])
        del old["hand_box"], old["door_occlusion"]
        f.attrs["env_config"] = json.dumps(old)
    with pytest.raises(UserError, match="env_config="):
        collect(env_config(views_file, hand_box=True), CollectConfig(str(out), episodes=3, workers=1, seed=7,
                                                                      resume=True), log=lambda _: None)
    collect(env_config(views_file), CollectConfig(str(out), episodes=3, workers=1, seed=7, resume=True),
            log=lambda _: None)
    with MultiViewDataset(out) as grown:
        assert len(grown) == 3


def test_workers_die_with_a_killed_collection(tmp_path, views_file):
    out = tmp_path / "door.h5"
    cmd = [sys.executable, "-m", "viewimag.cli", "collect", "--task", "Door", "--views", str(views_file),
           "--horizon", "400", "--episodes", "4", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: set[int] = set()
    deadline = time.time() + 60
    while len(children) < 2 and time.time() < deadline:
        time.sleep(0.2)
        with open(f"/proc/{proc.pid}/task/{proc.pid}/children") as f:
            children = {int(p) for p in f.read().split()}
    assert len(children) >= 2
    time.sleep(8)  # let the workers start their episodes
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while any(os.path.exists(f"/proc/{p}") for p in children) and time.time() < deadline:
        time.sleep(0.2)
    alive = [p for p in children if os.path.exists(f"/proc/{p}")]
    assert not alive, f"orphaned workers {alive} still run"
