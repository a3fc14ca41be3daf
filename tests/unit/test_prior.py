"""Shapes, causality, key-value caching and reproducibility of the priors (paper Section 2.2, App. C.2)."""
import numpy as np
import pytest
import torch

from lsp_core.models import gmm
from lsp_core.models.dataset_prior import DatasetPrior
from lsp_core.models.lstm_prior import LSTMPrior, LSTMPriorConfig
from lsp_core.models.prior import (PriorCapabilityError, TransformerPrior, TransformerPriorConfig, load_prior,
                                   prior_checkpoint)
from lsp_core.runio import save_torch

torch.set_num_threads(1)
D = 6


def _transformer(max_len=16, components=3):
    torch.manual_seed(0)
    return TransformerPrior(TransformerPriorConfig(latent_dim=D, embed_dim=32, num_blocks=2, mlp_hidden=32,
                                                   max_len=max_len, num_components=components)).eval()


def _lstm():
    torch.manual_seed(0)
    return LSTMPrior(LSTMPriorConfig(latent_dim=D, embed_dim=32, hidden_dim=32, num_layers=2, num_components=3)).eval()


def _latents(batch, length, seed=1):
    return torch.tanh(torch.randn(batch, length, D, generator=torch.Generator().manual_seed(seed)))


@pytest.mark.parametrize("make", [_transformer, _lstm])
def test_prior_shapes(make):
    prior = make()
    z = _latents(3, 10)
    assert prior.log_prob(z).shape == (3, 10)
    out = prior.sample(z[:, :4], horizon=7, generator=torch.Generator().manual_seed(0))
    assert out.shape == (3, 7, D) and (out.abs() < 1).all()


@pytest.mark.parametrize("make", [_transformer, _lstm])
def test_prior_is_causal(make):
    """Changing z_t never changes the predictions for steps <= t (the prediction of step t uses z_<t)."""
    prior = make()
    z = _latents(2, 12)
    changed = z.clone()
    changed[:, 7] = -changed[:, 7]
    with torch.no_grad():
        a, b = prior.next_step_mixture(z), prior.next_step_mixture(changed)
    for part_a, part_b in zip(a, b):
        assert torch.equal(part_a[:, :8], part_b[:, :8])
        assert not torch.allclose(part_a[:, 8:], part_b[:, 8:])


def test_transformer_cached_sampling_matches_full_forward():
    """Each step's mixture from the key-value cache equals a full teacher-forced pass over the sequence."""
    prior = _transformer(max_len=16)
    context = _latents(2, 3)
    with torch.no_grad():
        mix, state = prior._start(context)
        seq = context
        for _ in range(9):
            full = prior.next_step_mixture(torch.cat([seq, torch.zeros(2, 1, D)], dim=1))
            for cached, reference in zip(mix, full):
                assert torch.allclose(cached, reference[:, -1], atol=1e-5)
            z_new = gmm.sample(mix, generator=torch.Generator().manual_seed(seq.shape[1]))
            seq = torch.cat([seq, z_new[:, None]], dim=1)
            mix, state = prior._advance(z_new, state)


def test_transformer_samples_beyond_window_and_scores_long_sequences():
    prior = _transformer(max_len=8)
    out = prior.sample(_latents(2, 5), horizon=30, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 30, D) and torch.isfinite(out).all()
    z = _latents(2, 29)
    long_lp = prior.log_prob(z)
    assert long_lp.shape == (2, 29) and torch.isfinite(long_lp).all()
    assert torch.allclose(long_lp[:, :8], prior.log_prob(z[:, :8]), atol=1e-5)  # first window as a short sequence


@pytest.mark.parametrize("make", [_transformer, _lstm])
def test_prior_sampling_is_reproducible_with_a_generator(make):
    prior = make()
    context = _latents(4, 2)
    a = prior.sample(context, 12, temperature=1.0, generator=torch.Generator().manual_seed(7))
    b = prior.sample(context, 12, temperature=1.0, generator=torch.Generator().manual_seed(7))
    c = prior.sample(context, 12, temperature=1.0, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_prior_deterministic_mode_follows_most_likely_component_mean():
    prior = _transformer()
    context = _latents(2, 3)
    out = prior.sample(context, 1, temperature=0.0)
    with torch.no_grad():
        mix = prior.next_step_mixture(torch.cat([context, torch.zeros(2, 1, D)], dim=1))
    best = mix.logits[:, -1].argmax(-1)
    expected = torch.tanh(mix.means[torch.arange(2), -1, best])
    assert torch.allclose(out[:, 0], expected, atol=1e-5)
    again = prior.sample(context, 5, temperature=0.0, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, prior.sample(context, 5, temperature=0.0, generator=torch.Generator().manual_seed(4)))


def test_prior_rejects_bad_latents():
    prior = _transformer()
    with pytest.raises(ValueError, match=r"context must have shape \[B, T, 6\]"):
        prior.sample(torch.zeros(2, 3, D + 1), 4)
    bad = _latents(1, 3)
    bad[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        prior.log_prob(bad)


def test_load_prior_round_trip_and_latent_size_check(tmp_path):
    prior = _transformer()
    save_torch(tmp_path / "prior.pt", prior_checkpoint(prior, "transformer"))
    loaded = load_prior(tmp_path)
    z = _latents(2, 6)
    assert torch.equal(loaded.log_prob(z), prior.log_prob(z).detach())
    with pytest.raises(ValueError, match="latent size 6.*latent size 32"):
        load_prior(tmp_path, expect_latent_dim=32)


def test_dataset_prior_replays_demonstration_snippets():
    clips = [np.tanh(np.random.default_rng(i).normal(size=(40 + 10 * i, D))).astype(np.float32) for i in range(3)]
    prior = DatasetPrior(clips)
    out = prior.sample(torch.zeros(5, 1, D), 6, generator=torch.Generator().manual_seed(0)).numpy()
    for snippet in out:  # every snippet is a run of consecutive frames of one demonstration
        assert any(np.allclose(c[s:s + 6], snippet) for c in clips for s in range(len(c) - 5))
    context = torch.as_tensor(clips[1][10:13])[None]
    nearest = prior.sample(context, 4, temperature=0.0)
    assert torch.allclose(nearest[0], torch.as_tensor(clips[1][13:17]))  # continues after the matched frame
    with pytest.raises(PriorCapabilityError, match="no density"):
        prior.log_prob(torch.zeros(1, 3, D))
