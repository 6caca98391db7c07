"""The benchmarks (viewimag bench ...): their options, their sums and projections by hand, and where they run."""

import pytest

from tests.helpers import viewimag
from viewimag import device as dev


def test_each_benchmark_takes_its_own_options():
    expert = viewimag("bench", "expert", "--help")
    assert expert.returncode == 0 and "--noise" in expert.stdout and "--paper-updates" not in expert.stdout
    agent = viewimag("bench", "agent", "--help")
    assert "--paper-updates" in agent.stdout and "--noise" not in agent.stdout
    r = viewimag("bench", "agent", "--noise", "0.1")
    assert r.returncode == 2 and "unrecognized arguments: --noise" in r.stderr
    r = viewimag("bench", "nerf")
    assert r.returncode == 2 and "--checkpoint" in r.stderr
    r = viewimag("bench", "expert", "--task", "Door", "actions=yaw")  # environment overrides are checked
    assert r.returncode == 2 and "env.actions=yaw: valid: all, position_yaw" in r.stderr, r.stderr


@pytest.mark.parametrize("flags, units", [({"avx2"}, "AVX2"),
                                          ({"avx512f", "avx512_bf16", "avx2"}, "AVX512-BF16, AVX-512, AVX2"),
                                          ({"amx_bf16", "avx512f", "avx512_bf16"}, "AMX-BF16, AVX512-BF16, AVX-512"),
                                          (set(), "no AVX2")])
def test_benchmark_tables_name_the_units_that_decide_bf16(monkeypatch, flags, units):
    monkeypatch.setattr(dev, "_cpu_flags", lambda: frozenset(flags))
    assert dev.cpu_name().endswith(f" ({units})")


def test_paper_grid_budget_from_an_update_rate():
    from viewimag.benchmarks.agent import paper_grid_budget

    # 1M env steps, 100 updates per 1,000 steps; 6 presets x 3 seeds; 6 s/update, 50 env steps/s
    b = paper_grid_budget(6.0, 50.0)
    assert (b["updates"], b["runs"]) == (100_000, 18)
    assert b["update_h"] == pytest.approx(100_000 * 6.0 / 3600)
    assert b["acting_h"] == pytest.approx(1e6 / 50 / 3600)
    assert b["grid_days"] == pytest.approx(18 * (100_000 * 6.0 + 1e6 / 50) / 86400)


def test_cpu_run_projection_from_an_update_rate():
    from viewimag.benchmarks.agent import cpu_run_projection

    # 30,000 steps, 10,000 of them prefill: 1,000 warm-up + 100 first + 20 x 100 updates; 7 tests of 8
    # episodes of 200 control steps on top of the 30,000 acting steps
    p = cpu_run_projection(1.0, 40.0)
    assert (p["steps"], p["updates"]) == (30_000, 3_100)
    assert p["update_min"] == pytest.approx(3_100 / 60)
    assert p["acting_min"] == pytest.approx((30_000 + 7 * 8 * 200) / 40 / 60)


def test_update_flops_of_a_second_view_and_of_the_cheaper_update_by_hand(monkeypatch):
    """A second view adds its encoder, its decoder and the wider posterior input to the world model's work, and
    nothing to behaviour learning's; the extra FLOPs, by hand: 2 per multiply-add, forward, and backward for the
    weights and for every input that needs a gradient (not the images)."""
    from viewimag.benchmarks import agent as bench
    from viewimag.config import apply_overrides

    d, deter, stoch, hidden, B, T = 4, 16, 4, 16, 2, 4
    small = [f"agent.model.cnn_depth={d}", f"agent.model.deter={deter}", f"agent.model.stoch={stoch}",
             f"agent.model.hidden={hidden}", "agent.model.reward_units=16", "agent.behavior.units=16",
             f"batch_size={B}", f"batch_length={T}"]
    preset = bench.preset
    monkeypatch.setattr(bench, "preset", lambda name: apply_overrides(preset(name), small))
    one, two = (bench.update_flops("lift-single-front-cpu", views, overrides=bench.DREAMER_UPDATE) for views in (1, 2))
    N, view = B * T, 32 * d  # images per view; a view's embedding
    encoder = [(3, d, 31), (d, 2 * d, 14), (2 * d, 4 * d, 6), (4 * d, 8 * d, 2)]  # (in, out, output side), 4x4 kernels
    enc = sum(2 * N * co * side**2 * ci * 16 * (2 if i == 0 else 3) for i, (ci, co, side) in enumerate(encoder))
    deconv = [(4 * d, 2 * d, 5, 5), (2 * d, d, 6, 13), (d, 3, 6, 30)]  # (in, out, kernel, input side), stride 2
    dec = sum(3 * 2 * N * ci * side**2 * co * k**2 for ci, co, k, side in deconv)
    linear = (2 * 2 * N * 12 * view  # the pose's projection (no gradient to the poses)
              + 3 * 2 * N * view * hidden  # the posterior's first layer sees one more embedding
              + 3 * 2 * N * (stoch + deter + 12) * view  # the decoder's input layer
              + 3 * 2 * N * view * 4 * d * 25)  # its first transposed convolution, a matmul on a 1x1 input
    assert two["behavior"] == one["behavior"] > 0
    assert two["model"] - one["model"] == enc + dec + linear
    assert one["total"] == one["model"] + one["behavior"]
    # The preset's update (every fourth step reconstructed and imagined from): a quarter of the decoder's work on
    # the N images and of behaviour learning's, which is linear in its starts; nothing else changes.
    cheap = bench.update_flops("lift-single-front-cpu", 1)
    decoder = dec + 3 * 2 * N * (stoch + deter + 12) * view + 3 * 2 * N * view * 4 * d * 25
    assert bench.DREAMER_UPDATE == ("agent.behavior.start_stride=1", "agent.model.decode_stride=1")
    assert one["model"] - cheap["model"] == decoder * 3 // 4
    assert 4 * cheap["behavior"] == one["behavior"]


def test_bench_vi_moves_its_batch_to_the_agents_device(monkeypatch):
    from viewimag.agent.dreamer import Dreamer
    from viewimag.benchmarks import vi
    from viewimag.config import apply_overrides

    moved, to_device, preset = [], Dreamer.to_device, vi.preset
    monkeypatch.setattr(Dreamer, "to_device", lambda self, b: moved.append(sorted(b)) or to_device(self, b))
    monkeypatch.setattr(vi, "preset", lambda name: apply_overrides(preset(name), ["agent.compile=false"]))
    vi.update_times("Lift", 3, 1)
    assert ["action", "c2w", "images", "reward"] in moved


def test_bench_vi_splits_an_episode_into_parts_that_add_up_to_at_most_its_time():
    """The imagined view's seconds leave out the pool's own imagine call: counted twice, the parts of an
    episode whose pool dominates would add up to more than the episode took."""
    import time

    from viewimag.benchmarks import vi
    from viewimag.synthesis.base import SynthesisConfig

    t0 = time.perf_counter()
    costs = vi.episode_costs("lift-vi-learn-22-cpu", SynthesisConfig("oracle"))
    wall = time.perf_counter() - t0
    assert set(costs) == {"env", "acting", "imagined view", "pool"} and min(costs.values()) > 0
    env_steps = 200  # Lift -cpu: a 200-control-step episode
    assert sum(costs.values()) * env_steps <= wall


def test_bench_vi_times_the_oracle_arm_with_the_settings_it_is_given(monkeypatch):
    """``viewimag bench vi key=value`` times the vi arm with those settings: they reach the agent it builds."""
    from viewimag.benchmarks import vi

    built, build_agent = [], vi.build_agent
    monkeypatch.setattr(vi, "build_agent", lambda cfg, env: built.append(cfg) or build_agent(cfg, env))
    vi.update_times("Lift", 3, 1, ("agent.compile=false", "agent.model.pose_film=decoder"))
    assert built[-1].agent.model.pose_film == "decoder"
    vi.check_overrides("Lift", ("agent.model.pose_film=decoder",))  # a valid setting passes the check
    r = viewimag("bench", "vi", "--updates", "1", "agent.model.pose_film=sideways")
    assert r.returncode == 2 and "pose_film=sideways: valid: none, encoder, decoder, both" in r.stderr, r.stderr
