"""Rendering: broken-frame detection, visual geoms only, right side up, exact replay from state."""

import os

import numpy as np
import pytest

from viewimag.envs.cameras import Viewpoint
from viewimag.envs.render import StateRenderer, frame_is_broken
from viewimag.envs.tasks import EnvConfig, ViewEnv
from viewimag.errors import RenderError

FRONT = Viewpoint("front", "frontview")
FREE = Viewpoint("free", None, (-0.15, -0.2, 1.0), 1.5, 120.0, -30.0)


def test_frame_checks():
    rng = np.random.default_rng(0)
    assert frame_is_broken(np.full((64, 64, 3), 128, np.uint8))
    assert frame_is_broken(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    ramp = np.broadcast_to(np.arange(64, dtype=np.uint8)[None, :, None] * 4, (64, 64, 3))
    assert not frame_is_broken(np.ascontiguousarray(ramp))


def test_real_frames_pass_the_check(lift_env):
    for img in lift_env.render([FRONT, FREE]):
        assert not frame_is_broken(img)


def test_broken_frame_is_rendered_again(lift_env, monkeypatch):
    r = lift_env.renderer
    good = r.render(lift_env.data, [FRONT])[0]
    inner = r._renderer
    calls = []
    real_render = inner.render

    def flaky():
        calls.append(1)
        return np.zeros_like(good) if len(calls) == 1 else real_render()

    monkeypatch.setattr(inner, "render", flaky)
    np.testing.assert_array_equal(r.render(lift_env.data, [FRONT])[0], good)
    assert len(calls) == 2
    monkeypatch.setattr(inner, "render", lambda: np.zeros_like(good))
    with pytest.raises(RenderError, match="constant or noise"):
        r.render(lift_env.data, [FRONT])


def test_only_visual_geoms_are_drawn(door_env):
    for vp in (FRONT, FREE):
        ids = np.unique(door_env.renderer.segmentation(door_env.data, vp))
        ids = ids[ids >= 0]
        assert len(ids) > 5
        assert set(door_env.model.geom_group[ids]) == {1}


def test_images_are_right_side_up(lift_env):
    """The cube projected with our camera matrices lands where the image shows the red cube."""
    lift_env.reset(seed=5)
    cube = lift_env.data.body("cube_main").xpos
    c2w, K = lift_env.cameras([FRONT])
    x = np.linalg.inv(c2w[0]) @ np.append(cube, 1.0)
    u, v = K[0, 0, 0] * x[0] / -x[2] + K[0, 0, 2], K[0, 1, 2] - K[0, 1, 1] * x[1] / -x[2]
    assert 32 < v < 64  # the table is in the lower half of the front view
    seg = lift_env.renderer.segmentation(lift_env.data, FRONT)
    assert seg[int(v), int(u)] in lift_env.target_geoms()
    r, g, b = lift_env.render([FRONT])[0, int(v), int(u)].astype(int)
    assert r > g + 40 and r > b + 40  # robosuite's Lift cube is red
    flipped = seg[::-1]
    assert flipped[int(v), int(u)] not in lift_env.target_geoms()


def test_replay_from_saved_model_and_state_is_exact(door_env):
    views = [FRONT, FREE]
    for seed in (3, 4):  # each reset places the door elsewhere
        door_env.reset(seed=seed)
        for _ in range(3):
            door_env.step(np.full(door_env.action_dim, 0.5))
        live = door_env.render(views)
        replay = StateRenderer(door_env.episode_xml(), 64, 64)
        np.testing.assert_array_equal(replay.render(door_env.state(), views), live)
        # Without the per-episode body poses, the door would be drawn where the XML first put it.
        stale = StateRenderer(door_env._env.model.get_xml(), 64, 64)
        assert np.abs(stale.render(door_env.state(), views).astype(int) - live).mean() > 1.0
        replay.close()
        stale.close()


@pytest.mark.parametrize("visible, own, expect", [("3", None, "3"), ("2,5", None, "2"), ("", None, None),
                                                  ("GPU-8a1f", None, None), ("3", "1", "1")])
def test_egl_renders_on_the_gpu_the_process_was_given(monkeypatch, visible, own, expect):
    from viewimag.gl import configure_gl

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", visible)
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", own or "")  # restored (or removed) after the test
    if own is None:
        monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    assert configure_gl() == "egl"
    assert os.environ.get("MUJOCO_EGL_DEVICE_ID") == expect


def test_the_gl_renderer_is_named():
    env = ViewEnv(EnvConfig(views="front"))
    try:
        env.reset(seed=0)
        name = env.renderer.gl_renderer()
        assert name.startswith(f"MUJOCO_GL={os.environ['MUJOCO_GL']}") and "unknown" not in name
    finally:
        env.close()
