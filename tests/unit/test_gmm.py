"""The tanh-squashed GMM head against torch.distributions and numerical derivatives (paper App. C.2)."""
import math

import pytest
import torch
import torch.distributions as td

from lsp_core.models import gmm

torch.set_num_threads(1)


def _hand_mixture():
    """Two components in 2-D with hand-picked weights 0.25 / 0.75."""
    logits = torch.log(torch.tensor([[0.25, 0.75]]))
    means = torch.tensor([[[0.0, 0.5], [-1.0, 1.0]]])
    log_stds = torch.log(torch.tensor([[[1.0, 0.5], [0.3, 2.0]]]))
    return gmm.Mixture(logits, means, log_stds)


def _reference(mix):
    comp = td.Independent(td.Normal(mix.means, mix.log_stds.exp()), 1)
    return td.MixtureSameFamily(td.Categorical(logits=mix.logits), comp)


def test_gmm_log_prob_matches_torch_distributions():
    mix = _hand_mixture()
    u = torch.tensor([[0.2, -0.4]])
    expected = _reference(mix).log_prob(u)
    assert torch.allclose(gmm.gmm_log_prob(mix, u), expected, atol=1e-6)


def test_gmm_log_prob_normalises_raw_logits_like_torch():
    """Head outputs are raw logits (any offset, not log-probabilities): three components in 2-D, batch of 4."""
    gen = torch.Generator().manual_seed(0)
    logits = torch.tensor([[2.0, -1.0, 0.5], [5.0, 5.0, 5.0], [-3.0, 4.0, 1.0], [10.0, 0.0, -10.0]])
    mix = gmm.Mixture(logits, torch.randn(4, 3, 2, generator=gen), 0.4 * torch.randn(4, 3, 2, generator=gen))
    u = torch.randn(4, 2, generator=gen)
    assert not torch.allclose(logits.logsumexp(-1), torch.zeros(4))
    assert torch.allclose(gmm.gmm_log_prob(mix, u), _reference(mix).log_prob(u), atol=1e-5)
    shifted = gmm.Mixture(logits + 7.0, mix.means, mix.log_stds)  # softmax is shift-invariant
    assert torch.allclose(gmm.gmm_log_prob(shifted, u), gmm.gmm_log_prob(mix, u), atol=1e-5)
    ref = td.TransformedDistribution(_reference(mix), [td.TanhTransform()])
    z = torch.tanh(u)
    assert torch.allclose(gmm.squashed_log_prob(mix, z), ref.log_prob(z), atol=1e-4)


def test_gmm_log_prob_hand_computed_single_component():
    mix = gmm.Mixture(torch.zeros(1, 1), torch.zeros(1, 1, 1), torch.zeros(1, 1, 1))
    # standard normal at u = 1: -0.5 - 0.5 log(2 pi)
    value = gmm.gmm_log_prob(mix, torch.ones(1, 1))
    assert value.item() == pytest.approx(-0.5 - 0.5 * math.log(2 * math.pi), abs=1e-6)


def test_squashed_log_prob_matches_transformed_distribution():
    mix = _hand_mixture()
    ref = td.TransformedDistribution(_reference(mix), [td.TanhTransform()])
    z = torch.tensor([[0.3, -0.9]])
    assert torch.allclose(gmm.squashed_log_prob(mix, z), ref.log_prob(z), atol=1e-5)


def test_tanh_log_det_matches_numerical_jacobian():
    u = torch.tensor([-3.0, -0.7, 0.0, 0.4, 2.5], dtype=torch.float64)
    h = 1e-6
    numeric = torch.log((torch.tanh(u + h) - torch.tanh(u - h)) / (2 * h))
    per_dim = torch.stack([gmm.tanh_log_det(x.reshape(1)) for x in u])
    assert torch.allclose(per_dim, numeric, atol=1e-6)


def test_squashed_density_integrates_to_one():
    """1-D squashed mixture: the density over z in (-1, 1) integrates to 1 (trapezoid rule)."""
    mix = gmm.Mixture(torch.tensor([[0.0, 1.0]]), torch.tensor([[[0.5], [-1.0]]]), torch.log(torch.tensor([[[0.4], [0.8]]])))
    z = torch.linspace(-0.9999, 0.9999, 200001).unsqueeze(-1)
    mix_b = gmm.Mixture(*(t.expand(z.shape[0], *t.shape[1:]) for t in mix))
    density = gmm.squashed_log_prob(mix_b, z).exp()
    assert torch.trapezoid(density, z[:, 0]).item() == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize("spread, log_std", [(1.0, -1.0), (3.0, -6.9)])  # the second: near the head's log-std floor
def test_mixture_density_at_its_own_samples_matches_torch(spread, log_std):
    """The entropy term's K x K density (matrix-product form) equals torch's mixture log-density at each point, and its
    gradient equals that of the broadcast float64 computation, also for components at the log-std floor."""
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(5, 8, generator=gen, dtype=torch.float64)
    means = spread * torch.randn(5, 8, 32, generator=gen, dtype=torch.float64)
    log_stds = log_std + 0.1 * torch.randn(5, 8, 32, generator=gen, dtype=torch.float64)
    u = means + log_stds.exp() * torch.randn(5, 8, 32, generator=gen, dtype=torch.float64)  # one point per component
    expected = _reference(gmm.Mixture(logits, means, log_stds)).log_prob(u.movedim(-2, 0)).movedim(0, -1)
    params = [t.float().requires_grad_() for t in (logits, means, log_stds, u)]
    got = gmm._log_prob_at_samples(gmm.Mixture(*params[:3]), params[3])
    assert got.dtype == torch.float32
    assert torch.allclose(got.double(), expected, rtol=1e-5, atol=1e-3)
    got.sum().backward()
    ref = [p.detach().double().requires_grad_() for p in params]  # the same float32 values, broadcast in float64
    mix = gmm.Mixture(ref[0].unsqueeze(-2), ref[1].unsqueeze(-3), ref[2].unsqueeze(-3))
    gmm.gmm_log_prob(mix, ref[3]).sum().backward()
    for p, r in zip(params, ref):
        assert torch.allclose(p.grad.double(), r.grad, rtol=1e-4, atol=1e-4 * r.grad.abs().max().item())


def test_entropy_estimate_matches_monte_carlo():
    gen = torch.Generator().manual_seed(0)
    logits, means = torch.tensor([0.3, -0.2]), torch.tensor([[0.2, -0.3], [0.8, 0.1]])
    log_stds = torch.tensor([[-0.5, 0.0], [-1.0, -0.2]])
    n = 20000
    mix = gmm.Mixture(logits.expand(n, 2), means.expand(n, 2, 2), log_stds.expand(n, 2, 2))
    estimate = gmm.entropy_estimate(mix, generator=gen).mean()
    ref = td.TransformedDistribution(_reference(gmm.Mixture(logits, means, log_stds)), [td.TanhTransform()])
    samples = ref.sample((200000,))
    assert estimate.item() == pytest.approx(-ref.log_prob(samples).mean().item(), abs=0.03)


def _quadrature_entropy(logits, means, log_stds):
    """Entropy of a 1-D tanh-squashed mixture by the trapezoid rule over u."""
    u = torch.linspace(-12, 12, 40001, dtype=torch.float64)
    mix = gmm.Mixture(logits.expand(u.shape[0], -1), means.expand(u.shape[0], -1, -1), log_stds.expand(u.shape[0], -1, -1))
    log_pz = gmm.gmm_log_prob(mix, u[:, None]) - gmm.tanh_log_det(u[:, None])
    log_pu = gmm.gmm_log_prob(mix, u[:, None])
    return -torch.trapezoid(log_pu.exp() * log_pz, u)


def test_entropy_estimate_gradient_matches_finite_difference():
    """The reparameterised estimate's gradient equals d H / d theta of the true (quadrature) entropy."""
    logits = torch.tensor([0.4, -0.3], dtype=torch.float64, requires_grad=True)
    means = torch.tensor([[0.3], [-1.2]], dtype=torch.float64, requires_grad=True)
    log_stds = torch.tensor([[-0.2], [0.5]], dtype=torch.float64, requires_grad=True)
    n = 400000
    mix = gmm.Mixture(logits.expand(n, 2), means.expand(n, 2, 1), log_stds.expand(n, 2, 1))
    gmm.entropy_estimate(mix, generator=torch.Generator().manual_seed(3)).mean().backward()
    h = 1e-4
    for param, grad in ((means, means.grad), (log_stds, log_stds.grad), (logits, logits.grad)):
        for idx in ((0,) if param is logits else (0, 0)), ((1,) if param is logits else (1, 0)):
            with torch.no_grad():
                param[idx] += h
                up = _quadrature_entropy(logits, means, log_stds)
                param[idx] -= 2 * h
                down = _quadrature_entropy(logits, means, log_stds)
                param[idx] += h
            assert grad[idx].item() == pytest.approx(((up - down) / (2 * h)).item(), abs=0.02)


def test_entropy_estimate_unsquashed_gaussian_gradient_is_exact():
    """Single unsquashed Gaussian: H = sum log sigma + const, so dH/dlog sigma = 1 for every sample."""
    log_stds = torch.tensor([[[-0.3, 0.7]]], requires_grad=True)
    mix = gmm.Mixture(torch.zeros(1, 1), torch.zeros(1, 1, 2), log_stds)
    gmm.entropy_estimate(mix, generator=torch.Generator().manual_seed(0), squash=False).sum().backward()
    assert torch.allclose(log_stds.grad, torch.ones(1, 1, 2), atol=1e-5)


def test_sample_deterministic_mode_is_mean_of_most_likely_component():
    mix = _hand_mixture()
    z = gmm.sample(mix, temperature=0.0)
    assert torch.allclose(z, torch.tanh(torch.tensor([[-1.0, 1.0]])))


def test_sample_statistics_follow_temperatures():
    gen = torch.Generator().manual_seed(1)
    n = 40000
    mix = gmm.Mixture(torch.log(torch.tensor([0.2, 0.8])).expand(n, 2), torch.tensor([[-2.0], [2.0]]).expand(n, 2, 1),
                      torch.log(torch.tensor([[0.5], [0.5]])).expand(n, 2, 1))
    u = gmm.sample_unsquashed(mix, temperature=1.0, generator=gen)
    assert (u[:, 0] > 0).float().mean().item() == pytest.approx(0.8, abs=0.01)
    u_flat = gmm.sample_unsquashed(mix, temperature=2.0, mixture_temperature=1e6, generator=gen)
    assert (u_flat[:, 0] > 0).float().mean().item() == pytest.approx(0.5, abs=0.02)
    right = u_flat[u_flat[:, 0] > 0, 0]
    assert right.std().item() == pytest.approx(1.0, abs=0.05)  # 2 x 0.5


def test_sample_rejects_negative_temperature():
    with pytest.raises(ValueError, match="temperature"):
        gmm.sample(_hand_mixture(), temperature=-1.0)


def test_split_raw_rejects_wrong_width():
    cfg = gmm.GMMHeadConfig(num_components=2, latent_dim=3)
    with pytest.raises(ValueError, match="expected 14"):
        gmm.split_raw(torch.zeros(4, 13), cfg)
    mix = gmm.split_raw(torch.zeros(4, 14), cfg)
    assert mix.means.shape == (4, 2, 3) and torch.allclose(mix.log_stds, torch.zeros(4, 2, 3), atol=1e-6)
