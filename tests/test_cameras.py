"""Camera matrices and rays, checked against MuJoCo's own cameras, ray casting and renders."""

import json

import mujoco
import numpy as np
import pytest

from viewimag.envs.cameras import Viewpoint, free_c2w, hemisphere, intrinsics, load_viewpoints, pixel_rays
from viewimag.envs.tasks import resolve_views, viewpoint_set
from viewimag.errors import UserError

FREE = [Viewpoint("a", None, (0.0, 0.0, 0.9), 1.4, 150.0, -35.0),
        Viewpoint("b", None, (0.1, -0.1, 0.85), 1.1, 250.0, -60.0, fovy=60.0),
        Viewpoint("c", None, (-0.1, 0.2, 1.0), 2.0, 95.0, -10.0, fovy=30.0)]
FIXED = [Viewpoint(n, n) for n in ("frontview", "sideview", "birdview", "agentview")]


@pytest.mark.parametrize("vp", FREE + FIXED, ids=lambda v: v.name)
def test_pose_matches_mujoco_scene_camera(lift_env, vp):
    r = lift_env.renderer
    r._update(lift_env.data, vp)
    left, right = r.scene.camera[0], r.scene.camera[1]
    c2w = r.c2w(lift_env.data, vp)
    # MuJoCo renders a mono image from the midpoint of its two stereo eyes.
    np.testing.assert_allclose(c2w[:3, 3], (np.array(left.pos) + np.array(right.pos)) / 2, atol=1e-6)
    np.testing.assert_allclose(-c2w[:3, 2], left.forward, atol=1e-6)
    np.testing.assert_allclose(c2w[:3, 1], left.up, atol=1e-6)
    np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-9)
    # Intrinsics from MuJoCo's frustum: half-height / near = tan(fovy / 2) = (H / 2) / fy.
    _, K = r.cameras(lift_env.data, [vp])
    h = lift_env.config.image_size
    assert K[0, 1, 1] == pytest.approx(h / 2 / (left.frustum_top / left.frustum_near), rel=1e-5)
    assert K[0, 0, 0] == pytest.approx(K[0, 1, 1])


def test_free_c2w_by_hand():
    # Azimuth 180, elevation 0: the camera stands on +x and looks along -x, up is +z.
    c2w = free_c2w((0, 0, 1), 2.0, 180.0, 0.0)
    np.testing.assert_allclose(c2w[:3, 3], [2, 0, 1], atol=1e-12)
    np.testing.assert_allclose(-c2w[:3, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 1], [0, 0, 1], atol=1e-12)
    K = intrinsics(90.0, 64, 64)
    assert K[1, 1] == pytest.approx(32.0)
    # The centre ray of a 2x2 image's top-left pixel points up and left by half a pixel each.
    _, d = pixel_rays(np.eye(4), intrinsics(90.0, 2, 2), 2, 2)
    np.testing.assert_allclose(d[0, 0], np.array([-0.5, 0.5, -1]) / np.sqrt(1.5), atol=1e-12)


@pytest.mark.parametrize("task_env,vps", [("lift_env", [FIXED[0], FREE[0], FREE[1]]),
                                          ("door_env", [FIXED[1], FREE[2]])])
def test_rays_hit_what_mujoco_renders(task_env, vps, request):
    env = request.getfixturevalue(task_env)
    r, h = env.renderer, env.config.image_size
    group = np.zeros(6, np.uint8)
    group[1] = 1
    geom = np.zeros(1, np.int32)
    for vp in vps:
        c2w, K = r.cameras(env.data, [vp])
        origins, dirs = pixel_rays(c2w[0], K[0], h, h)
        seg, depth = r.segmentation(env.data, vp), r.depth(env.data, vp)
        agree, depth_err = 0, []
        for v in range(h):
            for u in range(h):
                dist = mujoco.mj_ray(env.model, env.data, origins[v, u], dirs[v, u], group, 1, -1, geom)
                if geom[0] == seg[v, u]:
                    agree += 1
                    if geom[0] >= 0:
                        depth_err.append(abs(dist * dirs[v, u] @ -c2w[0, :3, 2] - depth[v, u]))
        assert agree / h**2 >= 0.95, f"{vp.name}: rays agree with segmentation on {agree / h**2:.1%} of pixels"
        assert np.median(depth_err) < 1e-4 and np.percentile(depth_err, 95) < 1e-2


@pytest.mark.parametrize("n", [3, 22])
@pytest.mark.parametrize("task_env", ["lift_env", "door_env"])
def test_every_candidate_sees_the_target(task_env, n, request):
    env = request.getfixturevalue(task_env)
    targets = env.target_geoms()
    for seed in (1, 2):
        env.reset(seed=seed)
        for vp in viewpoint_set(n, env.config.task):
            pixels = np.isin(env.renderer.segmentation(env.data, vp), targets).sum()
            # A 4 cm cube at 1 m covers a handful of the 64x64 pixels; the handle many more.
            assert pixels >= 2, f"{env.config.task} seed {seed}: {vp.name} sees {pixels} target pixels"


def test_hemisphere_spreads_viewpoints():
    views = hemisphere(22, (0, 0, 1), 1.5)
    assert len({(v.azimuth, v.elevation) for v in views}) == 22
    assert all(-70 <= v.elevation <= -15 and 30 <= v.azimuth <= 330 for v in views)
    positions = np.array([free_c2w(v.lookat, v.distance, v.azimuth, v.elevation)[:3, 3] for v in views])
    np.testing.assert_allclose(np.linalg.norm(positions - [0, 0, 1], axis=1), 1.5)
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=-1) + np.eye(22) * 9
    assert gaps.min() > 0.2  # no two candidates nearly coincide


def test_cameras_and_sets_combine():
    views = resolve_views("front, 3", "Door")
    assert [v.name for v in views] == ["front", "v3_00", "v3_01", "v3_02"]
    assert views[0].camera == "frontview" and all(v.is_free for v in views[1:])


def test_user_sets_from_json_and_yaml(tmp_path):
    items = [{"name": "left", "lookat": [0, 0, 0.9], "distance": 1.2, "azimuth": 90, "elevation": -30},
             {"name": "f", "camera": "front"}]
    (tmp_path / "v.json").write_text(json.dumps(items))
    (tmp_path / "v.yaml").write_text("viewpoints:\n  - {name: left, lookat: [0, 0, 0.9], distance: 1.2, "
                                     "azimuth: 90, elevation: -30}\n  - {name: f, camera: front}\n")
    for path in ("v.json", "v.yaml"):
        views = resolve_views(str(tmp_path / path), "Lift")
        assert views[0] == Viewpoint("left", None, (0.0, 0.0, 0.9), 1.2, 90, -30)
        assert views[1].camera == "frontview"


@pytest.mark.parametrize("make,match", [
    (lambda: Viewpoint("x", None, (0, 0, 1), 0.0), "distance must be > 0"),
    (lambda: Viewpoint("x", None, (0, 0, 1), -1.0), "distance must be > 0"),
    (lambda: Viewpoint("x", None, (40, 0, 1), 1.0), "outside the scene"),
    (lambda: resolve_views("7", "Lift"), "unknown viewpoint set '7'"),
    (lambda: resolve_views("front,top", "Lift"), "unknown camera 'top'"),
    (lambda: viewpoint_set(3, "Stack"), "unknown task 'Stack'"),
])
def test_bad_viewpoints_are_user_errors(make, match):
    with pytest.raises(UserError, match=match):
        make()


def test_bad_viewpoint_file(tmp_path):
    (tmp_path / "bad.json").write_text(json.dumps([{"name": "x", "zoom": 2}]))
    with pytest.raises(UserError, match="unknown fields"):
        load_viewpoints(tmp_path / "bad.json")
    with pytest.raises(UserError, match="cannot read"):
        load_viewpoints(tmp_path / "missing.json")
