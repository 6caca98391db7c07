"""View synthesizers: the interface and registry, the oracle, and the NeRF's rendering and training."""

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
import torch

from viewimag.analysis import nerf_eval
from viewimag.device import resolve_precision
from viewimag.envs.cameras import Viewpoint, free_c2w, intrinsics, pixel_rays, rays_through
from viewimag.envs.dataset import MultiViewDataset
from viewimag.envs.tasks import PROPRIO_POSE, EnvConfig
from viewimag.errors import UserError
from viewimag.run.collect import CollectConfig, collect
from viewimag.run.logger import read_metrics
from viewimag.run.presets import nerf_preset as preset
from viewimag.run.train_nerf import StepData, train_nerf, update_average
from viewimag.synthesis import Scene, Synthesizer, make_synthesizer, nerf
from viewimag.synthesis.base import SynthesisConfig
from viewimag.synthesis.metrics import psnr, ssim
from viewimag.synthesis.nerf import (
    Latent,
    NerfConfig,
    PixelEncoder,
    ViewNeRF,
    composite,
    full_image_rays,
    load_model,
    ray_box,
    stratified,
)
from viewimag.synthesis.nerf.checkpoint import export_half

FREE = [Viewpoint("a", None, (-0.15, -0.2, 1.0), 1.5, 120.0, -30.0),
        Viewpoint("b", None, (-0.1, -0.2, 1.0), 1.4, 230.0, -50.0)]


def front_scene(g, steps: int, with_state: bool = False) -> Scene:
    """The first ``steps`` steps of a dataset episode, seen from its first (front) view alone."""
    cam = [torch.from_numpy(g[k][()][None, :1]).float().expand(steps, -1, -1, -1) for k in ("c2w", "intrinsics")]
    extra = (g["states"][:steps], [str(g.attrs["model_xml"])] * steps) if with_state else ()
    return Scene(torch.from_numpy(g["images"][:steps, :1]), *cam, *extra)


class Mirror(Synthesizer):
    """A third-party synthesizer: returns the first input view for every target."""

    def synthesize(self, scene, targets):
        return scene.images[:, :1].expand(-1, len(targets), -1, -1, -1).to(self.device)


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("nerfdata") / "door.h5"
    views = tmp_path_factory.mktemp("views") / "v.json"
    views.write_text('[{"name": "front", "camera": "front"}, {"name": "a", "lookat": [-0.15, -0.2, 1.0], '
                     '"distance": 1.5, "azimuth": 120, "elevation": -30}, {"name": "b", "lookat": [-0.1, -0.2, 1.0], '
                     '"distance": 1.4, "azimuth": 230, "elevation": -50}]')
    collect(EnvConfig(task="Door", views=str(views), horizon=16), CollectConfig(str(out), episodes=2, workers=1),
            log=lambda _: None)
    return out


@pytest.fixture(scope="module")
def depth_data(small_data, tmp_path_factory):
    """One short episode of small_data's viewpoints with the front view's depth recorded."""
    out = tmp_path_factory.mktemp("depthdata") / "door.h5"
    with MultiViewDataset(small_data) as data:
        views = data.env_config["views"]
    collect(EnvConfig(task="Door", views=views, horizon=4), CollectConfig(str(out), episodes=1, workers=1,
                                                                          depth="front"), log=lambda _: None)
    return out


def tiny_config(iterations):
    cfg = preset("cpu")
    cfg.iterations, cfg.batch_states, cfg.rays_per_view, cfg.log_every = iterations, 4, 64, 10
    cfg.image_every = cfg.checkpoint_every = 10**6
    cfg.model = NerfConfig(latent_dim=64, encoder_depth=8, plane_res=16, plane_channels=8, hidden=32,
                           workspace_samples=16, room_samples=16, room_res=(48, 56, 28))
    return cfg


def test_registry_and_third_party_synthesizers():
    images = torch.randint(0, 255, (2, 1, 8, 8, 3), dtype=torch.uint8)
    scene = Scene(images, torch.eye(4).expand(2, 1, 4, 4), torch.eye(3).expand(2, 1, 3, 3))
    mirror = make_synthesizer(SynthesisConfig("test_synthesis:Mirror"))
    assert torch.equal(mirror.synthesize(scene, FREE)[:, 1], images[:, 0])
    with pytest.raises(UserError, match="unknown synthesizer 'gs'; valid: nerf, oracle"):
        make_synthesizer(SynthesisConfig("gs"))
    with pytest.raises(UserError, match="cannot be imported"):
        make_synthesizer(SynthesisConfig("nowhere.module:Thing"))
    with pytest.raises(ValueError, match=r"need c2w \(B, V, 4, 4\)"):
        Scene(images, torch.eye(4).expand(2, 3, 4, 4), torch.eye(3).expand(2, 1, 3, 3))


class Shifted(Mirror):
    """A third-party synthesizer that declares its one option."""

    option_names = ("shift",)

    def synthesize(self, scene, targets):
        return super().synthesize(scene, targets).roll(self.config.options.get("shift", 0), dims=3)


def test_a_synthesizer_gets_its_options_and_an_unknown_one_is_named():
    images = torch.randint(0, 255, (1, 1, 8, 8, 3), dtype=torch.uint8)
    scene = Scene(images, torch.eye(4).expand(1, 1, 4, 4), torch.eye(3).expand(1, 1, 3, 3))
    shifted = make_synthesizer(SynthesisConfig("test_synthesis:Shifted", options={"shift": 2}))
    assert torch.equal(shifted.synthesize(scene, FREE[:1])[0, 0, :, 2:], images[0, 0, :, :6])
    with pytest.raises(UserError, match="synthesizer 'test_synthesis:Shifted' has no option shfit; valid: shift"):
        make_synthesizer(SynthesisConfig("test_synthesis:Shifted", options={"shfit": 2}))
    with pytest.raises(UserError, match="synthesizer 'oracle' has no option samples; valid: none"):
        make_synthesizer(SynthesisConfig("oracle", options={"samples": 48}))
    with pytest.raises(UserError, match="'nerf' has no option sampels; valid: precision, samples, chunk"):
        make_synthesizer(SynthesisConfig("nerf", options={"sampels": 48}))  # before it looks for a checkpoint
    assert make_synthesizer(SynthesisConfig("test_synthesis:Mirror", options={"anything": 1}))  # undeclared: unchecked


def test_oracle_reproduces_the_recorded_views(small_data):
    oracle = make_synthesizer(SynthesisConfig("oracle"))
    with MultiViewDataset(small_data) as data:
        g = data.group(1)
        out = oracle.synthesize(front_scene(g, 3, with_state=True), data.viewpoints[1:])
        assert out.dtype == torch.uint8 and out.shape == (3, 2, 64, 64, 3)
        np.testing.assert_array_equal(out.numpy(), g["images"][:3, 1:])


def test_eval_table_against_exact_and_trivial_synthesizers(small_data):
    """The oracle is exact (PSNR clamps at 100 dB); Mirror returns the input view, so its scores must be
    the input-view baseline's; a viewpoint where nothing moves is left out of the gain."""
    with MultiViewDataset(small_data) as data:
        images = np.concatenate([data.group(e)["images"][::2] for e in range(len(data))])
        mean = images.mean(0).round().astype(np.uint8)
        exact = nerf_eval.evaluate(make_synthesizer(SynthesisConfig("oracle")), data, mean, stride=2, log=len)
        mirror = nerf_eval.evaluate(make_synthesizer(SynthesisConfig("test_synthesis:Mirror")), data, mean,
                                    stride=2, log=len)
    assert exact["steps"] == mirror["steps"] == len(images) and list(exact["viewpoints"]) == ["a", "b"]
    for name, r in exact["viewpoints"].items():
        assert r["psnr"] == pytest.approx(100.0) and r["ssim"] == pytest.approx(1.0)
        m = mirror["viewpoints"][name]
        assert m["psnr"] == pytest.approx(m["input_psnr"]) and m["ssim"] == pytest.approx(m["input_ssim"])
    assert exact["viewpoints"]["a"]["psnr_moving"] == pytest.approx(100.0)
    assert 0 < exact["viewpoints"]["a"]["moving_fraction"] < 1
    gains = [r["psnr_moving"] - r["mean_psnr_moving"] for r in mirror["viewpoints"].values()]
    assert f"min {min(gains):+.2f} dB, mean {np.mean(gains):+.2f} dB ({sum(g >= 3 for g in gains)}/2 viewpoints" \
        in nerf_eval.table(mirror)
    still = {"viewpoints": {"b": dict(mirror["viewpoints"]["a"], psnr_moving=None, mean_psnr_moving=None)}}
    assert nerf_eval.table(still).splitlines()[-1] == "nothing moves in 1 viewpoint(s), left out of the gain: b"


def test_eval_of_the_first_episodes_only(small_data):
    """``episodes=1`` scores episode 0 alone: Mirror's PSNR there is the front view's against each target's,
    computed by hand; more episodes than the dataset holds, or a stride of 0, is a clear error."""
    with MultiViewDataset(small_data) as data:
        first = torch.from_numpy(data.group(0)["images"][::2]).float() / 255
        mean = np.zeros(data.group(0)["images"].shape[1:], np.uint8)
        mirror = make_synthesizer(SynthesisConfig("test_synthesis:Mirror"))
        one = nerf_eval.evaluate(mirror, data, mean, stride=2, log=len, episodes=1)
        for bad in ({"episodes": 3}, {"episodes": 0}, {"stride": 0}):
            with pytest.raises(UserError, match="cannot evaluate"):
                nerf_eval.evaluate(mirror, data, mean, log=len, **{"stride": 2, **bad})
    assert one["steps"] == len(first) and one["episodes"] == 1
    for j, name in enumerate(("a", "b"), start=1):
        mse = (first[:, 0] - first[:, j]).pow(2).mean()
        assert one["viewpoints"][name]["psnr"] == pytest.approx(float(-10 * torch.log10(mse)), abs=1e-4)


def test_depth_targets_are_the_distances_mujoco_casts(depth_data):
    """The training batch's true distance of each front-view ray equals MuJoCo's own ray cast (mj_ray) from
    the camera along that ray in the recorded state; rays of viewpoints without depth have none."""
    import mujoco

    from viewimag.envs.render import VISUAL_GROUP, StateRenderer, set_state
    from viewimag.run.train_nerf import _sample

    with MultiViewDataset(depth_data) as data:
        assert data.depth_views == [0]
        steps = StepData(data, depth=True)
        ep = data.episode(0)
    for name in ("images", "c2w", "K", "proprio", "depth"):  # the first step only
        setattr(steps, name, getattr(steps, name)[:1])
    cfg = tiny_config(1)
    cfg.batch_states, cfg.target_views, cfg.rays_per_view = 1, 3, 200
    *_, o, d, _rgb, _proprio, dist = _sample(steps, cfg, torch.Generator().manual_seed(0))
    known = ~dist[0].isnan()
    assert known.sum() == 200  # the front view's rays, and only them
    sim = StateRenderer(ep.model_xml, 64, 64)
    set_state(sim.model, sim.data, ep.states[0])
    groups = np.zeros(6, np.uint8)
    groups[VISUAL_GROUP] = 1
    cast = []
    for i in known.nonzero()[:, 0].tolist():
        hit = np.zeros(1, np.int32)
        cast.append(mujoco.mj_ray(sim.model, sim.data, o[0, i].double().numpy(), d[0, i].double().numpy(), groups,
                                  1, -1, hit))
    sim.close()
    err = np.abs(np.array(cast) - dist[0, known].numpy())
    assert np.median(err) < 0.005 and np.mean(err < 0.02) > 0.9, (np.median(err), np.mean(err < 0.02))


def test_training_data_in_memory(small_data):
    """Every step of every episode, its cameras per view, and the per-viewpoint mean image (summed
    episode by episode) equal to the mean over all images computed at once."""
    with MultiViewDataset(small_data) as data:
        steps = StepData(data)
        images = np.concatenate([data.group(e)["images"][()] for e in range(len(data))])
        c2w = data.episode(1).c2w
    np.testing.assert_array_equal(steps.images.numpy(), images)
    np.testing.assert_allclose(steps.c2w[-1].numpy(), c2w, atol=1e-6)
    np.testing.assert_allclose(steps.mean.numpy(), images.astype(np.float64).mean(0), atol=1e-4)


def test_torch_rays_match_numpy_rays():
    c2w = np.eye(4)
    c2w[:3, 3] = [0.3, -0.2, 1.5]
    K = intrinsics(50.0, 8, 8)
    o, d = pixel_rays(c2w, K, 8, 8)
    u, v = torch.meshgrid(torch.arange(8.0) + 0.5, torch.arange(8.0) + 0.5, indexing="xy")
    ot, dt = rays_through(torch.tensor(c2w), torch.tensor(K), u.reshape(-1), v.reshape(-1))
    np.testing.assert_allclose(dt.numpy().reshape(8, 8, 3), d, atol=1e-12)
    np.testing.assert_allclose(ot.numpy().reshape(8, 8, 3), o, atol=1e-12)


def test_ray_box_by_hand():
    o = torch.tensor([[[-2.0, 0.5, 0.5], [-2.0, 3.0, 0.5]]])
    d = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    near, far = ray_box(o, d, ((0, 0, 0), (1, 1, 1)))
    assert near[0, 0] == pytest.approx(2.0) and far[0, 0] == pytest.approx(3.0)
    assert far[0, 1] < near[0, 1]  # the second ray passes beside the box


def test_volume_rendering_integral_by_hand():
    # Constant density σ over a segment of length L: transmittance exp(−σL), colour (1 − exp(−σL))·c.
    t = torch.linspace(0, 2.0, 51)[:-1][None]
    sigma = torch.full_like(t, 0.7)
    rgb = torch.tensor([0.2, 0.5, 0.9]).expand(1, 50, 3)
    color, trans, dist, w = composite(t, sigma, rgb, torch.tensor([2.0]))
    assert float(trans) == pytest.approx(math.exp(-1.4), rel=1e-5)
    np.testing.assert_allclose(color[0].numpy(), (1 - math.exp(-1.4)) * np.array([0.2, 0.5, 0.9]), rtol=1e-5)
    # Σ wᵢtᵢ in closed form: wᵢ = exp(−σ·iδ)·(1 − exp(−σδ)) at tᵢ = iδ.
    i, delta = np.arange(50), 0.04
    weights = np.exp(-0.7 * i * delta) * (1 - math.exp(-0.7 * delta))
    assert float(dist) == pytest.approx(float((weights * i * delta).sum()), rel=1e-5)
    np.testing.assert_allclose(w[0].numpy(), weights, rtol=1e-4)


def test_expected_depth_of_an_opaque_floor_and_an_opaque_box():
    """Rays end where they first enter something opaque: a floor of the room grid (the distance to the
    plane by hand, through an empty workspace box) or, once the box is opaque, the box's entry face."""
    cfg = NerfConfig(latent_dim=16, encoder_depth=4, plane_res=8, plane_channels=4, hidden=16, pixel_channels=0,
                     workspace_samples=64, room_samples=96, room_res=(24, 28, 64))
    model = ViewNeRF(cfg, 64).eval()
    floor = 0.4
    (lo, hi), rz = cfg.room, cfg.room_res[2]
    cell_z = lo[2] + torch.arange(rz) / (rz - 1) * (hi[2] - lo[2])
    c2w = torch.from_numpy(free_c2w((-0.1, -0.2, 1.0), 1.6, 180.0, -40.0)).float()
    o, d = full_image_rays(c2w[None], torch.from_numpy(intrinsics(60.0, 16, 16)).float()[None], 16, 16)
    latent = model.encode(torch.zeros(1, 1, 64, 64, 3), c2w[None, None], torch.eye(3)[None, None])
    with torch.no_grad():
        model.room[0, 0] = torch.where(cell_z <= floor, 10.0, -20.0)[:, None, None]
        for bias, where in ((-30.0, "floor"), (1e4, "box")):
            model.sigma.bias.fill_(bias)
            _, dist = model.render(latent, o, d, depth=True)
            near, far = ray_box(o, d, cfg.workspace)
            hit_box = far > near
            if where == "floor":
                expect = (o[..., 2] - floor) / -d[..., 2]
                room_far = ray_box(o, d, cfg.room)[1]
                down = (d[..., 2] < -0.05) & (expect < room_far - 0.1)  # the floor inside the room
                step = (room_far - far.clamp(min=0)) / cfg.room_samples + (cell_z[1] - cell_z[0])
                assert down.sum() > 100
                err = (dist - expect)[down]
                assert (err.abs() <= step[down]).all() and err.abs().median() < 0.05, err.abs().max()
            else:
                step = (far - near) / cfg.workspace_samples
                assert hit_box.sum() > 50
                torch.testing.assert_close(dist[hit_box], (near + step / 2)[hit_box], atol=1e-3, rtol=0)


def test_pixel_features_read_the_input_view_where_a_point_projects():
    # Channel 0 of the feature map holds each pixel's column, channel 1 its row. A point placed at
    # depth t on the ray through pixel (col, row) (rays_through, the inverse of the projection) must
    # read back (col, row) and its camera depth; a second camera that has the point behind it is ignored.
    model = ViewNeRF(NerfConfig(pixel_channels=2, plane_res=16, room_res=(8, 8, 4)), 64)
    seeing = free_c2w((-0.1, -0.2, 1.0), 1.5, 180.0, -30.0)
    away = free_c2w((-0.1, -0.2, 1.0), 1.5, 180.0, -30.0)
    away[:3, 3] -= 3.0 * away[:3, 2]  # moved 3 m forward: the point is behind this camera
    c2w = torch.tensor(np.stack([seeing, away]), dtype=torch.float32)[None]
    K = torch.tensor(intrinsics(45, 64, 64), dtype=torch.float32).expand(1, 2, 3, 3)
    rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    pixels = torch.stack([cols, rows]).expand(1, 2, 2, 64, 64)
    latent = Latent(torch.zeros(1, 3, 8, 16, 16), pixels, torch.linalg.inv(c2w), K,
                    torch.ones(1, 2, dtype=torch.bool), (64, 64))
    col, row = torch.tensor([[10.0, 50.0, 31.0]]), torch.tensor([[40.0, 5.0, 20.0]])
    o, d = rays_through(c2w[:, 0], K[:, 0], col + 0.5, row + 0.5)
    t = torch.tensor([[1.2, 1.6, 2.0]])
    feats = model.pixel_features(latent, o + d * t[..., None])
    depth = t * (d @ -c2w[0, 0, :3, 2])
    torch.testing.assert_close(feats, torch.stack([col, row, depth - 1.5], -1), atol=1e-3, rtol=0)


def test_the_pixel_encoder_is_full_resolution_and_sees_far_context():
    torch.manual_seed(0)
    enc = PixelEncoder(8).double()
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    with torch.no_grad():
        y = enc(x)
        assert y.shape == (1, 8, 64, 64)
        x[..., 0, 0] += 10.0  # one corner pixel reaches 40 pixels away in x and y, not the far corner
        change = (enc(x) - y).abs().amax(1)[0]
    assert change[40, 40] > 1e-9 and change[63, 63] == 0


def test_absent_input_views_change_nothing():
    # A batch padded with absent views (mask False, random pixels) encodes exactly as the views present.
    torch.manual_seed(0)
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(8, 8, 4), pixel_channels=4), 64).eval()
    images = torch.randint(0, 255, (1, 3, 64, 64, 3), dtype=torch.uint8)
    c2w = torch.tensor(np.stack([free_c2w((0, 0, 1), 1.5, a, -30) for a in (0, 90, 180)]), dtype=torch.float32)[None]
    K = torch.tensor(intrinsics(45, 64, 64), dtype=torch.float32).expand(1, 3, 3, 3)
    padded = model.encode(images, c2w, K, torch.tensor([[True, False, True]]))
    present = model.encode(images[:, [0, 2]], c2w[:, [0, 2]], K[:, [0, 2]])
    torch.testing.assert_close(padded.planes, present.planes)
    x = torch.rand(1, 50, 3) * 0.4 + torch.tensor([-0.2, -0.2, 0.8])
    torch.testing.assert_close(model.pixel_features(padded, x), model.pixel_features(present, x))


def test_occupancy_skipping_changes_nothing_but_speed():
    torch.manual_seed(0)
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(16, 16, 8)), 64).eval()
    latent = model.encode(torch.randint(0, 255, (1, 1, 64, 64, 3), dtype=torch.uint8), torch.eye(4)[None, None],
                          torch.tensor(intrinsics(45, 64, 64), dtype=torch.float32)[None, None])
    o = torch.tensor([[1.2, -0.2, 1.4]]).expand(1, 256, 3)
    d = torch.nn.functional.normalize(torch.randn(1, 256, 3) * 0.2 + torch.tensor([-1.0, 0.0, -0.3]), dim=-1)
    dense = model.render(latent, o, d)
    everywhere = model.occupancy(latent, threshold=-1.0)
    assert everywhere.all()
    torch.testing.assert_close(model.render(latent, o, d, occupancy=everywhere), dense)
    with torch.no_grad():
        model.sigma.bias.fill_(-30.0)  # an empty workspace: nothing is occupied, nothing is lost
    empty = model.occupancy(latent)
    assert not empty.any()
    torch.testing.assert_close(model.render(latent, o, d, occupancy=empty), model.render(latent, o, d))


def _mixed_field():
    """A random NeRF whose workspace density varies a lot within the box, with rays through it."""
    torch.manual_seed(0)
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(16, 16, 8), pixel_channels=4), 64).eval()
    c2w = torch.tensor(free_c2w((0, 0, 1), 1.5, 30, -30), dtype=torch.float32)[None, None]
    latent = model.encode(torch.randint(0, 255, (1, 1, 64, 64, 3), dtype=torch.uint8), c2w,
                          torch.tensor(intrinsics(45, 64, 64), dtype=torch.float32)[None, None])
    latent = latent._replace(planes=latent.planes * 40.0)
    o = torch.tensor([[1.2, -0.2, 1.4]]).expand(1, 256, 3)
    d = torch.nn.functional.normalize(torch.randn(1, 256, 3) * 0.3 + torch.tensor([-1.0, 0.0, -0.3]), dim=-1)
    return model, latent, o, d


@torch.no_grad()
def test_the_occupancy_grid_keeps_the_cells_with_density_above_the_threshold_at_a_corner():
    model, latent, _, _ = _mixed_field()
    res = 6
    lo, hi = np.array(model.cfg.workspace[0]), np.array(model.cfg.workspace[1])
    corners = np.array([[lo + np.array(ijk) / res * (hi - lo) for ijk in np.ndindex(res + 1, res + 1, res + 1)]])
    _, sigma = model.workspace_density(latent, torch.tensor(corners, dtype=torch.float32))
    sigma = sigma.view(res + 1, res + 1, res + 1).numpy()
    threshold = float(np.median(sigma))
    expected = np.zeros((res, res, res), bool)
    for i, j, k in np.ndindex(res, res, res):  # a cell is kept where any of its 8 corners is dense
        expected[i, j, k] = (sigma[i:i + 2, j:j + 2, k:k + 2] > threshold).any()
    assert 0.1 < expected.mean() < 0.95  # both kinds of cell, or the test proves nothing
    exact = model.occupancy(latent, res=res, threshold=threshold, coarse=None)
    np.testing.assert_array_equal(exact[0].numpy(), expected)


@torch.no_grad()
def test_the_coarse_to_fine_grid_evaluates_fewer_corners_and_misses_only_what_rises_between_coarse_ones():
    model, latent, _, _ = _mixed_field()
    res, lo, hi = 16, model.workspace_lo, model.workspace_hi
    evaluated = []

    def blob(centre, width):  # an analytic density: 10 at the centre, a Gaussian of the given width
        def density(lat, x):
            evaluated.append(len(torch.unique(x[0], dim=0)))  # corners, not the rows padding repeats
            return None, 10.0 * torch.exp(-((x - centre) ** 2).sum(-1) / (2 * width ** 2))
        return density

    model.workspace_density = blob(lo + 0.4 * (hi - lo), 0.1)
    exact = model.occupancy(latent, res=res, coarse=None)
    evaluated.clear()
    fine = model.occupancy(latent, res=res)
    del model.workspace_density
    assert 0.01 < exact.float().mean() < 0.5
    torch.testing.assert_close(fine, exact)  # a smooth field: the same cells
    assert sum(evaluated) < 0.3 * (res + 1) ** 3  # ... from under 30% of the corners (25%; 31% at coarse=1/8)
    # A spike at one corner between coarse ones, with nothing above half the threshold at the coarse corners
    # around it, is what the coarse-to-fine grid does not see; the exact grid keeps the 8 cells around that corner.
    spike = lo + torch.tensor([5.0, 7.0, 9.0]) / res * (hi - lo)
    model.workspace_density = blob(spike, 0.01)
    exact, fine = model.occupancy(latent, res=res, coarse=None), model.occupancy(latent, res=res)
    del model.workspace_density
    assert exact.sum() == 8 and exact[0, 4:6, 6:8, 8:10].all() and not fine.any()
    with pytest.raises(ValueError, match="even res"):
        model.occupancy(latent, res=7)


@torch.no_grad()
def test_rendering_through_the_occupancy_grid_is_the_dense_render_with_empty_cells_cleared():
    # The reference renders every sample, with σ set to zero by hand wherever x lies in a skipped cell.
    model, latent, o, d = _mixed_field()
    res = 8
    x = model.workspace_lo + torch.rand(1, 4096, 3) * (model.workspace_hi - model.workspace_lo)
    _, sigma = model.workspace_density(latent, x)
    occ = model.occupancy(latent, res=res, threshold=float(sigma.median()))
    assert 0.1 < occ.float().mean() < 0.9
    field = model.workspace_field

    def occupied(x):
        cell = ((x - model.workspace_lo) / (model.workspace_hi - model.workspace_lo) * res).floor().long()
        cell = cell.clamp(0, res - 1)
        return occ[0][cell[..., 0], cell[..., 1], cell[..., 2]]

    def cleared(lat, x, dirs):
        s, c = field(lat, x, dirs)
        return s * occupied(x), c

    sparse = model.render(latent, o, d, occupancy=occ, depth=True)
    model.workspace_field = cleared
    reference = model.render(latent, o, d, depth=True)
    del model.workspace_field
    torch.testing.assert_close(sparse, reference)
    assert (sparse[0] - model.render(latent, o, d)).abs().max() > 1e-2  # the skipped cells did hold density
    # Both kinds of ray that enter the box: through some occupied cells, and through none (no MLP sample at all).
    room = model.room_segments(o, d)
    t = stratified(room.near, room.far, model.cfg.workspace_samples, jitter=False)
    crossing = occupied(o[..., None, :] + d[..., None, :] * t[..., None]).any(-1) & room.hit
    assert 0 < crossing.sum() < room.hit.sum()


@torch.no_grad()
def test_the_mlp_sees_row_counts_padded_to_the_quantum_and_the_padding_changes_no_pixel(monkeypatch):
    # oneDNN builds a kernel per new row count: the occupied samples are padded to few counts. The reference
    # renders without padding (a quantum of 1).
    from viewimag.synthesis.nerf import field as field_module

    quantum = field_module.ROW_QUANTUM
    model, latent, o, d = _mixed_field()
    rows = []
    model.trunk[0].register_forward_pre_hook(lambda module, args: rows.append(args[0].shape[1]))
    # The field's median density as the threshold: about half the cells kept, so that both the grid's fine
    # corners and the render's occupied samples go through the MLP (at 2.0 this field has no occupied cell).
    box = model.workspace_hi - model.workspace_lo
    threshold = float(model.workspace_density(latent, model.workspace_lo + torch.rand(1, 4096, 3) * box)[1].median())
    rows.clear()
    occ = model.occupancy(latent, res=8, threshold=threshold)
    corner_passes = len(rows)
    colour = model.render(latent, o, d, occupancy=occ)
    assert 0.2 < occ.float().mean() < 0.8 and corner_passes == 2 and len(rows) > corner_passes
    assert all(n % quantum == 0 for n in rows[1:])  # rows[0]: the coarse corners
    monkeypatch.setattr(field_module, "ROW_QUANTUM", 1)
    rows.clear()
    occ_unpadded = model.occupancy(latent, res=8, threshold=threshold)
    torch.testing.assert_close(occ_unpadded, occ, rtol=0, atol=0)
    torch.testing.assert_close(model.render(latent, o, d, occupancy=occ), colour)
    assert any(n % quantum for n in rows[1:])  # unpadded, the counts were not multiples: padding did something


def test_rendering_steps_and_rays_in_passes_changes_nothing():
    # render_views draws one step and `chunk` rays per pass; each step's image is its own dense render.
    torch.manual_seed(0)
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(16, 16, 8), pixel_channels=4), 64).eval()
    with torch.no_grad():
        model.sigma.bias.fill_(3.0)  # a dense field: the occupancy grid keeps every cell the rays cross
    c2w = torch.tensor(free_c2w((0, 0, 1), 1.5, 30, -30), dtype=torch.float32).expand(3, 1, 4, 4)
    latent = model.encode(torch.randint(0, 255, (3, 1, 64, 64, 3), dtype=torch.uint8), c2w,
                          torch.tensor(intrinsics(45, 64, 64), dtype=torch.float32).expand(3, 1, 3, 3))
    latent = latent._replace(planes=latent.planes * torch.tensor([0.0, 30.0, -30.0]).view(3, 1, 1, 1, 1))
    o = torch.tensor([[1.2, -0.2, 1.4]]).expand(1, 100, 3)
    d = torch.nn.functional.normalize(torch.randn(1, 100, 3) * 0.2 + torch.tensor([-1.0, 0.0, -0.3]), dim=-1)
    passes = model.render_views(latent, o, d, model.room_segments(o, d), chunk=30)  # 4 passes, the last short
    with torch.no_grad():
        dense = torch.cat([model.render(latent.select(b), o, d, samples=model.inference_samples) for b in range(3)])
    torch.testing.assert_close(passes, dense)
    assert min((dense[a] - dense[b]).abs().max() for a, b in ((0, 1), (1, 2), (0, 2))) > 1e-3  # far above the tolerance


def test_imagining_with_more_samples_per_ray_comes_closer_to_the_integral():
    # The quadrature of the volume-rendering integral converges as the samples per ray grow: the default
    # inference count (more than the trained one) is closer to a 1,024-sample render than the trained count.
    model, latent, o, d = _mixed_field()
    trained = model.cfg.workspace_samples
    assert model.inference_samples > trained
    with torch.no_grad():
        reference = model.render(latent, o, d, samples=1024)
        error = {n: (model.render(latent, o, d, samples=n) - reference).abs().mean().item()
                 for n in (trained // 4, trained, model.inference_samples)}
    assert error[trained // 4] > error[trained] > error[model.inference_samples] > 0, error


def test_the_room_grid_split_over_cpu_threads_gives_the_single_pass_values_and_gradient(monkeypatch):
    torch.manual_seed(0)
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(16, 16, 8)), 64)
    with torch.no_grad():
        model.room.normal_()
    x = torch.tensor(model.cfg.room[0]) + torch.rand(1, 1001, 3) * (torch.tensor(model.cfg.room[1]) -
                                                                     torch.tensor(model.cfg.room[0]))
    weights = torch.rand(1001, 4)

    def run(threads):
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            model.room.grad = None
            sigma, rgb = model.room_field(x)
            (torch.cat([sigma[0, :, None], rgb[0]], -1) * weights).sum().backward()
        finally:
            torch.set_num_threads(before)
        return sigma.detach(), rgb.detach(), model.room.grad.clone()

    monkeypatch.setattr(nerf.field, "ROOM_SPLIT", 300)  # 1,001 points: three batch entries of 334, the last padded
    for a, b in zip(run(1), run(3), strict=True):
        torch.testing.assert_close(a, b)


def test_the_pre_box_penalty_clears_the_room_in_front_of_the_box_only():
    # A room filled with fog: minimising the penalty alone empties the room between the camera and
    # the workspace box, and leaves the room behind the box (where walls and floor are) as it was.
    model = ViewNeRF(NerfConfig(plane_res=16, room_res=(64, 64, 32)), 64)
    with torch.no_grad():
        model.room[:, 0] = 2.0  # density softplus(2)·10 = 21 per metre everywhere
    c2w = torch.tensor(free_c2w((-0.15, -0.2, 1.0), 1.5, 120.0, -30.0), dtype=torch.float32)[None]
    o, d = full_image_rays(c2w, torch.tensor(intrinsics(45, 16, 16), dtype=torch.float32)[None], 16, 16)
    room = model.room_segments(o, d)
    hit = room.hit[0]
    assert hit.float().mean() > 0.7 and room.pre_box_opacity().item() > 0.9
    _, exit_ = ray_box(o, d, model.cfg.workspace)
    behind = (o + d * (exit_ + 0.5)[..., None])[:, hit]  # half a metre behind the box
    before = model.room_field(behind)[0].detach()
    opt = torch.optim.Adam([model.room], lr=0.5)
    for _ in range(60):
        opt.zero_grad()
        model.room_segments(o, d).pre_box_opacity().backward()
        opt.step()
    assert model.room_segments(o, d).pre_box_opacity().item() < 0.05
    torch.testing.assert_close(model.room_field(behind)[0].detach(), before)


def test_metrics_by_hand():
    a, b = torch.full((1, 16, 16, 3), 0.5), torch.full((1, 16, 16, 3), 0.6)
    assert psnr(a, b) == pytest.approx(20.0, abs=1e-4)
    c1 = 0.01**2
    assert ssim(a, b) == pytest.approx((2 * 0.5 * 0.6 + c1) / (0.25 + 0.36 + c1), rel=1e-4)
    x = torch.rand(2, 32, 32, 3)
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-5)
    assert ssim(x, torch.rand(2, 32, 32, 3)) < 0.2


def test_ssim_matches_scipy_gaussian_filter():
    """SSIM on textured images against the same formula with scipy's 2-D Gaussian filter in float64."""
    from scipy.ndimage import gaussian_filter

    gen = torch.Generator().manual_seed(0)
    x = torch.rand(3, 24, 20, 3, generator=gen)
    y = (x + 0.5 * torch.rand(3, 24, 20, 3, generator=gen)).clamp(0, 1)

    def blur(a):  # per image and channel, σ 1.5 truncated at radius 5 (11 taps), mirrored edges as torch's reflect
        return gaussian_filter(a, sigma=(0, 1.5, 1.5, 0), truncate=5 / 1.5, mode="mirror")

    a, b = x.double().numpy(), y.double().numpy()
    mx, my = blur(a), blur(b)
    vx, vy, cxy = blur(a * a) - mx**2, blur(b * b) - my**2, blur(a * b) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    assert 0.3 < ref.mean() < 0.95  # neither identical nor unrelated images
    assert ssim(x, y) == pytest.approx(float(ref.mean()), abs=1e-5)


def test_nerf_learns_and_checkpoints(small_data, tmp_path):
    out = tmp_path / "run"
    logs = []
    train_nerf(str(small_data), str(out), tiny_config(120), log=logs.append)
    rows = [line for line in logs if "iteration" in line]
    first, last = (float(r.split("loss ")[1].split()[0]) for r in (rows[0], rows[-1]))
    assert last < 0.5 * first, (first, last)
    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 12
    # config.json records the precision that ran: auto resolved for this CPU.
    assert json.loads((out / "config.json").read_text())["precision"] == resolve_precision("auto", torch.device("cpu"))
    assert all(0 <= m["pre_box_opacity"] <= 1 for m in metrics)
    assert any(p.name.startswith("events") for p in (out / "tb").iterdir())
    # A finished run is never overwritten.
    with pytest.raises(UserError, match="holds a finished run"):
        train_nerf(str(small_data), str(out), tiny_config(120))
    synth = make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt")))
    for bad in (1, 2.5, "64"):
        with pytest.raises(UserError, match=r"synthesis.options.samples=.*an integer >= 2"):
            make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt"), {"samples": bad}))
    with pytest.raises(UserError, match=r"synthesis.options.chunk='big': rays of one step .* an integer >= 1"):
        make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt"), {"chunk": "big"}))
    with MultiViewDataset(small_data) as data:
        g = data.group(0)
        scene = front_scene(g, 2)
        imagined = synth.synthesize(scene, data.viewpoints)
        assert imagined.shape == (2, 3, 64, 64, 3)
        true = torch.from_numpy(g["images"][:2]).float() / 255
        assert psnr(imagined.float() / 255, true) > psnr(torch.full_like(true, 0.5), true) + 3
        # bf16 autocast (auto's choice on bf16 hardware; emulated elsewhere) changes the image by rounding
        # only: compositing and the occupancy grid's cell indices stay exact.
        bf16 = make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt"), {"precision": "bf16"}))
        fp32 = make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt"), {"precision": "fp32"}))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # bf16 emulated on CPUs without bf16 units
            in_bf16 = bf16.synthesize(scene, data.viewpoints)
        assert (fp32.synthesize(scene, data.viewpoints).float() - in_bf16.float()).abs().mean() < 2.0
        # The fp16 export is half the size and renders the same image up to the weights' rounding.
        half = export_half(out / "nerf.pt", tmp_path / "half.pt")
        assert half.stat().st_size < 0.55 * (out / "nerf.pt").stat().st_size
        from_half = make_synthesizer(SynthesisConfig("nerf", str(half), {"precision": "fp32"}))
        assert next(from_half.model.parameters()).dtype == torch.float32
        a, b = from_half.synthesize(scene, data.viewpoints).float(), fp32.synthesize(scene, data.viewpoints).float()
        assert (a - b).abs().mean() < 0.1  # a few pixels move, where rounding flips an occupancy-grid cell
        assert abs(psnr(a / 255, true) - psnr(b / 255, true)) < 0.05
        # Rays and room segments are computed once per viewpoint, whatever set it is asked for in.
        fresh, calls = make_synthesizer(SynthesisConfig("nerf", str(out / "nerf.pt"), {"precision": "fp32"})), []
        segments = fresh.model.room_segments
        fresh.model.room_segments = lambda o, d: calls.append(o.shape[0]) or segments(o, d)
        alone = [fresh.synthesize(scene, [vp]) for vp in data.viewpoints[::-1]]
        together = fresh.synthesize(scene, data.viewpoints)
        assert calls == [1] * len(data.viewpoints)
        for i, image in enumerate(alone[::-1]):
            torch.testing.assert_close(image[:, 0], together[:, i], rtol=0, atol=1)
    with pytest.warns(UserWarning, match="outside the range the NeRF was trained on"):
        synth.synthesize(scene, [Viewpoint("far", None, (-0.1, -0.2, 1.0), 3.0, 100.0, 20.0)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        synth.synthesize(scene, FREE[:1])


@pytest.mark.parametrize("proprio", [False, True])
def test_heldout_curve_scores_as_eval_nerf_does(small_data, tmp_path, proprio):
    """The held-out gain logged at the last iteration, on every step of the eval data, equals eval-nerf's on
    the saved model (computed through the synthesizer, 8 steps at a time), also for a model that takes the
    steps' proprioception (both paths give it the same rows)."""
    cfg = tiny_config(20)
    cfg.eval_every, cfg.eval_states, cfg.model.proprio = 10, 10**6, proprio
    logs = []
    train_nerf(str(small_data), str(tmp_path / "run"), cfg, eval_data=str(small_data), log=logs.append)
    curve = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    curve = [r for r in curve if "heldout_gain_mean" in r]
    assert [r["iteration"] for r in curve] == [10, 20]
    synth = make_synthesizer(SynthesisConfig("nerf", str(tmp_path / "run" / "nerf.pt")))
    with MultiViewDataset(small_data) as data:
        ref = nerf_eval.evaluate(synth, data, synth.meta.mean_images, stride=1, log=len)
    gains = [r["psnr_moving"] - r["mean_psnr_moving"] for r in ref["viewpoints"].values()]
    assert curve[-1]["heldout_gain_mean"] == pytest.approx(np.mean(gains), abs=0.02)
    assert curve[-1]["heldout_gain_min"] == pytest.approx(min(gains), abs=0.02)
    assert sum(f"held-out ({ref['steps']} steps)" in line for line in logs) == 2
    assert (tmp_path / "run" / "heldout.png").stat().st_size > 10_000


def test_the_proprio_pose_entries_are_the_recorded_joint_angles_and_fingers(small_data):
    """robot0_proprio-state, read against the simulator state saved beside it: joint angles (raw, cos, sin) and
    finger positions are pose entries; joint velocities are not."""
    with MultiViewDataset(small_data) as data:
        at = {name: sum(n for _, n in data.state_layout[:i]) for i, (name, _) in enumerate(data.state_layout)}
        g = data.group(1)
        p, s = g["proprio"][()], g["states"][()]
    qpos, qvel = s[:, at["qpos"]:at["qpos"] + 9], s[:, at["qvel"]:at["qvel"] + 9]  # arm joints, then fingers
    assert np.abs(qvel).max() > 0.01  # the arm moved: velocities differ from angles
    for got, want in [(p[:, 0:7], qpos[:, :7]), (p[:, 7:14], np.cos(qpos[:, :7])), (p[:, 14:21], np.sin(qpos[:, :7])),
                      (p[:, 46:48], qpos[:, 7:9]), (p[:, 21:28], qvel[:, :7]), (p[:, 48:50], qvel[:, 7:9])]:
        np.testing.assert_allclose(got, want, atol=1e-5)
    assert set(PROPRIO_POSE) == set(range(50)) - set(range(21, 35)) - {48, 49}


def test_a_nerf_with_proprio_standardises_it_uses_it_and_asks_for_it(small_data, tmp_path):
    cfg = tiny_config(10)
    cfg.model.proprio = True
    train_nerf(str(small_data), str(tmp_path / "run"), cfg, log=lambda _: None)
    model, meta = load_model(tmp_path / "run" / "nerf.pt")
    with MultiViewDataset(small_data) as data:
        rows = np.concatenate([data.group(i)["proprio"][()] for i in range(len(data))])[:, list(PROPRIO_POSE)]
        g = data.group(0)
        proprio = torch.from_numpy(g["proprio"][:2])
        scene = front_scene(g, 2)
    assert meta.proprio_dim == 50
    np.testing.assert_allclose(model.encoder.proprio_mean.numpy(), rows.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(model.encoder.proprio_std.numpy(), np.maximum(rows.std(0, ddof=1), 1e-3), rtol=1e-3)
    synth = make_synthesizer(SynthesisConfig("nerf", str(tmp_path / "run" / "nerf.pt"), {"precision": "fp32"}))
    with pytest.raises(UserError, match=r"trained with model.proprio: it needs the steps' proprioception"):
        synth.synthesize(scene, FREE)
    with pytest.raises(UserError, match=r"takes proprioception \(2, 50\) for 2 steps, got \(2, 7\)"):
        synth.synthesize(dataclasses.replace(scene, proprio=proprio[:, :7]), FREE)
    assert synth.synthesize(dataclasses.replace(scene, proprio=proprio), FREE).shape == (2, 2, 64, 64, 3)
    planes = lambda p: model.encode(scene.images, scene.c2w, scene.K, None, p).planes  # noqa: E731
    moved = proprio.clone()
    moved[:, list(PROPRIO_POSE)] += torch.from_numpy(rows.std(0)).float()  # one spread on every pose entry
    with torch.no_grad():
        assert (planes(moved) - planes(proprio)).abs().mean() > 0.01 * planes(proprio).abs().mean()
        still = moved.clone()
        still[:, 21:35] += 10.0  # velocities do not enter
        torch.testing.assert_close(planes(still), planes(moved))


def test_weight_decay_shrinks_the_networks_not_the_room_grid(small_data, tmp_path):
    """One step with decoupled weight decay w differs from one without by exactly −lr·w·(initial weight)."""
    runs = {}
    for wd in (0.0, 0.5):
        cfg = tiny_config(1)
        cfg.weight_decay = wd
        train_nerf(str(small_data), str(tmp_path / f"wd{wd}"), cfg)
        runs[wd] = torch.load(tmp_path / f"wd{wd}" / "checkpoint.pt", weights_only=False)["model"]
    torch.manual_seed(cfg.seed)
    init = ViewNeRF(cfg.model, 64).state_dict()
    for name in ("trunk.0.weight", "encoder.fuse.2.weight", "pixel_cnn.down.0.weight"):
        torch.testing.assert_close(runs[0.5][name] - runs[0.0][name], -cfg.lr * 0.5 * init[name], atol=1e-6, rtol=0)
        assert (init[name] != 0).float().mean() > 0.5
    torch.testing.assert_close(runs[0.5]["room"], runs[0.0]["room"], atol=0, rtol=0)


def test_depth_supervision_puts_the_surfaces_where_the_simulator_has_them(depth_data, tmp_path):
    """With depth_weight, the front view's expected ray distances (rendered from the front view alone) approach
    the recorded ones far more than the photometric loss alone brings them; the error is logged."""
    errors = {}
    for weight in (0.0, 1.0):
        cfg = tiny_config(60)
        cfg.depth_weight = weight
        train_nerf(str(depth_data), str(tmp_path / f"w{weight}"), cfg, log=lambda _: None)
        model, _ = load_model(tmp_path / f"w{weight}" / "nerf.pt")
        with MultiViewDataset(depth_data) as data:
            steps = StepData(data, depth=True)
        c2w, K = steps.c2w[:, 0], steps.K[:, 0]
        o, d = full_image_rays(c2w, K, 64, 64)
        with torch.no_grad():
            latent = model.encode(steps.images[:, :1], steps.c2w[:, :1], steps.K[:, :1])
            _, dist = model.render(latent, o, d, depth=True)
        z = dist * (d * -c2w[:, None, :3, 2]).sum(-1)
        errors[weight] = float((z - steps.depth[:, 0].reshape(len(z), -1).float()).abs().mean())
    rows = [json.loads(line) for line in (tmp_path / "w1.0" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["depth_l1"] < 0.5 * rows[0]["depth_l1"]
    assert "depth_l1" not in json.loads((tmp_path / "w0.0" / "metrics.jsonl").read_text().splitlines()[0])
    assert errors[1.0] < 0.75 * errors[0.0], errors


def test_bad_training_settings_fail_before_any_work(small_data, tmp_path):
    cfg = tiny_config(5)
    cfg.precision = "fp16"
    with pytest.raises(UserError, match="precision=fp16: expected auto, fp32, bf16"):
        train_nerf(str(small_data), str(tmp_path / "run"), cfg)
    cfg = tiny_config(5)
    cfg.device = "tpu"
    with pytest.raises(UserError, match="device=tpu"):
        train_nerf(str(small_data), str(tmp_path / "run"), cfg)
    cfg = tiny_config(5)
    cfg.model.plane_res = 48
    with pytest.raises(UserError, match="plane_res must be a power of two from 8 up, got 48"):
        train_nerf(str(small_data), str(tmp_path / "run"), cfg)
    cfg = tiny_config(5)
    cfg.depth_weight = 0.1
    with pytest.raises(UserError, match="depth_weight=0.1 needs depth images.*collect --depth front"):
        train_nerf(str(small_data), str(tmp_path / "run"), cfg)
    for key, value in (("weight_decay", -0.1), ("depth_weight", -1.0), ("eval_every", -1), ("eval_states", 0)):
        cfg = tiny_config(5)
        setattr(cfg, key, value)
        with pytest.raises(UserError, match=f"{key}={value}"):
            train_nerf(str(small_data), str(tmp_path / "run"), cfg)
    assert not (tmp_path / "run").exists()
    with pytest.raises(UserError, match="precision=fp8"):
        make_synthesizer(SynthesisConfig("nerf", "unused.pt", {"precision": "fp8"}))


def test_interrupted_training_resumes(small_data, tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config(20)
    cfg.checkpoint_every = 10
    train_nerf(str(small_data), str(out), cfg)
    (out / "nerf.pt").unlink()  # as if killed after the last checkpoint
    with pytest.raises(UserError, match="pass --resume"):
        train_nerf(str(small_data), str(out), cfg)
    other = tiny_config(30)
    other.checkpoint_every = 10
    with pytest.raises(UserError, match=r"another config: iterations \(run: 20, now: 30\); resume it with its own"):
        train_nerf(str(small_data), str(out), other, resume=True)
    logs = []
    cfg.device = "cpu"  # the device may change on resume (auto before)
    train_nerf(str(small_data), str(out), cfg, resume=True, log=logs.append)
    assert "resuming at iteration 20" in logs[0]


def test_a_checkpoint_from_before_the_weight_average_resumes(small_data, tmp_path):
    """A checkpoint whose config lacks a setting added since (``ema``) resumes at that setting's default;
    the average, which it does not hold, starts from the weights at resume."""
    out, cfg = tmp_path / "run", tiny_config(10)
    cfg.checkpoint_every = 5
    train_nerf(str(small_data), str(out), cfg)
    (out / "nerf.pt").unlink()
    blob = torch.load(out / "checkpoint.pt", weights_only=False)
    del blob["train_config"]["ema"], blob["average"]
    blob["iteration"] = 5  # rewind, so that the resumed run trains and averages
    torch.save(blob, out / "checkpoint.pt")
    logs = []
    train_nerf(str(small_data), str(out), cfg, resume=True, log=logs.append)
    assert "has no moving average" in logs[0] and "resuming at iteration 5" in logs[1]
    assert load_model(out / "nerf.pt")[0] is not None


def test_weight_average_by_hand():
    average, decay = [torch.zeros(2), torch.ones(3)], 0.9
    for t in range(1, 6):
        update_average(average, [torch.full((2,), float(t)), torch.full((3,), -float(t))], decay)
    # a_T = d^T a_0 + (1 - d) Σ_t d^(T-t) p_t with p_t = t
    by_hand = sum((1 - decay) * decay ** (5 - t) * t for t in range(1, 6))
    assert average[0].tolist() == pytest.approx([by_hand] * 2)
    assert average[1].tolist() == pytest.approx([decay**5 - by_hand] * 3)


def test_weight_average_is_saved_and_survives_a_resume(small_data, tmp_path):
    cfg = tiny_config(20)
    cfg.ema, cfg.log_every, cfg.checkpoint_every = 0.8, 5, 10
    train_nerf(str(small_data), str(tmp_path / "straight"), cfg)
    last = torch.load(tmp_path / "straight" / "nerf_last.pt", weights_only=False)["model"]
    final = torch.load(tmp_path / "straight" / "nerf.pt", weights_only=False)["model"]
    ckpt = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)
    assert all(torch.equal(last[k], ckpt["model"][k]) and torch.equal(final[k], ckpt["average"][k]) for k in last)
    assert max((final[k] - last[k]).abs().max() for k in last) > 1e-3  # the average is not the last weights
    load_model(tmp_path / "straight" / "nerf.pt")

    def killed_at_15(line):
        if "iteration 15/" in line:
            raise KeyboardInterrupt  # the checkpoint of iteration 10 is on disk
    with pytest.raises(KeyboardInterrupt):
        train_nerf(str(small_data), str(tmp_path / "resumed"), cfg, log=killed_at_15)
    with open(tmp_path / "resumed" / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 16, "lo')  # a row torn by the kill
    train_nerf(str(small_data), str(tmp_path / "resumed"), cfg, resume=True)
    resumed = torch.load(tmp_path / "resumed" / "nerf.pt", weights_only=False)["model"]
    assert max((resumed[k] - final[k]).abs().max() for k in final) < 1e-5
    # the rows logged after the checkpoint (iteration 15, the torn one) were dropped and logged again
    rows = {name: read_metrics(tmp_path / name / "metrics.jsonl") for name in ("straight", "resumed")}
    assert [r["iteration"] for r in rows["resumed"]] == [r["iteration"] for r in rows["straight"]] == [5, 10, 15, 20]
    assert [r["loss"] for r in rows["resumed"]] == pytest.approx([r["loss"] for r in rows["straight"]], rel=1e-4)
    cfg.ema = 1.0
    with pytest.raises(UserError, match=r"ema=1.0: the moving average's decay must lie in \[0, 1\)"):
        train_nerf(str(small_data), str(tmp_path / "bad"), cfg)
    assert not (tmp_path / "bad").exists()


def test_bad_checkpoints(small_data, tmp_path):
    with pytest.raises(UserError, match="no such NeRF checkpoint"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="not a readable viewimag NeRF checkpoint"):
        load_model(tmp_path / "junk.pt")
    out = tmp_path / "run"
    train_nerf(str(small_data), str(out), tiny_config(1))
    blob = torch.load(out / "nerf.pt", weights_only=False)
    blob["meta"]["config"]["hidden"] = 48
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(UserError, match=r"weights do not fit this architecture \(size mismatch for .*retrained"):
        load_model(tmp_path / "other.pt")


def test_eval_nerf_records_its_sample_count_and_provenance(small_data, tmp_path):
    from viewimag import cli

    out = tmp_path / "run"
    train_nerf(str(small_data), str(out), tiny_config(1))
    for samples, expected in ((None, load_model(out / "nerf.pt")[0].inference_samples), (5, 5)):
        flags = [] if samples is None else ["--samples", str(samples)]
        cli.main(["eval-nerf", "--checkpoint", str(out / "nerf.pt"), "--data", str(small_data),
                  "--out", str(tmp_path / "eval.json"), *flags])
        saved = json.loads((tmp_path / "eval.json").read_text())
        assert saved["samples"] == expected
        assert saved["provenance"]["argv"] and saved["provenance"]["commit"]
    started = [json.loads(line) for line in (out / "provenance.jsonl").read_text().splitlines()]
    assert [s["iteration"] for s in started] == [0]


@pytest.mark.filterwarnings("ignore:viewpoint 'b' lies outside the range")
def test_eval_nerf_scores_a_viewpoint_the_nerf_did_not_train_on_against_the_held_out_mean(small_data, tmp_path,
                                                                                           capsys):
    """A NeRF whose training views lack 'b' (its checkpoint's meta cut to front and a): eval-nerf still scores b,
    with the mean of b's held-out images (computed here by hand) as its baseline, marked in the table; a and
    front keep the training means. A named camera the NeRF never saw is a clear error."""
    from viewimag import cli

    out = tmp_path / "run"
    train_nerf(str(small_data), str(out), tiny_config(1))
    blob = torch.load(out / "nerf.pt", weights_only=False)
    meta = blob["meta"]
    trained_means = np.asarray(meta["mean_images"])
    for key in ("viewpoints", "c2w", "K", "mean_images"):
        meta[key] = meta[key][:2]
    torch.save(blob, tmp_path / "two.pt")
    with MultiViewDataset(small_data) as data:
        means, held_out = nerf_eval.baseline_means(load_model(tmp_path / "two.pt")[1], data)
        b = np.concatenate([data.group(e)["images"][:, 2] for e in range(len(data))]).astype(np.float64)
    assert held_out == ["b"]
    np.testing.assert_array_equal(means[:2], trained_means[:2])
    np.testing.assert_array_equal(means[2], b.mean(0).round().astype(np.uint8))
    cli.main(["eval-nerf", "--checkpoint", str(tmp_path / "two.pt"), "--data", str(small_data),
              "--out", str(tmp_path / "eval.json"), "--stride", "2"])
    saved = json.loads((tmp_path / "eval.json").read_text())["viewpoints"]
    assert saved["a"]["mean_from"] == "training" and saved["b"]["mean_from"] == "held-out"
    printed = capsys.readouterr().out
    assert "\nb*  " in printed and "\na   " in printed and "* not a training viewpoint of the NeRF (1)" in printed
    meta["viewpoints"][0] = dict(meta["viewpoints"][0], name="side", camera="side")  # front: a camera it never saw
    torch.save(blob, tmp_path / "side.pt")
    with pytest.raises(SystemExit):
        cli.main(["eval-nerf", "--checkpoint", str(tmp_path / "side.pt"), "--data", str(small_data),
                  "--out", str(tmp_path / "eval.json")])
    assert "named cameras front were not among them" in capsys.readouterr().err


def test_nerf_figure_takes_viewpoints_in_any_order_and_names_a_bad_one(small_data, tmp_path, monkeypatch, capsys):
    from viewimag import cli
    from viewimag.analysis import nerf_figure

    out = tmp_path / "run"
    train_nerf(str(small_data), str(out), tiny_config(1))
    shown = []
    monkeypatch.setattr(nerf_figure, "true_vs_imagined_figure",
                        lambda rows, names, path, title: shown.append((rows, names)))
    cli.main(["nerf-figure", "--checkpoint", str(out / "nerf.pt"), "--data", str(small_data),
              "--out", str(tmp_path / "f.png"), "--views", "b,a"])
    (rows, names), = shown
    assert names == ["b", "a"] and len(rows) == 2
    with MultiViewDataset(small_data) as data:
        for e, (_, true, imagined) in enumerate(rows):
            g = data.group(e)
            np.testing.assert_array_equal(true, g["images"][g["images"].shape[0] // 2][[2, 1]])
            assert imagined.shape == true.shape
    for flag, value in [("--views", "b,top"), ("--real-view", "top")]:
        with pytest.raises(SystemExit):
            cli.main(["nerf-figure", "--checkpoint", str(out / "nerf.pt"), "--data", str(small_data),
                      "--out", str(tmp_path / "f.png"), flag, value])
        assert f"{flag}: {small_data} has no viewpoint ['top']; valid: front, a, b" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --samples reaches the synthesizer
        cli.main(["nerf-figure", "--checkpoint", str(out / "nerf.pt"), "--data", str(small_data),
                  "--out", str(tmp_path / "f.png"), "--samples", "1"])
    assert "synthesis.options.samples=1: workspace samples per ray" in capsys.readouterr().err
    if not torch.cuda.is_available():  # --device reaches the synthesizer
        with pytest.raises(SystemExit):
            cli.main(["nerf-figure", "--checkpoint", str(out / "nerf.pt"), "--data", str(small_data),
                      "--out", str(tmp_path / "f.png"), "--device", "cuda"])
        assert "--device=cuda: CUDA is not available on this machine" in capsys.readouterr().err


def test_occupancy_cell_indices_are_exact_under_bf16_autocast():
    g = torch.Generator().manual_seed(0)
    res = 32
    cell = torch.rand(4096, 3, generator=g) * (res + 2) - 1  # inside the grid and a little outside
    c = np.clip(np.floor(cell.numpy()), 0, res - 1).astype(np.int64)
    expected = c[:, 0] * res * res + c[:, 1] * res + c[:, 2]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = nerf.cell_index(cell, res)
    np.testing.assert_array_equal(got.numpy(), expected)
    assert got.max() <= res**3 - 1


def test_resume_loads_the_checkpoint_to_the_cpu_whatever_the_training_device(small_data, tmp_path, monkeypatch):
    """The saved RNG states must reach set_rng_state as CPU tensors: a checkpoint mapped to the training
    device (CUDA) made torch.set_rng_state raise on resume."""
    from viewimag.run import train_nerf as tn

    out, cfg = tmp_path / "run", tiny_config(20)
    cfg.checkpoint_every = 10
    train_nerf(str(small_data), str(out), cfg)
    (out / "nerf.pt").unlink()
    maps, load = [], torch.load
    monkeypatch.setattr(tn.torch, "load", lambda *a, **k: maps.append(k.get("map_location")) or load(*a, **k))
    train_nerf(str(small_data), str(out), cfg, resume=True)
    assert maps[0] == "cpu"  # not the training device (torch.device("cpu") here, "cuda" on a GPU)
