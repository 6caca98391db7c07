"""DreamerV1's pieces against references computed another way, and small problems with known answers."""

import math

import numpy as np
import pytest
import torch

from viewimag.agent.actor_critic import ActorCritic, BehaviorConfig, lambda_return
from viewimag.agent.distributions import BoundedNormal, ScalarHead, TanhGaussian, symexp, symlog, twohot
from viewimag.agent.networks import MultiViewEncoder, ViewDecoder, pose_features
from viewimag.agent.rssm import State, feature, gaussian_kl, kl_loss
from viewimag.agent.world_model import WorldModel, WorldModelConfig
from viewimag.errors import UserError
from viewimag.run.replay import EpisodeReplay


def test_lambda_return_by_hand():
    reward, value = torch.tensor([1.0, 2.0]), torch.tensor([0.5, 0.6])
    bootstrap, gamma, lam = torch.tensor(0.7), 0.9, 0.8
    # R_1 = 2 + .9 (.2 * .7 + .8 * .7) = 2.63; R_0 = 1 + .9 (.2 * .6 + .8 * 2.63) = 3.0016
    assert torch.allclose(lambda_return(reward, value, bootstrap, gamma, lam), torch.tensor([3.0016, 2.63]))


def test_lambda_return_limits():
    r, v, b = torch.rand(6, 3), torch.rand(6, 3), torch.rand(3)
    mc = lambda_return(r, v, b, 0.9, 1.0)  # λ = 1: discounted sum of rewards plus discounted bootstrap
    expected = sum(0.9**k * r[k] for k in range(6)) + 0.9**6 * b
    assert torch.allclose(mc[0], expected)
    td = lambda_return(r, v, b, 0.9, 0.0)  # λ = 0: one-step targets
    assert torch.allclose(td, r + 0.9 * torch.cat([v[1:], b[None]]))


def _state(mean, std):
    return State(mean, std, mean, torch.zeros(mean.shape[0], 1))


def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    p = _state(torch.randn(5, 4, generator=g), torch.rand(5, 4, generator=g) + 0.1)
    q = _state(torch.randn(5, 4, generator=g), torch.rand(5, 4, generator=g) + 0.1)
    Normal = torch.distributions.Normal
    expected = torch.distributions.kl_divergence(Normal(p.mean, p.std), Normal(q.mean, q.std)).sum(-1)
    assert torch.allclose(gaussian_kl(p, q), expected, atol=1e-5)


def test_free_nats_clip_value_and_gradient():
    mean = torch.zeros(8, 3, requires_grad=True)
    prior = _state(torch.zeros(8, 3), torch.ones(8, 3))
    near = _state(mean + 0.1, torch.ones(8, 3))  # KL = 3 * 0.005 = 0.015 < 3 free nats
    loss, kl = kl_loss(near, prior, free_nats=3.0)
    assert loss.item() == 3.0 and kl.item() == pytest.approx(0.015, rel=1e-4)
    loss.backward()
    assert mean.grad.abs().max() == 0  # below the free nats, no pressure on the posterior
    mean.grad = None
    far = _state(mean + 2.0, torch.ones(8, 3))  # KL = 3 * 2 = 6 > 3
    loss, kl = kl_loss(far, prior, free_nats=3.0)
    assert loss.item() == pytest.approx(6.0)
    loss.backward()
    assert torch.allclose(mean.grad, torch.full((8, 3), 2.0 / 8))  # d mean(0.5 Σ m²) / dm = m / 8


def test_kl_balance_splits_the_gradient_between_prior_and_posterior():
    post_mean = torch.full((8, 3), 2.0, requires_grad=True)
    prior_mean = torch.zeros(8, 3, requires_grad=True)
    post, prior = _state(post_mean, torch.ones(8, 3)), _state(prior_mean, torch.ones(8, 3))
    loss, kl = kl_loss(post, prior, free_nats=1.0, balance=0.8)
    assert loss.item() == pytest.approx(6.0) and kl.item() == pytest.approx(6.0)  # the value is the KL's
    loss.backward()
    # plain KL: ±(m_post − m_prior) / 8 on either mean; balanced: 0.8 of it on the prior, 0.2 on the posterior
    assert torch.allclose(prior_mean.grad, torch.full((8, 3), -0.8 * 2.0 / 8))
    assert torch.allclose(post_mean.grad, torch.full((8, 3), 0.2 * 2.0 / 8))
    near = _state(prior_mean.detach() + 0.1, torch.ones(8, 3))
    assert kl_loss(near, prior, free_nats=1.0, balance=0.8)[0].item() == pytest.approx(1.0)  # both terms clipped


def test_tanh_gaussian_log_prob_is_the_derivative_of_its_cdf():
    mean, std = torch.tensor([0.3, -1.2], dtype=torch.float64), torch.tensor([0.7, 1.5], dtype=torch.float64)
    dist = TanhGaussian(mean, std)
    a, h = torch.tensor([0.5, -0.9], dtype=torch.float64), 1e-6

    def cdf(x):  # P(tanh(u) <= x) = Φ((atanh x − μ) / σ), per dimension
        return 0.5 * (1 + torch.erf((torch.atanh(x) - mean) / (std * math.sqrt(2))))

    density = (cdf(a + h) - cdf(a - h)) / (2 * h)
    assert dist.log_prob(a).item() == pytest.approx(torch.log(density).sum().item(), abs=1e-5)


def test_encoder_knows_the_viewpoint_and_decoder_reconstructs_each_view():
    torch.manual_seed(0)
    enc = MultiViewEncoder(views=2, depth=4)
    images = torch.randint(0, 256, (3, 2, 64, 64, 3), dtype=torch.uint8)
    c2w = torch.eye(4).expand(3, 2, 4, 4).clone()
    moved = c2w.clone()
    moved[:, 1, :3, 3] = torch.tensor([1.0, 0.0, 0.5])
    e0, e1 = enc(images, pose_features(c2w)), enc(images, pose_features(moved))
    assert e0.shape == (3, 2 * 32 * 4)
    assert torch.equal(e0[:, :128], e1[:, :128]) and not torch.allclose(e0[:, 128:], e1[:, 128:])
    with pytest.raises(ValueError, match="2 views"):
        enc(images[:, :1], pose_features(c2w[:, :1]))
    dec = ViewDecoder(feat_dim=10, depth=4)
    out = dec(torch.randn(3, 10), pose_features(moved))
    assert out.shape == (3, 2, 3, 64, 64) and not torch.allclose(out[:, 0], out[:, 1])


def test_the_decoder_computes_its_transposed_convolutions_on_a_1x1_input_as_the_modules_do():
    torch.manual_seed(0)
    dec = ViewDecoder(feat_dim=10, depth=4)
    feat, poses = torch.randn(3, 10, requires_grad=True), pose_features(torch.randn(3, 2, 4, 4))
    out = dec(feat, poses)
    x = dec.inp(torch.cat([feat[:, None].expand(3, 2, 10), poses], -1)).reshape(6, -1, 1, 1)
    reference = dec.deconv(x).view(3, 2, 3, 64, 64)  # torch's ConvTranspose2d on the 1x1 feature map
    torch.testing.assert_close(out, reference, rtol=1e-5, atol=1e-5)
    grads = [torch.autograd.grad(y.square().sum(), [feat, dec.deconv[0].weight]) for y in (out, reference)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_pose_film_starts_as_the_plain_networks_and_modulates_each_layer_as_written_by_hand():
    """FiLM: each layer's channels times 1 + γ(pose) plus β(pose); zero at initialisation, so a FiLM network with the
    plain one's weights computes the same; with random FiLM weights, the layers recomputed with torch's functional
    convolutions; a scale of zero on the decoder's input takes the state out of the image."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    images = torch.randint(0, 256, (3, 2, 64, 64, 3), dtype=torch.uint8)
    feat, poses = torch.randn(3, 10), pose_features(torch.randn(3, 2, 4, 4))
    enc, dec = MultiViewEncoder(views=2, depth=4), ViewDecoder(feat_dim=10, depth=4)
    fenc, fdec = MultiViewEncoder(views=2, depth=4, film=True), ViewDecoder(feat_dim=10, depth=4, film=True)
    assert not fenc.load_state_dict(enc.state_dict(), strict=False).unexpected_keys
    assert not fdec.load_state_dict(dec.state_dict(), strict=False).unexpected_keys
    torch.testing.assert_close(fenc(images, poses), enc(images, poses), rtol=0, atol=0)
    torch.testing.assert_close(fdec(feat, poses), dec(feat, poses), rtol=1e-5, atol=1e-6)

    for net in (fenc.film.net, fdec.film.net):
        torch.nn.init.normal_(net[-1].weight, std=0.1)
        torch.nn.init.normal_(net[-1].bias, std=0.1)

    def film(net, sizes, p):  # (N, 12) -> [(scale, shift)] per layer
        out = net[-1](F.elu(net[0](p))).split([c for c in sizes for _ in (0, 1)], -1)
        return [(1 + out[2 * i][:, :, None, None], out[2 * i + 1][:, :, None, None]) for i in range(len(sizes))]

    x = images.reshape(6, 64, 64, 3).permute(0, 3, 1, 2).float() / 255 - 0.5
    layers = film(fenc.film.net, [4, 8, 16, 32], poses.reshape(6, 12))
    for conv, (scale, shift) in zip(fenc.cnn[::2], layers, strict=True):
        x = F.relu(F.conv2d(x, conv.weight, conv.bias, stride=2)) * scale + shift
    reference = x.reshape(3, 2, 128) + fenc.pose(poses)
    torch.testing.assert_close(fenc(images, poses), reference.flatten(1), rtol=1e-5, atol=1e-5)

    layers = film(fdec.film.net, [128, 16, 8, 4], poses.reshape(6, 12))
    x = fdec.inp(torch.cat([feat[:, None].expand(3, 2, 10), poses], -1)).reshape(6, 128, 1, 1)
    x = x * layers[0][0] + layers[0][1]
    deconvs = fdec.deconv[::2]
    for deconv, (scale, shift) in zip(deconvs[:-1], layers[1:], strict=True):
        x = F.relu(F.conv_transpose2d(x, deconv.weight, deconv.bias, stride=2)) * scale + shift
    reference = F.conv_transpose2d(x, deconvs[-1].weight, deconvs[-1].bias, stride=2).view(3, 2, 3, 64, 64)
    torch.testing.assert_close(fdec(feat, poses), reference, rtol=1e-4, atol=1e-5)

    with torch.no_grad():  # the input's scale at 0 (γ = -1): the image no longer depends on the state
        fdec.film.net[-1].weight[:128] = 0
        fdec.film.net[-1].bias[:128] = -1
    torch.testing.assert_close(fdec(feat, poses), fdec(torch.randn(3, 10), poses), rtol=0, atol=0)


def test_the_world_model_takes_its_pose_film_setting_and_refuses_a_bad_one():
    cfg = WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16, pose_film="decoder")
    wm = WorldModel(views=2, action_dim=2, cfg=cfg)
    assert wm.decoder.film is not None and wm.encoder.film is None
    with pytest.raises(UserError, match="agent.model.pose_film=all: valid: none, encoder, decoder, both"):
        WorldModel(views=2, action_dim=2, cfg=WorldModelConfig(pose_film="all"))


def _moving_square_sequences(n=4, T=10):
    """A bright square that moves by the action each step; the reward is its x position."""
    g = np.random.default_rng(0)
    images = np.zeros((n, T, 1, 64, 64, 3), np.uint8)
    action = np.zeros((n, T, 2), np.float32)
    reward = np.zeros((n, T), np.float32)
    for b in range(n):
        pos = g.uniform(16, 48, 2)
        for t in range(T):
            if t:
                action[b, t] = g.uniform(-1, 1, 2)
                pos = np.clip(pos + 4 * action[b, t], 8, 56)
            x, y = pos.astype(int)
            images[b, t, 0, y - 6:y + 6, x - 6:x + 6] = (255, 200, 50)
            reward[b, t] = (x - 32) / 8
    c2w = np.broadcast_to(np.eye(4, dtype=np.float32), (n, T, 1, 4, 4)).copy()
    return {k: torch.from_numpy(v) for k, v in
            {"images": images, "c2w": c2w, "action": action, "reward": reward}.items()}


def test_world_model_overfits_a_fixed_set_of_sequences():
    torch.manual_seed(0)
    cfg = WorldModelConfig(cnn_depth=8, deter=64, stoch=8, hidden=64, reward_units=64, free_nats=1.0)
    wm = WorldModel(views=1, action_dim=2, cfg=cfg)
    opt = torch.optim.Adam(wm.parameters(), 2e-3)
    batch = _moving_square_sequences()
    history = []
    for _ in range(200):
        loss, _, m = wm.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(m)
    first, last = history[0], history[-1]
    assert last["model/image_loss"] < 0.1 * first["model/image_loss"], (first, last)
    assert last["model/reward_loss"] < 0.1 * first["model/reward_loss"], (first, last)


class LineWorld:
    """s' = s + a / 2 on a line, reward −s²: the optimal action is clip(−2s, −1, 1)."""

    def img_step(self, state, action):
        return state + 0.5 * action

    def feature(self, state):
        return state


def _rollout_return(policy, s, steps=15, gamma=0.99):
    total = torch.zeros_like(s[:, 0])
    for k in range(steps):
        s = s + 0.5 * policy(s)
        total += gamma**k * -(s[:, 0] ** 2)
    return total


HARDENED = {"actor_dist": "bounded_normal", "min_std": 0.1, "critic": "twohot", "target_ema": 0.02,
            "value_reg": 1.0, "norm": True, "act": "silu", "return_norm": True, "actor_entropy": 3e-4}


@pytest.mark.parametrize("options", [{}, {"return_norm": True}, {"target_every": 10}, HARDENED,
                                     HARDENED | {"actor_grad_mix": 0.3}])
def test_behavior_learner_solves_a_latent_problem_with_known_optimum(options):
    torch.manual_seed(0)
    cfg = BehaviorConfig(horizon=15, layers=2, actor_layers=2, units=64, actor_lr=1e-3, value_lr=1e-3, **options)
    ac = ActorCritic(1, 1, cfg)
    world = LineWorld()
    for _ in range(250):
        start = torch.empty(128, 1).uniform_(-2, 2)
        metrics = ac.update(start, world, lambda f: -(f[..., 0] ** 2))
    s = torch.linspace(-2, 2, 41)[:, None]
    with torch.no_grad():
        learned = _rollout_return(lambda x: ac.actor(x).mode(), s).mean()
        optimal = _rollout_return(lambda x: (-2 * x).clamp(-1, 1), s).mean()
        idle = _rollout_return(torch.zeros_like, s).mean()
    # returns are negative costs: the learned policy removes ≥ 95 % of the gap from doing nothing
    assert (learned - idle) > 0.95 * (optimal - idle), (learned, optimal, idle)
    if options == {"return_norm": True}:
        assert metrics["behavior/return_scale"] > 1.0
        # the optimum saturates far from the origin and not near it: the saturation metric sees both
        assert 0.0 < metrics["behavior/action_saturation"] < 1.0


def test_replay_samples_contiguous_steps_and_restores_only_known_episodes(tmp_path):
    replay = EpisodeReplay(tmp_path)
    for n in (5, 30, 40):
        replay.add({"t": np.arange(n), "reward": np.zeros(n, np.float32)})
    (tmp_path / ".episode-000003.npz.tmp").write_bytes(b"partial")
    batch = replay.sample(64, 20, np.random.default_rng(0))
    assert batch["t"].shape == (64, 20) and (np.diff(batch["t"], axis=1) == 1).all()
    assert batch["t"][:, -1].max() <= 39
    again = EpisodeReplay(tmp_path)
    again.restore(replay.names[:2])
    assert len(again) == 2 and sorted(p.name for p in tmp_path.iterdir()) == replay.names[:2]
    # an episode recorded with an array the older ones lack: batches hold the arrays every picked episode has
    again.add({"t": np.arange(30), "reward": np.zeros(30, np.float32), "proprio": np.zeros((30, 50), np.float32)})
    for seed in range(8):  # batches led by either episode
        mixed = again.sample(16, 20, np.random.default_rng(seed))
        assert set(mixed["_episode"]) == {1, 2} and "proprio" not in mixed and mixed["t"].shape == (16, 20)


def test_tanh_gaussian_sample_log_prob_matches_the_density_and_stays_finite_when_saturated():
    dist = TanhGaussian(torch.tensor([[0.3, -1.2]]), torch.tensor([[0.7, 1.5]]))
    torch.manual_seed(0)
    a, logp = dist.rsample_log_prob()
    assert torch.allclose(logp, dist.log_prob(a), atol=1e-4)
    far = TanhGaussian(torch.tensor([[12.0]], requires_grad=True), torch.tensor([[0.1]]))
    a, logp = far.rsample_log_prob()
    assert a.item() == 1.0 and torch.isfinite(logp).all()  # tanh saturates in float32, the density does not
    logp.sum().backward()
    assert far.mean.grad.item() > 0  # the entropy bonus (−log p) pushes the mean back from saturation


def test_return_normalisation_scale_and_loss():
    torch.manual_seed(0)
    ac = ActorCritic(1, 1, BehaviorConfig(layers=2, actor_layers=2, units=8, return_norm=True))
    assert "return_scale" in ac.state_dict()  # checkpointed with the agent
    assert "return_scale" not in ActorCritic(1, 1, BehaviorConfig(layers=2, actor_layers=2, units=8)).state_dict()
    returns = torch.linspace(0, 100, 1001)  # 5th percentile 5, 95th 95
    assert math.isclose(ac.update_return_scale(returns).item(), 0.99 * 1 + 0.01 * 90, rel_tol=1e-5)
    ac.return_scale.fill_(0.5)  # a small range never scales the returns up
    assert ac.update_return_scale(torch.zeros(10)).item() == 1.0


def test_slow_target_is_the_value_model_copied_every_k_updates():
    torch.manual_seed(0)
    ac = ActorCritic(1, 1, BehaviorConfig(horizon=3, layers=1, actor_layers=1, units=8, value_lr=1e-2, target_every=3))
    world, reward = LineWorld(), lambda f: -(f[..., 0] ** 2)
    values = []
    for _ in range(5):
        values.append([p.clone() for p in ac.value.parameters()])
        ac.update(torch.empty(16, 1).uniform_(-2, 2), world, reward)
    target = list(ac.target.parameters())
    # copies before updates 0 and 3: the target now holds the value model as it was after 3 updates
    assert all(torch.equal(t, v) for t, v in zip(target, values[3], strict=True))
    assert not any(torch.equal(t, v) for t, v in zip(target, values[4], strict=True))
    assert "target.0.weight" in ac.state_dict() and ac.updates.item() == 5


def _tiny_agent(**kw):
    from viewimag.agent.dreamer import AgentConfig, Dreamer

    torch.manual_seed(0)
    cfg = AgentConfig(model=WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16),
                      behavior=BehaviorConfig(layers=1, actor_layers=1, units=8, horizon=3), device="cpu", **kw)
    return Dreamer(1, 2, cfg)


def test_model_warmup_updates_train_the_world_model_only():
    agent = _tiny_agent()
    batch = _moving_square_sequences()
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    metrics, _ = agent.update(batch, behavior=False)
    after = agent.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"wm"} and "behavior/actor_loss" not in metrics
    agent.update(batch)
    assert not torch.equal(agent.ac.actor.net[0].weight, before["ac.actor.net.0.weight"])


def test_compiled_world_model_loss_matches_eager(monkeypatch):
    import torch._inductor.config

    monkeypatch.setattr(torch._inductor.config, "fallback_random", True)  # the eager RNG inside the kernels
    eager, fast = _tiny_agent(), _tiny_agent(compile=True)
    batch = _moving_square_sequences(n=2, T=6)
    grads = []
    for agent in (eager, fast):
        torch.manual_seed(1)  # the posterior's samples
        loss, _, metrics = agent.model_loss(batch)
        loss.backward()
        grads.append([p.grad for p in agent.wm.parameters()])
    assert metrics["model/image_loss"] > 0 and eager.model_loss == eager.wm.loss != fast.model_loss
    torch.manual_seed(1)
    assert loss.item() == pytest.approx(eager.wm.loss(batch)[0].item(), rel=1e-5)
    for g_eager, g_fast in zip(*grads, strict=True):
        assert torch.allclose(g_fast, g_eager, rtol=1e-4, atol=1e-6)


def test_compile_failure_falls_back_to_eager_once(monkeypatch):
    import torch._dynamo.exc

    calls = []

    def broken(fn):
        def call(*args, **kwargs):
            calls.append(1)
            raise torch._dynamo.exc.TorchDynamoException("no C++ compiler")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    agent, batch = _tiny_agent(compile=True), _moving_square_sequences(n=2, T=4)
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler.*eagerly"):
        agent.update(batch, behavior=False)
    agent.update(batch, behavior=False)
    assert len(calls) == 1  # the compiled function is not tried again
    with pytest.raises(KeyError):  # the input's own errors still reach the caller
        agent.model_loss({k: v for k, v in batch.items() if k != "reward"})


def test_symlog_inverts_and_twohot_round_trips_with_the_expectation_by_hand():
    x = torch.tensor([-1e4, -3.3, -1e-3, 0.0, 0.7, 55.0, 1e5], dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-12)
    assert symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)  # log(1 + (e − 1)) = 1
    bins = torch.tensor([-2.0, 0.0, 1.0, 4.0])
    # 0.25 lies between bins 0 and 1 (width 1): weight 0.75 on 0, 0.25 on 1
    assert torch.allclose(twohot(torch.tensor([0.25]), bins), torch.tensor([[0.0, 0.75, 0.25, 0.0]]))
    # 2.5 between 1 and 4 (width 3): 0.5 each; outside the range: all on the nearest end bin
    assert torch.allclose(twohot(torch.tensor([2.5, -9.0, 9.0, 4.0]), bins), torch.tensor(
        [[0, 0, 0.5, 0.5], [1.0, 0, 0, 0], [0, 0, 0, 1.0], [0, 0, 0, 1.0]]))
    y = torch.empty(1000, dtype=torch.float64).uniform_(-2, 4)
    assert torch.allclose((twohot(y, bins.double()) * bins.double()).sum(-1), y)  # E over the bins is y
    head = ScalarHead("twohot", bins=5, limit=2.0)  # bins at −2, −1, 0, 1, 2 in symlog space
    logits = torch.log(torch.tensor([[0.1, 0.2, 0.3, 0.3, 0.1]]))
    expected = symexp(torch.tensor(-0.2 - 0.2 + 0.3 + 0.2))  # Σ p·b = 0.1, mapped back
    assert head.mean(logits).item() == pytest.approx(expected.item(), rel=1e-6)
    target = symexp(torch.tensor([0.5]))  # two-hot 0.5 / 0.5 on bins 0 and 1: CE = −0.5 (log .3 + log .3)
    assert head.nll(logits, target).item() == pytest.approx(-math.log(0.3), rel=1e-5)


def test_bounded_normal_density_entropy_and_bounds_match_torch_distributions():
    g = torch.Generator().manual_seed(0)
    actor = ActorCritic(3, 2, BehaviorConfig(layers=1, actor_layers=1, units=8, actor_dist="bounded_normal",
                                             min_std=0.1, max_std=1.0)).actor
    with torch.no_grad():
        actor.net[-1].bias.copy_(torch.tensor([40.0, -40.0, 40.0, -40.0]))  # saturate mean and std both ways
    dist = actor(torch.randn(64, 3, generator=g))
    assert torch.allclose(dist.mean, torch.tensor([1.0, -1.0])) and dist.mean.abs().max() <= 1
    assert torch.allclose(dist.std, torch.tensor([1.0, 0.1]))  # std never leaves [min_std, max_std]
    mean, std = torch.randn(50, 2, generator=g).tanh(), torch.rand(50, 2, generator=g) + 0.1
    ref = torch.distributions.Normal(mean, std)
    ours = BoundedNormal(mean, std)
    action, raw = ours.rsample_raw()
    assert torch.allclose(ours.log_prob_raw(raw), ref.log_prob(raw).sum(-1), atol=1e-5)
    assert torch.allclose(ours.entropy(), ref.entropy().sum(-1), atol=1e-5)
    assert torch.equal(action, raw.clamp(-1, 1)) and ours.mode() is mean


def test_ema_target_follows_the_value_model_by_hand():
    torch.manual_seed(0)
    cfg = BehaviorConfig(horizon=3, layers=1, actor_layers=1, units=8, value_lr=1e-2, target_ema=0.25, value_reg=1.0)
    ac = ActorCritic(1, 1, cfg)
    world, reward = LineWorld(), lambda f: -(f[..., 0] ** 2)
    expected = [p.clone() for p in ac.target.parameters()]
    assert all(torch.equal(t, v) for t, v in zip(expected, ac.value.parameters(), strict=True))
    for _ in range(3):
        ac.update(torch.empty(16, 1).uniform_(-2, 2), world, reward)
        expected = [0.75 * e + 0.25 * v for e, v in zip(expected, ac.value.parameters(), strict=True)]
    assert all(torch.allclose(t, e, atol=1e-6) for t, e in zip(ac.target.parameters(), expected, strict=True))
    assert not any(torch.equal(t, v) for t, v in zip(ac.target.parameters(), ac.value.parameters(), strict=True))


def test_the_actor_update_leaves_the_model_it_imagines_through_without_gradients():
    torch.manual_seed(0)
    ac = ActorCritic(2, 1, BehaviorConfig(horizon=3, layers=1, actor_layers=1, units=8))

    class Learned(torch.nn.Module):  # a dynamics and a reward head with weights of their own
        def __init__(self):
            super().__init__()
            self.step, self.reward = torch.nn.Linear(3, 2), torch.nn.Linear(2, 1)

        def img_step(self, state, action):
            return self.step(torch.cat([state, action], -1))

        def feature(self, state):
            return state

    world = Learned()
    ac.update(torch.randn(16, 2), world, lambda f: world.reward(f)[..., 0])
    assert all(p.grad is None for p in world.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in ac.actor.parameters())


def test_reinforce_term_is_the_likelihood_ratio_gradient():
    """With actor_grad_mix=1 the actor's gradient is E[∇ log π(a) · A]: on a one-step problem whose
    reward does not depend on the model's gradient path, it must match the hand-built estimator."""
    torch.manual_seed(0)
    cfg = BehaviorConfig(horizon=2, layers=1, actor_layers=1, units=4, actor_dist="bounded_normal", min_std=0.1,
                         actor_grad_mix=1.0, lam=1.0, gamma=0.5)
    ac = ActorCritic(1, 1, cfg)

    class Detached(LineWorld):  # the state moves, but no gradient reaches the action through it
        def img_step(self, state, action):
            return state + 0.5 * action.detach()

    start = torch.empty(256, 1).uniform_(-1, 1)
    torch.manual_seed(1)
    ac.update(start, Detached(), lambda f: -(f[..., 0] ** 2))
    got = [p.grad.clone() for p in ac.actor.parameters()]
    torch.manual_seed(0)
    ref = ActorCritic(1, 1, cfg)  # the same initial weights, the same noise
    torch.manual_seed(1)
    dist = ref.actor(start)
    _, raw = dist.rsample_raw()
    s1 = start + 0.5 * raw.clamp(-1, 1)
    dist.log_prob_raw(raw.detach())  # consumes no randomness; the second action's draw follows
    raw2 = ref.actor(s1).rsample_raw()[1]
    s2 = s1 + 0.5 * raw2.clamp(-1, 1)
    with torch.no_grad():  # horizon 2, λ = 1: R_0 = r(s1) + γ V(s2); advantage over V(start)
        returns = -(s1[:, 0] ** 2) + 0.5 * ref.state_value(s2)
        advantage = returns - ref.state_value(start)
    loss = -(dist.log_prob_raw(raw.detach()) * advantage).mean()
    ref.actor_opt.zero_grad()
    loss.backward()
    for g_ours, p in zip(got, ref.actor.parameters(), strict=True):
        assert torch.allclose(g_ours, p.grad, atol=1e-6)


def test_world_model_with_proprioception_embeds_and_reconstructs_it():
    """The proprioception reaches the embedding and its reconstruction term is 0.5 Σ (dec(feat) − symlog p)²;
    on a problem where the reward is a hidden joint angle that the images do not show, only the model
    that takes the proprioception predicts the reward."""
    torch.manual_seed(0)
    cfg = WorldModelConfig(cnn_depth=4, deter=32, stoch=4, hidden=32, reward_units=32, free_nats=1.0)
    batch = _moving_square_sequences()
    angle = torch.rand(4, 10, generator=torch.Generator().manual_seed(1)) * 4 - 2  # not in the images
    batch |= {"proprio": torch.stack([angle, torch.zeros_like(angle)], -1), "reward": angle}
    wm = WorldModel(views=1, action_dim=2, cfg=cfg, proprio_dim=2)
    with pytest.raises(ValueError, match="proprioception"):
        wm.embed(batch["images"], batch["c2w"])
    e = wm.embed(batch["images"], batch["c2w"], batch["proprio"])
    assert not torch.allclose(e, wm.embed(batch["images"], batch["c2w"], batch["proprio"] + 1))
    torch.manual_seed(2)
    loss, post, m = wm.loss(batch)
    by_hand = 0.5 * ((wm.proprio_decoder(feature(post)) - symlog(batch["proprio"])) ** 2).sum(-1).mean()
    assert m["model/proprio_loss"].item() == pytest.approx(by_hand.item(), rel=1e-5)
    losses = {}
    for proprio_dim in (0, 2):
        torch.manual_seed(0)
        model = WorldModel(views=1, action_dim=2, cfg=cfg, proprio_dim=proprio_dim)
        opt = torch.optim.Adam(model.parameters(), 3e-3)
        inputs = batch if proprio_dim else {k: v for k, v in batch.items() if k != "proprio"}
        for _ in range(150):
            loss, _, m = model.loss(inputs)
            opt.zero_grad()
            loss.backward()
            opt.step()
        losses[proprio_dim] = m["model/reward_loss"].item()
    assert losses[2] < 0.3 * losses[0], losses  # a constant prediction scores 0.5 Var = 0.67


def test_paper_presets_have_dreamerv1_s_networks_and_saved_cpu_runs_load_as_they_were_trained():
    """DreamerV1 (Hafner et al. 2020): actor 4 × 400, value 3 × 400, reward 2 × 400 hidden layers. The `-cpu`
    presets' critic keeps 4; a config saved before the actor's layers had their own key loads with 4 too, and one saved
    before the strides' keys with stride 1."""
    import dataclasses

    from viewimag.agent.dreamer import Dreamer
    from viewimag.config import check_unchanged, from_dict
    from viewimag.errors import UserError
    from viewimag.run.checkpoint import RESUMABLE_CHANGES
    from viewimag.run.presets import TrainConfig, preset

    def hidden(net: torch.nn.Sequential) -> list[int]:
        return [m.out_features for m in net if isinstance(m, torch.nn.Linear)][:-1]

    paper = Dreamer(1, 7, preset("lift-single-front").agent)
    assert hidden(paper.ac.actor.net) == [400] * 4
    assert hidden(paper.ac.value) == [400] * 3
    assert hidden(paper.wm.reward) == [400] * 2
    saved = dataclasses.asdict(preset("lift-single-front-cpu"))
    del saved["agent"]["behavior"]["actor_layers"]  # as in the config.yaml of a run before the key
    cpu = Dreamer(1, 7, from_dict(TrainConfig, saved).agent)
    assert hidden(cpu.ac.actor.net) == [200] * 4 and hidden(cpu.ac.value) == [200] * 4
    # The strides: 1 (DreamerV1) in the paper presets, 4 in the -cpu ones; a run saved before their keys had stride 1.
    assert (paper.cfg.behavior.start_stride, paper.cfg.model.decode_stride) == (1, 1)
    assert (cpu.cfg.behavior.start_stride, cpu.cfg.model.decode_stride) == (4, 4)
    del saved["agent"]["behavior"]["start_stride"], saved["agent"]["model"]["decode_stride"]
    old = from_dict(TrainConfig, saved).agent
    assert (old.behavior.start_stride, old.model.decode_stride) == (1, 1)
    # resumed with today's preset, such a run refuses and names the two keys
    keys = r"start_stride \(run: 1, now: 4\), agent.model.decode_stride \(run: 1, now: 4\)"
    with pytest.raises(UserError, match=keys):
        check_unchanged(saved, preset("lift-single-front-cpu"), RESUMABLE_CHANGES, "runs/old")


def test_strides_reconstruct_and_imagine_from_every_kth_step_only(monkeypatch):
    from viewimag.agent.networks import preprocess
    from viewimag.errors import UserError

    batch = _moving_square_sequences(n=3, T=10)
    batch["images"][:, [1, 2, 4, 5, 7, 8]] = 255  # the skipped steps white: their errors differ from the others'
    full, strided = _tiny_agent(), _tiny_agent()  # the same weights (the same seed)
    strided.cfg.model.decode_stride = strided.cfg.behavior.start_stride = 3
    # The reference: every step reconstructed by the stride-1 model, then the steps 0, 3, 6, 9 averaged by hand.
    torch.manual_seed(1)  # the posterior's samples
    _, post, m_full = full.wm.loss(batch)
    with torch.no_grad():
        per_step = 0.5 * ((full.wm.decode(feature(post), batch["c2w"]) - preprocess(batch["images"])) ** 2).sum(
            (-4, -3, -2, -1))
    decoded = []
    strided.wm.decoder.register_forward_hook(lambda mod, args, out: decoded.append(args[0].shape[:2]))
    torch.manual_seed(1)
    _, _, m_strided = strided.wm.loss(batch)
    assert decoded == [(3, 4)]
    assert m_full["model/image_loss"].item() == pytest.approx(per_step.mean().item(), rel=1e-5)
    assert m_strided["model/image_loss"].item() == pytest.approx(per_step[:, ::3].mean().item(), rel=1e-5)
    assert m_strided["model/image_loss"].item() != pytest.approx(per_step.mean().item(), rel=1e-3)

    starts = []
    update = strided.ac.update
    monkeypatch.setattr(strided.ac, "update", lambda start, *a, **k: starts.append(start) or update(start, *a, **k))
    _, post = strided.update(batch)
    assert starts[0].deter.shape == (3 * 4, post.deter.shape[-1])
    assert torch.equal(starts[0].deter, post.deter[:, ::3].reshape(12, -1))
    assert torch.equal(starts[0].stoch, post.stoch[:, ::3].reshape(12, -1))
    for key in ("model.decode_stride", "behavior.start_stride"):
        part, name = key.split(".")
        cfg = _tiny_agent().cfg
        setattr(getattr(cfg, part), name, 0)
        with pytest.raises(UserError, match=f"agent.{key}=0"):
            cfg.validate()


def test_a_replay_keeps_a_share_of_each_batch_from_its_first_episodes(tmp_path):
    replay = EpisodeReplay(tmp_path)
    for k in range(10):
        replay.add({"reward": np.full(12, k, np.float32), "action": np.zeros((12, 2), np.float32)})
    plain = replay.sample(8, 5, np.random.default_rng(3))
    kept = replay.sample(8, 5, np.random.default_rng(3), kept=(3, 4))
    # the same draws as without the option, then the last 4 rows redrawn among episodes 0-2
    np.testing.assert_array_equal(kept["_episode"][:4], plain["_episode"][:4])
    assert set(kept["_episode"][4:]) <= {0, 1, 2}
    np.testing.assert_array_equal(kept["reward"][:, 0], kept["_episode"])  # each row is its episode's steps
    np.testing.assert_array_equal(replay.sample(8, 5, np.random.default_rng(3), kept=(3, 0))["_episode"],
                                  plain["_episode"])
    draws = np.concatenate([replay.sample(8, 5, np.random.default_rng(s), kept=(3, 4))["_episode"][4:]
                            for s in range(200)])
    assert np.bincount(draws, minlength=3).min() > 200  # uniform over the kept episodes (800 draws / 3)


def test_scores_are_the_loss_s_kl_and_image_terms_per_step_and_view():
    """WorldModel.scores: the KL of torch.distributions per step, and per-view image errors that add up to the
    loss's image term (decode_stride 1) on the same posterior samples."""
    torch.manual_seed(0)
    cfg = WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16)
    wm = WorldModel(views=2, action_dim=2, cfg=cfg)
    batch = _moving_square_sequences(n=3, T=6)
    batch["images"] = torch.cat([batch["images"], batch["images"].flip(-2)], 2)  # a second view
    batch["c2w"] = torch.cat([batch["c2w"], batch["c2w"] * 2], 2)
    torch.manual_seed(1)
    _, post, metrics = wm.loss(batch)
    torch.manual_seed(1)
    scores = wm.scores(batch)
    torch.manual_seed(1)
    with torch.no_grad():
        post, prior = wm.rssm.observe(wm.embed(batch["images"], batch["c2w"]), batch["action"])
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(post.mean, post.std),
                                            torch.distributions.Normal(prior.mean, prior.std)).sum(-1)
    torch.testing.assert_close(scores["kl"], ref)
    assert scores["image_loss"].shape == (3, 6, 2)
    assert scores["image_loss"].sum(-1).mean().item() == pytest.approx(metrics["model/image_loss"].item(), rel=1e-5)
    assert scores["reward_loss"].mean().item() == pytest.approx(metrics["model/reward_loss"].item(), rel=1e-5)
    assert (scores["image_loss"][..., 0] != scores["image_loss"][..., 1]).all()


def _posed_sequences(n=8, T=8, seed=0):
    """Two views a step: a fixed one of a still square, and one whose pose is drawn anew each step and decides
    where its square appears: what the second view shows is unpredictable from the past, known from its pose."""
    g = np.random.default_rng(seed)
    images = np.zeros((n, T, 2, 64, 64, 3), np.uint8)
    images[:, :, 0, 26:38, 26:38] = 255
    c2w = np.broadcast_to(np.eye(4, dtype=np.float32), (n, T, 2, 4, 4)).copy()
    slot = g.integers(4, size=(n, T))
    for b in range(n):
        for t in range(T):
            x = 6 + 14 * slot[b, t]
            images[b, t, 1, 20:32, x:x + 12] = (255, 200, 50)
            c2w[b, t, 1, 0, 3] = slot[b, t] - 1.5
    return {"images": torch.from_numpy(images), "c2w": torch.from_numpy(c2w),
            "action": torch.zeros(n, T, 2), "reward": torch.zeros(n, T)}


def test_a_prior_that_takes_the_view_s_pose_predicts_what_a_moving_view_shows():
    """agent.model.prior_pose at the RSSM: each step's observation is one of 4 slots drawn anew, and the pose
    features name the slot. A posterior that must carry the slot (its feature reconstructs the observation) costs
    DreamerV1's prior at least log 4 nats a step, which no past predicts; a prior given the pose predicts it.
    (The world model's decoder takes the pose too, so on images a pose that decides the picture needs no latent.)"""
    from torch import nn

    from viewimag.agent.rssm import RSSM

    def sequences(seed, n=16, T=8):
        slot = torch.randint(4, (n, T), generator=torch.Generator().manual_seed(seed))
        onehot = nn.functional.one_hot(slot, 4).float()
        return torch.cat([3 * onehot, torch.zeros(n, T, 4)], -1), torch.cat([onehot, torch.zeros(n, T, 8)], -1)

    def kl_and_error(rssm, head, seed):
        embed, pose = sequences(seed)
        post, prior = rssm.observe(embed, torch.zeros(*embed.shape[:2], 2), poses=pose if rssm.pose_dim else None)
        kl = torch.distributions.kl_divergence(torch.distributions.Normal(post.mean, post.std),
                                               torch.distributions.Normal(prior.mean, prior.std)).sum(-1)
        return kl, ((head(rssm.feature(post)) - embed) ** 2).sum(-1)

    results = {}
    for pose_dim in (0, 12):
        torch.manual_seed(0)
        rssm = RSSM(8, 2, deter=16, stoch=4, hidden=32, pose_dim=pose_dim)
        head = nn.Linear(rssm.feat_dim, 8)
        opt = torch.optim.Adam([*rssm.parameters(), *head.parameters()], 3e-3)
        for k in range(200):
            loss = sum(x.mean() for x in kl_and_error(rssm, head, k))
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            results[pose_dim] = [x[:, 1:].mean().item() for x in kl_and_error(rssm, head, 999)]  # held out
    (kl_off, error_off), (kl_on, error_on) = results[0], results[12]
    assert kl_off > 0.7 * math.log(4) and kl_on < 0.1 * kl_off, results
    assert error_on < error_off, results


def test_the_posed_prior_takes_the_pose_and_behaviour_imagines_from_the_start_s_view(monkeypatch):
    from viewimag.agent.dreamer import AgentConfig, Dreamer
    from viewimag.agent.rssm import RSSM, PosedDynamics

    assert RSSM(8, 2, deter=16, stoch=4, hidden=16).img_out[0].in_features == 16  # off: DreamerV1's shapes
    rssm = RSSM(8, 2, deter=16, stoch=4, hidden=16, pose_dim=12)
    state = rssm.initial(3, "cpu")
    a, b = rssm.img_step(state, torch.zeros(3, 2), torch.zeros(3, 12)), rssm.img_step(state, torch.zeros(3, 2),
                                                                                      torch.ones(3, 12))
    assert torch.equal(a.deter, b.deter) and not torch.allclose(a.mean, b.mean)  # the pose reaches only the prior
    torch.testing.assert_close(rssm.img_step(state, torch.zeros(3, 2)).mean, a.mean)  # none given: zeros

    torch.manual_seed(0)
    cfg = AgentConfig(model=WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16,
                                             prior_pose=True),
                      behavior=BehaviorConfig(layers=1, actor_layers=1, units=8, horizon=3, start_stride=2),
                      device="cpu")
    agent = Dreamer(2, 2, cfg)
    batch = _posed_sequences(n=3, T=6)
    seen = []
    update = agent.ac.update
    monkeypatch.setattr(agent.ac, "update", lambda start, dyn, *a, **k: seen.append(dyn) or update(start, dyn, *a, **k))
    agent.update(batch)
    assert isinstance(seen[0], PosedDynamics)
    torch.testing.assert_close(seen[0].pose, pose_features(batch["c2w"][:, ::2, 1]).reshape(9, 12))


def test_view_masking_hides_the_later_views_slots_at_a_share_of_the_steps():
    torch.manual_seed(0)
    cfg = WorldModelConfig(cnn_depth=4, deter=16, stoch=4, hidden=16, reward_units=16, view_dropout=0.3)
    wm = WorldModel(views=3, action_dim=2, cfg=cfg)
    D = wm.encoder.view_dim
    embed = torch.rand(40, 50, 3 * D) + 0.1
    masked = wm.mask_views(embed)
    torch.testing.assert_close(masked[..., :D], embed[..., :D])  # the first view is never hidden
    hidden = (masked[..., D:] == 0).all(-1)
    assert ((masked[..., D:] == 0).any(-1) == hidden).all()  # a step hides both later views or neither
    assert hidden.float().mean().item() == pytest.approx(0.3, abs=0.03)
    torch.testing.assert_close(masked[~hidden], embed[~hidden])
    with pytest.raises(Exception, match=r"agent.model.view_dropout=1.0: a probability, in \[0, 1\)"):
        WorldModelConfig(view_dropout=1.0).validate()
