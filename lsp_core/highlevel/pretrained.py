"""Loading (or quickly fitting) the frozen VAE and prior that transfer learning builds on (Section 2.2).

``load_models(run_dir)`` reads the run directory written by ``lsp train vae`` / ``lsp train prior``
(``vae.pt``, ``prior.pt``). ``fit_small_models`` trains a small VAE with
:func:`~lsp_core.training.vae_trainer.train_vae`, encodes the clips into the run (``lsp encode``'s
:func:`~lsp_core.training.encode.encode_store`) and trains a small Transformer prior with the real prior trainer
(:func:`~lsp_core.training.prior_trainer.train_prior`: inputs sampled from q, targets tanh(mu), the entropy term;
Sec. 2.2 L_Prior, App. C.2) with the tiny preset's weights, for tests, demos and CPU smoke runs; the models are the
real architectures at reduced widths, trained on real mocap, just briefly.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lsp_core.models.prior import TransformerPriorConfig, load_prior
from lsp_core.models.vae import VAE, VAEConfig, load_vae
from lsp_core.training.prior_trainer import PriorTrainConfig


@dataclass(frozen=True)
class SmallFitConfig:
    """Budget of :func:`fit_small_models` (seconds on 2 cores, not the paper's 100k / 1M steps)."""

    vae_channels: int = 32
    vae_res_blocks: int = 2
    vae_steps: int = 120
    vae_window: int = 64
    vae_batch: int = 16
    # KL over latent dims and pose distances (VAETrainConfig.kl_reduction, recon_form): the released balance, as the
    # documented commands (with the summed KL the short-fit VAE made prior-guided MPC no better than uniform random
    # latents on the planning test: mean closest distance 0.878 vs 0.876 m, kinematic GoToSphere, 64 candidates)
    vae_kl_reduction: str = "mean"
    vae_recon_form: str = "element_mean"
    prior_embed: int = 64
    prior_blocks: int = 2
    prior_steps: int = 300
    prior_window: int = 32
    prior_batch: int = 32
    prior_lr: float = 1e-3
    seed: int = 0


def load_models(run_dir: str | Path, prior_name: str = "prior") -> tuple[VAE, torch.nn.Module]:
    """The frozen (eval-mode) VAE and prior of a run directory; errors name the missing file."""
    return load_frozen(run_dir, run_dir, prior_name)


def load_frozen(vae_run: str | Path, prior_run: str | Path, prior_name: str = "prior") -> tuple[VAE, torch.nn.Module]:
    """The VAE of ``vae_run`` and the prior of ``prior_run``, frozen; the prior must match the VAE's latent size."""
    vae = load_vae(vae_run)
    prior = load_prior(prior_run, prior_name, expect_latent_dim=vae.latent_dim)
    for model in (vae, prior):
        model.requires_grad_(False)
    return vae, prior


@torch.no_grad()
def encode_clips(vae: VAE, store, split: str = "train") -> list[np.ndarray]:
    """Latents z = tanh(mu) [T, D] of every clip of ``split`` (what ``lsp encode`` stores, squashed)."""
    out = []
    for clip_id in store.ids(split=split):
        mu, _ = vae.encode(torch.as_tensor(store.features(clip_id), dtype=torch.float32)[None])
        out.append(torch.tanh(mu[0]).numpy())
    return out


def small_prior_configs(cfg: SmallFitConfig, latent_dim: int) -> tuple[TransformerPriorConfig, PriorTrainConfig]:
    """The small Transformer and its training config: the tiny preset's loss weights (entropy weight) with the fit's
    window, batch, steps, learning rate and seed, and a 10-update warm-up (as the small VAE fit: a few hundred updates)."""
    import dataclasses

    from lsp_core.training.presets import get_preset

    model = TransformerPriorConfig(latent_dim=latent_dim, embed_dim=cfg.prior_embed, num_blocks=cfg.prior_blocks,
                                   mlp_hidden=cfg.prior_embed, max_len=max(cfg.prior_window, 2))
    train = dataclasses.replace(get_preset("tiny").prior_train, window=cfg.prior_window, batch_size=cfg.prior_batch,
                                steps=cfg.prior_steps, lr=cfg.prior_lr, seed=cfg.seed, warmup_steps=10,
                                checkpoint_every=cfg.prior_steps,
                                log_every=max(1, cfg.prior_steps // 4))
    return model, train


def fit_small_models(store, run_dir: str | Path, cfg: SmallFitConfig = SmallFitConfig(), log=print):
    """Train a small VAE and prior on ``store`` into ``run_dir`` (vae.pt, prior.pt); returns (vae, prior).

    Reuses both checkpoints when they already exist, so callers can share one fit.
    """
    from lsp_core.training.encode import encode_store
    from lsp_core.training.prior_trainer import train_prior
    from lsp_core.training.vae_trainer import VAETrainConfig, train_vae

    run_dir = Path(run_dir)
    if (run_dir / "vae.pt").exists() and (run_dir / "prior.pt").exists():
        return load_models(run_dir)
    torch.manual_seed(cfg.seed)
    train_vae(run_dir, store, VAEConfig(channels=cfg.vae_channels, num_res_blocks=cfg.vae_res_blocks),
              VAETrainConfig(window=cfg.vae_window, batch_size=cfg.vae_batch, steps=cfg.vae_steps, seed=cfg.seed,
                             warmup_steps=10, lr=1e-3, checkpoint_every=cfg.vae_steps,
                             kl_reduction=cfg.vae_kl_reduction, recon_form=cfg.vae_recon_form),
              progress=False, log=log)
    vae = load_vae(run_dir)
    encode_store(vae, store, run_dir, progress=False)
    model_cfg, train_cfg = small_prior_configs(cfg, vae.latent_dim)
    train_prior(run_dir, store.with_latents(run_dir), "transformer", model_cfg, train_cfg, progress=False, log=log)
    return load_models(run_dir)


def load_or_fit(vae_run, prior_run, store_dir, fit_dir) -> tuple[VAE, torch.nn.Module, str]:
    """The VAE / prior of earlier runs when both exist, else a small fit on ``store_dir`` into ``fit_dir``."""
    if vae_run and prior_run and (Path(prior_run) / "prior.pt").exists():
        vae, prior = load_frozen(vae_run, prior_run)
        return vae, prior, f"runs {vae_run}, {prior_run}"
    if not store_dir:
        raise ValueError("no trained VAE/prior runs and no clip store to fit small ones on")
    from lsp_core.mocap import ClipStore

    vae, prior = fit_small_models(ClipStore(store_dir), fit_dir, log=lambda m: None)
    return vae, prior, f"small fit in {fit_dir}"
