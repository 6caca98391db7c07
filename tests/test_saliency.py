"""Saliency of the actor's output: gradients against finite differences, and a view the actor
provably ignores getting none."""

import numpy as np
import torch

from tests.helpers import small_agent
from viewimag.analysis.saliency import ActorOutput, saliency_maps


def _inputs(S=2):
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (S, 2, 64, 64, 3), dtype=torch.uint8, generator=g).numpy()
    c2w = torch.eye(4).expand(S, 2, 4, 4).clone().numpy()
    return images, c2w


def test_gradient_saliency_matches_finite_differences():
    from captum.attr import Saliency

    agent = small_agent()
    images, c2w = _inputs()
    prior = agent.wm.rssm.initial(2, "cpu").map(lambda x: x + 0.3)
    f = ActorOutput(agent, prior, torch.from_numpy(c2w))
    x = torch.from_numpy(images).float().requires_grad_()
    grad = Saliency(f).attribute(x, abs=False)
    h = 2.0  # pixel units (of 255)
    for flat in grad.abs().flatten().topk(3).indices:  # the most salient pixels: well above rounding
        idx = np.unravel_index(int(flat), grad.shape)
        e = torch.zeros_like(x)
        e[idx] = h
        with torch.no_grad():
            fd = (f(x + e) - f(x - e))[idx[0]] / (2 * h)
        assert torch.isclose(grad[idx], fd, rtol=0.05), (idx, grad[idx], fd)


def test_a_view_the_actor_ignores_has_no_saliency():
    agent = small_agent()
    with torch.no_grad():  # the posterior reads nothing of the second (imagined) view's embedding
        obs_in = agent.wm.rssm.obs_out[0]
        view_dim = agent.wm.encoder.view_dim
        obs_in.weight[:, agent.wm.rssm.deter_dim + view_dim:] = 0
    images, c2w = _inputs()
    prior = agent.wm.rssm.initial(2, "cpu")
    for method in ("gradient", "occlusion"):
        maps = saliency_maps(agent, prior, images, c2w, method)
        assert maps.shape == (2, 2, 64, 64) and np.all(maps >= 0)
        assert maps[:, 1].max() < 1e-4, method
        assert np.allclose(maps[:, 0].reshape(2, -1).max(-1), 1.0), method  # normalised per step
