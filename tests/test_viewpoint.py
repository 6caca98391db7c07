"""The viewpoint policy and value learning: targets against brute force, a planted critic, uniform
vi-random, and imagined views reaching the actor and the replay buffer unchanged."""

import numpy as np
import pytest
import torch

from tests.helpers import small_agent
from viewimag.agent.networks import pose_features
from viewimag.agent.rssm import State
from viewimag.agent.viewpoint import (
    ViewpointConfig,
    ViewpointPolicy,
    candidate_values,
    policy_input,
    value_learning_step,
    value_target,
)
from viewimag.envs.tasks import resolve_views
from viewimag.run.episode import run_episode
from viewimag.run.imagine import Imaginer
from viewimag.synthesis.base import SynthesisConfig, Synthesizer, register


def test_value_target_is_the_brute_force_argmax_of_the_critic():
    agent = small_agent()
    S, N = 6, 5
    g = torch.Generator().manual_seed(1)
    prev = agent.wm.rssm.initial(S, "cpu").map(lambda x: x + torch.randn(x.shape, generator=g))
    with torch.no_grad():
        prior = agent.wm.rssm.img_step(prev, torch.rand(S, 7, generator=g) * 2 - 1)
        real = torch.randint(0, 256, (S, 64, 64, 3), dtype=torch.uint8, generator=g)
        cands = torch.randint(0, 256, (S, N, 64, 64, 3), dtype=torch.uint8, generator=g)
        real_c2w, cand_c2w = torch.eye(4).expand(S, 4, 4), torch.randn(N, 4, 4, generator=g)
        enc = agent.wm.encoder
        values = candidate_values(agent, prior, enc.embed_views(real, pose_features(real_c2w)),
                                  enc.embed_views(cands, pose_features(cand_c2w)[None].expand(S, N, -1)))
        brute = torch.zeros(S, N)
        for i in range(N):  # the full two-view encoder on (o_t, õ_t(v_i)), one candidate at a time
            images = torch.stack([real, cands[:, i]], 1)
            c2w = torch.stack([real_c2w, cand_c2w[i].expand(S, 4, 4)], 1)
            post = agent.wm.rssm.posterior(prior, agent.wm.embed(images, c2w))
            brute[:, i] = agent.ac.state_value(torch.cat([post.mean, post.deter], -1))
    assert torch.allclose(values, brute, atol=1e-5)
    assert torch.equal(values.argmax(-1), brute.argmax(-1))


def test_policy_learns_the_viewpoint_a_planted_critic_prefers():
    torch.manual_seed(0)
    N, D = 6, 12
    W = torch.randn(D, N)

    def planted(s):  # the preferred viewpoint depends on the state
        return s @ W

    policy = ViewpointPolicy(D, N, ViewpointConfig(units=64, lr=3e-3))
    losses = []
    for _ in range(600):
        s = torch.randn(64, D)
        losses.append(value_learning_step(policy, s, planted(s))["viewpoint/value_loss"])
    held_out = torch.randn(2000, D)
    accuracy = (policy(held_out).argmax(-1) == planted(held_out).argmax(-1)).float().mean().item()
    assert accuracy > 0.95, accuracy
    assert np.mean(losses[-50:]) < 0.2 * np.mean(losses[:10])


def test_soft_target_is_the_softmax_of_standardised_values_and_pi_learns_it():
    values = torch.tensor([[1.0, 3.0, 2.0, 6.0]])
    z = (values - 3.0) / torch.tensor([1.0, 3.0, 2.0, 6.0]).std()  # mean 3, sample std over the candidates
    assert torch.allclose(value_target(values, 0.5), (z / 0.5).softmax(-1))
    assert torch.allclose(value_target(10 * values + 7, 0.5), value_target(values, 0.5))  # scale-free
    assert torch.equal(value_target(values), torch.tensor([[0.0, 0.0, 0.0, 1.0]]))  # the paper's one-hot argmax
    torch.manual_seed(0)
    policy = ViewpointPolicy(3, 4, ViewpointConfig(units=32, lr=3e-3))
    s = torch.ones(16, 3)
    for _ in range(400):  # cross-entropy toward a soft target is least at the target itself
        value_learning_step(policy, s, values.expand(16, 4), temperature=0.5)
    assert torch.allclose(policy(s[:1]).softmax(-1), value_target(values, 0.5), atol=0.02)


def test_explore_mixes_a_uniform_choice_into_pi_while_collecting(lift_env):
    agent, imaginer = _imaginer(lift_env, "learn", "3")
    last = agent.viewpoint.net[-1]
    with torch.no_grad():  # π puts all its mass on candidate 2
        last.weight.zero_()
        last.bias.copy_(torch.tensor([-30.0, -30.0, 30.0]))
    real, c2w, rng = np.zeros((64, 64, 3), np.uint8), np.eye(4, dtype=np.float32), np.random.default_rng(0)
    prior = agent.prior(agent.initial())
    imaginer.cfg.explore = 0.3
    draws = np.array([imaginer.choose(prior, real, c2w, True, rng)[0] for _ in range(3000)])
    # P(v) = 0.7 * pi(v) + 0.3 / 3: 0.8 for candidate 2, 0.1 for each other
    assert np.bincount(draws, minlength=3) / 3000 == pytest.approx([0.1, 0.1, 0.8], abs=0.025)
    assert imaginer.choose(prior, real, c2w, False, rng)[0] == 2  # a greedy (test) choice is π's own


def test_policy_input_is_the_state_before_the_imagined_view():
    prior = State(torch.randn(3, 4), torch.ones(3, 4), torch.randn(3, 4, requires_grad=True), torch.randn(3, 16))
    real = torch.randn(3, 8, requires_grad=True)
    s = policy_input(prior, real)
    assert torch.equal(s, torch.cat([prior.stoch, prior.deter, real], -1)) and not s.requires_grad


@register("test-colour")
class ColourSynthesizer(Synthesizer):
    """Imagines a flat image whose colour encodes the target viewpoint and the real view's mean."""

    def synthesize(self, scene, targets):
        B, N = scene.images.shape[0], len(targets)
        out = torch.zeros(B, N, *scene.images.shape[2:], dtype=torch.uint8)
        for j, vp in enumerate(targets):
            out[:, j, ..., 0] = 10 * int(vp.name[-2:]) + 5
            out[:, j, ..., 1] = scene.images[:, 0].float().mean((1, 2, 3)).to(torch.uint8)[:, None, None]
        return out


def _imaginer(env, mode, n="22"):
    agent = small_agent(mode, len(resolve_views(n, "Lift")))
    return agent, Imaginer(env, agent, resolve_views(n, "Lift"), SynthesisConfig("test-colour"))


def test_vi_random_chooses_uniformly(lift_env):
    from scipy.stats import chisquare

    agent, imaginer = _imaginer(lift_env, "random")
    rng = np.random.default_rng(0)
    real, c2w = np.zeros((64, 64, 3), np.uint8), np.eye(4, dtype=np.float32)
    draws = [imaginer.choose(agent.prior(agent.initial()), real, c2w, True, rng)[0] for _ in range(4400)]
    counts = np.bincount(draws, minlength=22)
    assert chisquare(counts).pvalue > 0.01, counts
    assert counts.min() > 0


def test_imagined_views_reach_the_actor_and_the_replay_unchanged(lift_env, monkeypatch):
    agent, imaginer = _imaginer(lift_env, "learn", "3")
    seen = []
    act = agent.act

    def spy(images, c2w, carry, explore, prior=None, proprio=None):
        seen.append((images.clone(), c2w.clone()))
        return act(images, c2w, carry, explore, prior, proprio)

    monkeypatch.setattr(agent, "act", spy)
    lift_env.config.horizon, horizon = 20, lift_env.config.horizon
    try:
        episode = run_episode(lift_env, agent, 0, "explore", np.random.default_rng(0), imaginer, pool=True)
    finally:
        lift_env.config.horizon = horizon
    T = len(episode["reward"])
    assert episode["images"].shape == (T, 2, 64, 64, 3) and episode["viewpoint"].shape == (T,)
    v = episode["viewpoint"]
    # the imagined slot is exactly what the synthesizer made for the recorded viewpoint
    assert (episode["images"][:, 1, ..., 0] == (10 * v + 5)[:, None, None]).all()
    means = episode["images"][:, 0].reshape(T, -1).mean(1).astype(np.uint8)
    assert (episode["images"][:, 1, ..., 1] == means[:, None, None]).all()
    assert np.allclose(episode["c2w"][:, 1], imaginer.c2w[v].numpy())
    # and the actor saw the same observations, step by step
    assert len(seen) == T - 1
    for t, (images, c2w) in enumerate(seen):
        assert torch.equal(images[0], torch.from_numpy(episode["images"][t]))
        assert torch.equal(c2w[0], torch.from_numpy(episode["c2w"][t]))
    # the pool imagines every candidate at every pool_stride-th step
    assert list(episode["pool_t"]) == list(range(1, T, imaginer.cfg.pool_stride))
    assert (episode["pool_images"][:, :, 0, 0, 0] == np.array([5, 15, 25])).all()


def test_value_learning_uses_pool_states_inside_the_batch(lift_env):
    agent, imaginer = _imaginer(lift_env, "learn", "3")
    episodes = [{"reward": np.zeros(30), "pool_t": np.array([1, 11, 21]),
                 "pool_images": np.arange(3)[:, None, None, None, None] * np.ones((3, 3, 64, 64, 3), np.uint8)}]
    sample = {"_episode": np.array([0, 0]), "_start": np.array([0, 10])}
    pool = imaginer.pool_of_batch(sample, episodes, length=10)
    # sequence 0 covers steps 0..9 (pool step 1 at position 1); sequence 1 covers 10..19 (11 at 1)
    assert pool["b"].tolist() == [0, 1] and pool["t"].tolist() == [1, 1]
    assert pool["images"][:, 0, 0, 0, 0].tolist() == [0, 1]


def test_a_nerf_for_another_task_or_candidate_set_is_refused(tmp_path, lift_env):
    from viewimag.errors import UserError

    agent = small_agent("learn", 3)
    with pytest.raises(UserError, match="no such NeRF checkpoint"):
        Imaginer(lift_env, agent, resolve_views("3", "Lift"), SynthesisConfig("nerf", str(tmp_path / "x.pt")))


def test_candidate_values_stay_fp32_under_bf16_autocast():
    agent = small_agent()
    S, N = 4, 22
    g = torch.Generator().manual_seed(2)
    prior = agent.wm.rssm.initial(S, "cpu").map(lambda x: x + torch.randn(x.shape, generator=g))
    real = torch.randn(S, agent.wm.encoder.view_dim, generator=g)
    cand = real[:, None] + 1e-3 * torch.randn(S, N, agent.wm.encoder.view_dim, generator=g)  # nearly alike
    with torch.no_grad():
        fp32 = candidate_values(agent, prior, real, cand)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = candidate_values(agent, prior, real, cand)
    assert mixed.dtype == torch.float32 and torch.equal(mixed, fp32)
    rounded = mixed.to(torch.bfloat16).float()  # what a bf16 critic head would have returned
    assert len(set(mixed[0].tolist())) > len(set(rounded[0].tolist()))  # rounding would have made ties


def test_value_diagnostics_by_hand():
    from viewimag.agent.viewpoint import value_diagnostics

    values = torch.tensor([[1.0, 3.0, 2.0], [0.0, 0.0, 5.0], [4.0, 1.0, 1.5]])
    ema = values + torch.tensor([[0.5, -0.5, 0.0], [0.0, 0.0, 0.0], [0.0, 3.5, 0.0]])  # row 2's argmax moves
    logits = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])  # agrees on rows 0 and 2
    visible = torch.tensor([[False, True, False], [True, True, True], [False, False, True]])
    d = {k: float(v) for k, v in value_diagnostics(values, ema, logits, visible).items()}
    assert d["viewpoint/value_spread"] == pytest.approx(np.mean([np.std(r, ddof=1) for r in values.numpy()]))
    assert d["viewpoint/value_gap"] == pytest.approx((1.0 + 5.0 + 2.5) / 3)
    assert d["viewpoint/argmax_entropy"] == pytest.approx(np.log(3))  # argmax 1, 2, 0: each candidate once
    assert d["viewpoint/ema_gap"] == pytest.approx((0.5 + 0.5 + 3.5) / 9)
    # centred per state: row 0's shifts sum to 0 (unchanged), row 2's 3.5 on one candidate is 3.5·(2/3, 1/3, 1/3)
    assert d["viewpoint/ema_gap_centred"] == pytest.approx((0.5 + 0.5 + 3.5 * (2 / 3 + 1 / 3 + 1 / 3)) / 9)
    assert d["viewpoint/ema_agreement"] == pytest.approx(2 / 3)
    assert d["viewpoint/agreement"] == pytest.approx(2 / 3)
    assert d["viewpoint/argmax_sees"] == pytest.approx(2 / 3)  # rows 0 and 1 choose a candidate that sees it
    assert d["viewpoint/uniform_sees"] == pytest.approx(5 / 9)
    assert d["viewpoint/policy_sees"] == pytest.approx(2 / 3)  # π's top picks 1, 0, 0: rows 0 and 1 see it
    assert "viewpoint/target_sees" not in d  # π's target is the values' argmax (argmax_sees)
    kl = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 1.0]])  # picks 0, 0, 0: row 1 alone sees it
    with_target = value_diagnostics(values, ema, logits, visible, target=kl)
    assert float(with_target["viewpoint/target_sees"]) == pytest.approx(1 / 3)
    assert float(with_target["viewpoint/argmax_sees"]) == pytest.approx(2 / 3)  # still the values' argmax
    # row 1 sees it from every candidate: left out; rows 0 and 2 by np.corrcoef
    ref = np.mean([np.corrcoef(values[r].numpy(), visible[r].float().numpy())[0, 1] for r in (0, 2)])
    assert d["viewpoint/value_vis_corr"] == pytest.approx(ref, rel=1e-5)
    assert "viewpoint/argmax_sees" not in value_diagnostics(values, ema, logits)


def test_a_target_in_return_units_keeps_a_small_tie_a_tie():
    values = torch.tensor([[1.00, 1.01, 0.99], [0.0, 10.0, 0.0]])
    per_state = value_target(values, 1.0)
    absolute = value_target(values, 1.0, scale=torch.tensor(10.0))
    assert per_state[0].max() > 0.6  # standardised per state, a 1% difference becomes a clear preference
    assert absolute[0].max() - absolute[0].min() < 0.01  # in units of the return scale it stays a tie
    ref = torch.softmax((values[1] - values[1].mean()) / 10.0, -1)
    torch.testing.assert_close(absolute[1], ref)


def test_the_kl_score_is_the_information_each_candidate_adds_to_the_prior():
    from viewimag.agent.viewpoint import candidate_scores, target_scores

    agent = small_agent()
    S, N = 4, 5
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        prior = agent.wm.rssm.img_step(agent.wm.rssm.initial(S, "cpu"), torch.rand(S, 7, generator=g))
        enc = agent.wm.encoder
        real = enc.embed_views(torch.randint(0, 256, (S, 64, 64, 3), dtype=torch.uint8, generator=g),
                               pose_features(torch.eye(4).expand(S, 4, 4)))
        cands = enc.embed_views(torch.randint(0, 256, (S, N, 64, 64, 3), dtype=torch.uint8, generator=g),
                                pose_features(torch.randn(N, 4, 4, generator=g))[None].expand(S, N, -1))
        scores = candidate_scores(agent, prior, real, cands)
        for i in range(N):
            post = agent.wm.rssm.posterior(prior, torch.cat([real, cands[:, i]], -1))
            ref = torch.distributions.kl_divergence(torch.distributions.Normal(post.mean, post.std),
                                                    torch.distributions.Normal(prior.mean, prior.std)).sum(-1)
            torch.testing.assert_close(scores["kl"][:, i], ref)
        # the prior's own value: the critic's head on the prior's mean state, as on each posterior's
        prior_feat = torch.cat([prior.mean, prior.deter], -1)
        torch.testing.assert_close(scores["prior_value"], agent.ac.state_value(prior_feat))
    cfg = ViewpointConfig(mode="learn", score="kl")
    assert target_scores(scores, cfg) is scores["kl"]
    assert target_scores(scores, ViewpointConfig(mode="learn", critic="ema")) is scores["ema"]
    for key, bad in (("score", "entropy"), ("critic", "slow"), ("target_units", "nats")):
        with pytest.raises(Exception, match=f"agent.viewpoint.{key}={bad}"):
            ViewpointConfig(mode="learn", **{key: bad}).validate()


def test_with_the_proprioception_a_candidate_s_posterior_is_the_world_model_s_on_view_candidate_and_proprio():
    """agent.proprio=true in a vi arm: the candidates' posteriors are the world model's own on the step's embedding
    (real view, candidate, proprioception, in WorldModel.embed's order), and π takes the proprioception too."""
    from viewimag.agent.viewpoint import candidate_scores, policy_input

    agent = small_agent(proprio_dim=9)
    wm, S, N = agent.wm, 3, 5  # small_agent: 5 candidates
    g = torch.Generator().manual_seed(5)
    images = torch.randint(0, 256, (S, N, 64, 64, 3), dtype=torch.uint8, generator=g)
    real = torch.randint(0, 256, (S, 64, 64, 3), dtype=torch.uint8, generator=g)
    c2w, proprio = torch.randn(N + 1, 4, 4, generator=g), torch.randn(S, 9, generator=g)
    with torch.no_grad():
        prior = wm.rssm.img_step(wm.rssm.initial(S, "cpu"), torch.rand(S, 7, generator=g))
        e_real = wm.encoder.embed_views(real, pose_features(c2w[0]).expand(S, -1))
        e_cand = wm.encoder.embed_views(images, pose_features(c2w[1:])[None].expand(S, N, -1))
        e_proprio = wm.proprio_embedding(proprio)
        scores = candidate_scores(agent, prior, e_real, e_cand, e_proprio)
        for i in range(N):
            pair = torch.stack([real, images[:, i]], 1)
            post = wm.rssm.posterior(prior, wm.embed(pair, torch.stack([c2w[0], c2w[i + 1]])[None].expand(S, 2, 4, 4),
                                                     proprio))
            ref = torch.distributions.kl_divergence(torch.distributions.Normal(post.mean, post.std),
                                                    torch.distributions.Normal(prior.mean, prior.std)).sum(-1)
            torch.testing.assert_close(scores["kl"][:, i], ref)
            feat = torch.cat([post.mean, post.deter], -1)
            torch.testing.assert_close(scores["value"][:, i], agent.ac.state_value(feat))
        s = policy_input(prior, e_real, e_proprio)
        assert agent.viewpoint(s).shape == (S, N)
        moved = policy_input(prior, e_real, wm.proprio_embedding(proprio + 1))
        assert not torch.allclose(agent.viewpoint(s), agent.viewpoint(moved))  # π sees the proprioception


def test_the_probe_set_is_drawn_from_pool_states_whose_window_fits_and_saves_whole(tmp_path):
    from viewimag.run.imagine import Probe

    episodes = [{"pool_t": np.array([1, 11, 21]), "pool_images": np.full((3, 2, 4, 4, 3), e, np.uint8),
                 "pool_visible": np.array([[True, False]] * 3)} for e in range(4)] + [{"reward": np.zeros(5)}]
    probe = Probe.choose(episodes, length=12, size=100, rng=np.random.default_rng(0))
    assert sorted(zip(probe.episode.tolist(), probe.t.tolist(), strict=True)) == [
        (e, t) for e in range(4) for t in (11, 21)]  # t = 1 has no 12-step window; episode 4 has no pool
    np.testing.assert_array_equal(probe.images[:, 0, 0, 0, 0], probe.episode)  # each state's own images
    probe.save(tmp_path)
    back = Probe.load(tmp_path)
    for key in ("episode", "t", "images", "visible"):
        np.testing.assert_array_equal(getattr(back, key), getattr(probe, key))
    assert Probe.choose(episodes, length=30, size=4, rng=np.random.default_rng(0)) is None


def test_the_signal_summary_averages_the_last_phases_and_the_figure_needs_diagnostics(tmp_path):
    from viewimag.analysis.viewpoints import signal_figure, signal_summary

    metrics = [{"step": s, "viewpoint/value_spread": v, "viewpoint/value_gap": v / 2, "probe/value_spread": 1.0,
                "probe/argmax_flips": f} for s, v, f in ((100, 1.0, 0.9), (200, 2.0, 0.5), (300, 3.0, 0.4),
                                                         (400, 4.0, 0.3))]
    s = signal_summary(metrics + [{"step": 450, "train/return": 1.0}], last=3)
    assert s["viewpoint/value_spread"] == pytest.approx(3.0) and s["viewpoint/value_gap"] == pytest.approx(1.5)
    assert s["probe/argmax_flips"] == pytest.approx(0.4)
    assert signal_figure(metrics, 22, tmp_path / "s.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="no value-learning diagnostics"):
        signal_figure([{"step": 1, "train/return": 0.0}], 22, tmp_path / "t.png")


def test_the_screen_s_target_visibility_is_how_often_the_top_kl_candidate_sees_the_target(monkeypatch):
    """target_visibility by hand: 4 pool states, 3 candidates, planted KL scores (the scores themselves are the world
    model's own: test_the_kl_score_is_the_information_each_candidate_adds_to_the_prior)."""
    from viewimag.run.imagine import Probe
    from viewimag.run.screen import target_visibility

    visible = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 1, 1]], bool)
    kl = np.array([[3.0, 1, 2], [0, 1, 5], [1, 2, 3], [0, 0, 1]])  # top: 0 (sees), 2 (not), 2 (not), 2 (sees)
    episodes = [{"pool_t": np.array([20, 30]), "pool_images": np.zeros((2, 3, 4, 4, 3), np.uint8),
                 "pool_visible": visible[2 * e:2 * e + 2]} for e in range(2)]
    row = {(e, t): 2 * e + j for e in range(2) for j, t in enumerate((20, 30))}
    monkeypatch.setattr(Probe, "candidate_scores", lambda self, imaginer, eps, length: (None, {"kl": torch.tensor(
        kl[[row[e, t] for e, t in zip(self.episode.tolist(), self.t.tolist(), strict=True)]])}))
    out = target_visibility(None, episodes, length=10)
    assert out == pytest.approx({"kl_top_sees": 2 / 4, "uniform_sees": 5 / 12, "best_fixed_sees": 2 / 4,
                                 "best_per_state_sees": 3 / 4, "target_states": 4})
    assert target_visibility(None, [{"reward": np.zeros(3)}], length=10) == {}


@pytest.mark.parametrize("score", ["value", "kl"])
def test_value_learning_logs_how_often_its_target_and_pi_see_the_target(lift_env, score):
    """With the pool's visibility known, value learning logs what π's top pick sees, and, where π trains toward
    another score than the values (score=kl), what that target's top pick sees."""
    agent, imaginer = _imaginer(lift_env, "learn", "3")
    imaginer.cfg.score = score
    g = torch.Generator().manual_seed(0)
    episodes = [{"reward": np.zeros(30), "pool_t": np.array([1, 11, 21]),
                 "pool_images": torch.randint(0, 256, (3, 3, 64, 64, 3), dtype=torch.uint8, generator=g).numpy(),
                 "pool_visible": np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], bool)}]
    sample = {"_episode": np.array([0, 0]), "_start": np.array([0, 10])}
    batch = {"images": torch.randint(0, 256, (2, 10, 2, 64, 64, 3), dtype=torch.uint8, generator=g),
             "c2w": torch.eye(4).expand(2, 10, 2, 4, 4).clone(), "action": torch.rand(2, 10, 7, generator=g)}
    with torch.no_grad():
        embed = agent.wm.embed(batch["images"], batch["c2w"])
        post, _ = agent.wm.rssm.observe(embed, batch["action"])
    m = imaginer.value_learning(batch, post, imaginer.pool_of_batch(sample, episodes, 10), np.random.default_rng(0))
    assert 0 <= m["viewpoint/policy_sees"] <= 1 and m["viewpoint/uniform_sees"] == pytest.approx(1 / 3)
    assert ("viewpoint/target_sees" in m) == (score == "kl")


def test_value_anatomy_by_hand():
    from viewimag.analysis.viewpoints import value_anatomy

    visible = np.array([[1, 0, 0], [0, 1, 1], [1, 1, 1]], bool)  # row 2 (every candidate sees it) is left out
    prior = np.array([10.0, 20.0, 0.0])
    values = np.array([[11.0, 13.0, 12.0], [24.0, 21.0, 23.0], [5.0, 5.0, 5.0]])  # hidden views score higher
    kl = np.array([[4.0, 1.0, 1.0], [1.0, 3.0, 5.0], [0.0, 0.0, 0.0]])
    a = value_anatomy(values, kl, visible, prior)
    # gains over the prior: row 0 sees 1, hides (3 + 2)/2; row 1 sees (1 + 3)/2, hides 4
    assert a["value_gain_sees"] == pytest.approx((1 + 2) / 2) and a["value_gain_hidden"] == pytest.approx((2.5 + 4) / 2)
    diffs = np.array([1 - 2.5, 2 - 4])
    assert a["value_gain_paired"] == pytest.approx(diffs.mean())
    assert a["value_gain_paired_95"] == pytest.approx(1.96 * diffs.std() / np.sqrt(2))
    assert a["kl_paired"] == pytest.approx(((4 - 1) + (4 - 1)) / 2)
    # top by value: 1 (hidden), 0 (hidden), 0 (sees); by KL: 0 (sees), 2 (sees), 0 (sees)
    assert a["top_value_sees"] == pytest.approx(1 / 3) and a["top_kl_sees"] == pytest.approx(1.0)
    assert a["uniform_sees"] == pytest.approx(6 / 9) and a["mixed_states"] == 2
    assert a["best_fixed_sees"] == pytest.approx(2 / 3)  # every candidate sees it in 2 of the 3 states
    offset = np.tile([[-1.0, 1.0, 0.0]], (3, 1))  # the same ranking in every state: all offset
    assert value_anatomy(offset + prior[:, None], kl, visible, prior)["value_offset_share"] == pytest.approx(1.0)
    centred = values - values.mean(1, keepdims=True)
    ref = 1 - ((centred - centred.mean(0)) ** 2).sum() / (centred ** 2).sum()
    assert a["value_offset_share"] == pytest.approx(ref)


def test_reward_errors_roll_each_candidate_s_posterior_forward_one_by_one():
    """The batched rollout of reward_errors against one (state, candidate) at a time by hand."""
    from viewimag.agent.rssm import State
    from viewimag.analysis.viewpoints import reward_errors, value_anatomy

    agent = small_agent()
    S, N, K = 2, 3, 2
    g = torch.Generator().manual_seed(4)
    rssm = agent.wm.rssm
    prior = rssm.img_step(rssm.initial(S * N, "cpu"), torch.rand(S * N, 7, generator=g))
    post = State(*(x.detach().reshape(S, N, -1) for x in prior))
    actions, rewards = torch.rand(S, K, 7, generator=g), torch.rand(S, K + 1, generator=g)
    errors = reward_errors(agent, post, actions, rewards)
    with torch.no_grad():
        for i in range(S):
            for j in range(N):
                st = post.map(lambda x, i=i, j=j: x[i, j][None])
                total = 0.0
                for k in range(K + 1):
                    st = st._replace(stoch=st.mean)
                    r = agent.wm.predict_reward(torch.cat([st.mean, st.deter], -1))[0]
                    total += float((r - rewards[i, k]) ** 2)
                    if k < K:
                        st = rssm.img_step(st, actions[i, k][None])
                assert float(errors[i, j]) == pytest.approx(total, rel=1e-5)
    visible = np.array([[1, 0, 0], [0, 1, 1]], bool)
    planted = np.array([[0.1, 0.5, 0.3], [0.9, 0.2, 0.4]])  # the smallest error: 0 (sees), 1 (sees)
    a = value_anatomy(np.zeros((2, 3)), np.zeros((2, 3)), visible, np.zeros(2), planted)
    assert a["top_reward_sees"] == 1.0
    assert a["reward_error_paired"] == pytest.approx(((0.1 - 0.4) + (0.3 - 0.9)) / 2)


def test_information_scores_against_torch_distributions_one_candidate_at_a_time():
    """kl_beyond_real: each candidate's posterior against the real view's alone (second slot zeroed); kl_posed:
    against the prior at the candidate's pose; both by torch.distributions on states built one at a time."""
    from torch.distributions import Normal, kl_divergence

    from viewimag.agent.dreamer import AgentConfig, Dreamer
    from viewimag.agent.world_model import WorldModelConfig
    from viewimag.analysis.viewpoints import information_scores, value_anatomy

    torch.manual_seed(0)
    cfg = AgentConfig(model=WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16,
                                             prior_pose=True), device="cpu")
    agent = Dreamer(2, 7, cfg, 3)
    rssm, S, N, D = agent.wm.rssm, 2, 3, agent.wm.encoder.view_dim
    g = torch.Generator().manual_seed(1)
    prior = rssm.img_step(rssm.initial(S, "cpu"), torch.rand(S, 7, generator=g))
    real, cand = torch.randn(S, D, generator=g), torch.randn(S, N, D, generator=g)
    poses = torch.randn(N, 12, generator=g)
    out = information_scores(agent, prior, real, cand, poses)
    with torch.no_grad():
        for i in range(S):
            p = prior.map(lambda x, i=i: x[i:i + 1].float())
            alone = rssm.posterior(p, torch.cat([real[i], torch.zeros(D)])[None])
            for j in range(N):
                post = rssm.posterior(p, torch.cat([real[i], cand[i, j]])[None])
                posed = rssm.img_out(torch.cat([p.deter, poses[j][None]], -1))
                mean, std = posed.chunk(2, -1)
                q = Normal(mean, torch.nn.functional.softplus(std) + rssm.min_std)
                ref_beyond = kl_divergence(Normal(post.mean, post.std), Normal(alone.mean, alone.std)).sum()
                assert float(out["kl_beyond_real"][i, j]) == pytest.approx(float(ref_beyond), rel=1e-4, abs=1e-6)
                ref_posed = kl_divergence(Normal(post.mean, post.std), q).sum()
                assert float(out["kl_posed"][i, j]) == pytest.approx(float(ref_posed), rel=1e-4, abs=1e-6)
    assert "kl_posed" not in information_scores(small_agent(candidates=N), prior, real, cand, poses)
    visible = np.array([[1, 0, 0], [0, 1, 1]], bool)
    planted = np.array([[0.9, 0.5, 0.3], [0.1, 0.2, 0.4]])  # the highest: 0 (sees), 2 (sees)
    a = value_anatomy(np.zeros((2, 3)), np.zeros((2, 3)), visible, np.zeros(2), extra={"planted": planted})
    assert a["best_fixed_sees"] == 0.5
    assert a["top_planted_sees"] == 1.0 and a["planted_paired"] == pytest.approx(((0.9 - 0.4) + (0.3 - 0.1)) / 2)
