"""The VAE's KL term (Sec. 2.2 ELBO, App. C.1 weight 0.2) for both reductions over latent dimensions, against
numbers computed by hand from a VAE whose posterior is pinned: the stats layer's weights are zeroed, so every frame's
q(u|x) = N(mu, std^2) comes from its bias alone."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lsp_core.models.vae import VAE, VAEConfig
from lsp_core.training.data import WindowBatch
from lsp_core.training.vae_trainer import VAETrainConfig, kl_per_frame, vae_batch_loss

torch.set_num_threads(1)


def test_kl_per_frame_by_hand():
    # dim 1: mu 1, std 1 -> 0.5 (1 + 1 - 1) - log 1 = 0.5; dim 2: mu 0, std 0.5 -> 0.5 (0.25 - 1) - log 0.5 = 0.318147
    mu, std = torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.5]])
    second = 0.5 * (0.25 - 1.0) + math.log(2.0)
    assert float(kl_per_frame(mu, std, "sum")[0]) == pytest.approx(0.5 + second, abs=1e-6)
    assert float(kl_per_frame(mu, std, "mean")[0]) == pytest.approx((0.5 + second) / 2, abs=1e-6)
    with pytest.raises(ValueError, match="kl_reduction"):
        VAETrainConfig(kl_reduction="max")


def test_default_is_the_released_balance_kl_mean_with_weight_0_2():
    cfg = VAETrainConfig()
    assert (cfg.kl_reduction, cfg.kl_weight, cfg.recon_form) == ("mean", 0.2, "element_mean")
    with pytest.raises(ValueError, match="recon_form"):
        VAETrainConfig(recon_form="sum")


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_batch_loss_adds_0_2_times_the_hand_computed_kl(small_store, reduction):
    cfg = VAEConfig(channels=8, num_res_blocks=1)
    mean, std = small_store.feature_stats
    vae = VAE(cfg, mean, std)
    D = cfg.latent_dim
    mu = np.linspace(-1.0, 1.0, D)
    raw = np.linspace(-2.0, 1.0, D)                                   # pre-softplus log-std
    log_std = cfg.min_log_std + np.log1p(np.exp(raw - cfg.min_log_std))  # the encoder's floor, by hand
    with torch.no_grad():
        vae.to_stats.weight.zero_()
        vae.to_stats.bias.copy_(torch.as_tensor(np.concatenate([mu, raw]), dtype=torch.float32))
    per_dim = 0.5 * (mu ** 2 + np.exp(2 * log_std) - 1.0) - log_std
    expected = per_dim.sum() if reduction == "sum" else per_dim.mean()
    x = torch.as_tensor(small_store.features(small_store.ids()[0])[:24], dtype=torch.float32)[None].repeat(2, 1, 1)
    mask = torch.ones(2, 24)
    mask[1, 20:] = 0.0                                                # padded frames do not count
    batch = WindowBatch({"x": x}, mask, ["a", "b"], [0, 0])
    loss, metrics = vae_batch_loss(vae, batch, 0.2, torch.Generator().manual_seed(0), kl_reduction=reduction)
    assert float(metrics["vae/kl"]) == pytest.approx(expected, rel=1e-5)
    assert loss.item() == pytest.approx(float(metrics["vae/recons"]) + 0.2 * expected, rel=1e-5, abs=1e-6)
    if reduction == "sum":                                            # the two readings differ by a factor of D = 32
        assert expected == pytest.approx(D * per_dim.mean())


def _pinned_vae(store, active: int, cfg=None):
    """A VAE whose posterior is its stats bias alone: the first ``active`` dims at mu 1, std 1 (KL 0.5 nats each),
    the rest at mu 0, std 1 (KL 0)."""
    cfg = cfg or VAEConfig(channels=8, num_res_blocks=1)
    mean, std = store.feature_stats
    vae = VAE(cfg, mean, std)
    D = cfg.latent_dim
    mu = np.zeros(D)
    mu[:active] = 1.0
    raw = np.full(D, cfg.min_log_std + np.log(np.expm1(-cfg.min_log_std)))  # softplus floor inverted: log std = 0
    with torch.no_grad():
        vae.to_stats.weight.zero_()
        vae.to_stats.bias.copy_(torch.as_tensor(np.concatenate([mu, raw]), dtype=torch.float32))
    return vae


@pytest.mark.parametrize("active", [0, 5, 32])
def test_heldout_diagnostics_count_active_dims_by_hand(small_store, active):
    from lsp_core.training.vae_trainer import evaluate_vae_windows

    vae = _pinned_vae(small_store, active)
    x = torch.as_tensor(small_store.features(small_store.ids()[0])[:24], dtype=torch.float32)[None].repeat(2, 1, 1)
    mask = torch.ones(2, 24)
    mask[1, 18:] = 0.0
    out = evaluate_vae_windows(vae, [WindowBatch({"x": x}, mask, ["a", "b"], [0, 0])], 0.2)
    assert out["vae_valid/active_dims"] == active
    assert out["vae_valid/kl_per_frame"] == pytest.approx(0.5 * active, abs=1e-4)
    assert out["vae_valid/mean_abs_latent"] == pytest.approx(active * math.tanh(1.0) / 32, abs=1e-5)
    # both joint errors are reported under their own names; the reference-root one never integrates velocities
    assert out["vae_valid/joint_error_ref_root_cm"] > 0 and out["vae_valid/joint_error_decoded_root_cm"] > 0


def test_eval_vae_reports_active_dims_by_hand(small_store):
    from lsp_core.training.eval import evaluate_vae

    out = evaluate_vae(_pinned_vae(small_store, 7), small_store, window=32)
    assert (out["active_dims"], out["latent_dims"]) == (7, 32)
    assert out["kl_per_frame"] == pytest.approx(3.5, abs=1e-3)
    assert out["mean_abs_latent"] == pytest.approx(7 * math.tanh(1.0) / 32, abs=1e-5)


def test_latent_spread_by_hand():
    from lsp_core.training.eval import latent_spread

    sampled = torch.zeros(2, 3, 2)
    sampled[0, :, 0] = torch.tensor([1.0, -1.0, 1.0])
    sampled[1, :, 0] = torch.tensor([-1.0, 1.0, -1.0])               # dim 0: std of six +-1 values
    real = [torch.tensor([[2.0, 0.5], [-2.0, -0.5]]), torch.tensor([[2.0, 0.5], [-2.0, -0.5]])]
    out = latent_spread(sampled, real)
    s_std, r_std = torch.tensor([1.0, -1.0] * 3).std().item(), torch.tensor([2.0, -2.0] * 2).std().item()
    assert out["sample_std_per_dim"][0] == pytest.approx(s_std, abs=1e-4) and out["sample_std_per_dim"][1] == 0.0
    assert out["spread_ratio_max"] == pytest.approx(s_std / r_std, rel=1e-4) and out["spread_ratio_min"] == 0.0
