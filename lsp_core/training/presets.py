"""Presets for the demonstration models (docs/DESIGN.md: a preset changes values, never code paths).

``paper``: the paper's values (App. C.1, C.2) -- all config defaults.
``tiny``: small windows, batches and update counts (and a narrower prior) so that the VAE and the
prior train in a few minutes on 2 CPU cores; the same classes and loops run.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from lsp_core.models.lstm_prior import LSTMPriorConfig
from lsp_core.models.prior import TransformerPriorConfig
from lsp_core.models.vae import VAEConfig
from lsp_core.training.prior_trainer import PriorTrainConfig
from lsp_core.training.vae_trainer import VAETrainConfig

PRESETS = ("paper", "tiny")


@dataclass(frozen=True)
class Preset:
    vae: VAEConfig
    vae_train: VAETrainConfig
    prior: TransformerPriorConfig
    prior_train: PriorTrainConfig

    def gaussian_prior(self) -> TransformerPriorConfig:
        """The single-Gaussian baseline: the same Transformer with a 1-component head."""
        return dataclasses.replace(self.prior, num_components=1)

    def lstm_prior(self) -> LSTMPriorConfig:
        """The LSTM baseline sized like the Transformer (App. "LSTM and non-parametric prior")."""
        return LSTMPriorConfig(latent_dim=self.prior.latent_dim, embed_dim=self.prior.embed_dim,
                               hidden_dim=self.prior.embed_dim, num_components=self.prior.num_components)


def get_preset(name: str) -> Preset:
    if name == "paper":
        return Preset(VAEConfig(), VAETrainConfig(), TransformerPriorConfig(), PriorTrainConfig())
    if name == "tiny":
        return Preset(
            VAEConfig(),  # the App. C.1 network is small; its cost is the kinematic loss, so keep it whole
            # lr 1e-3 instead of 3e-4: measured 4.9 cm vs 5.6 cm held-out pose error after 2000 updates
            VAETrainConfig(window=64, batch_size=32, steps=2000, lr=1e-3, log_every=50, checkpoint_every=500),
            TransformerPriorConfig(embed_dim=128, num_blocks=2, mlp_hidden=128, max_len=32),
            # entropy weight 0.02, not 0.2: with a real (reparameterised) entropy gradient, 0.2 makes the mixture put
            # ~90% of its weight on near-uniform components (measured on the tiny latents, 1000 updates: held-out
            # NLL GMM-8 -23.4 vs Gaussian -23.4 at 0.2; -25.6 vs -23.6 at 0.02; -25.8 vs -23.6 at 0)
            PriorTrainConfig(window=32, batch_size=32, steps=2000, lr=1e-3, entropy_weight=0.02, log_every=50,
                             checkpoint_every=500),
        )
    raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
