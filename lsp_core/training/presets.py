"""Presets for the demonstration models (docs/DESIGN.md: a preset changes values, never code paths).

One preset module per stage: this one (VAE and prior), :mod:`lsp_core.lowlevel.presets` (V-MPO) and
:mod:`lsp_core.highlevel.presets` (high-level SAC, transfer tasks, planning). :data:`PRESET_NAMES` is the
list all of them draw from (a stage offers a subset; :func:`check_preset` names what it offers).

``paper``: the paper's values (App. C.1, C.2) -- all config defaults.
``tiny``: small windows, batches and update counts (and a narrower prior) so that the VAE and the
prior train in a few minutes on 2 CPU cores; the same classes and loops run.
"""
from __future__ import annotations

from lsp_core.preset_names import PRESET_NAMES, STAGE_PRESETS  # noqa: F401  (re-exported)

import dataclasses
from dataclasses import dataclass

from lsp_core.models.lstm_prior import LSTMPriorConfig
from lsp_core.models.prior import TransformerPriorConfig
from lsp_core.models.vae import VAEConfig
from lsp_core.training.prior_trainer import PriorTrainConfig
from lsp_core.training.vae_trainer import VAETrainConfig

PRESETS = STAGE_PRESETS["models"]  # what the demonstration models offer


def check_preset(name: str, offered: tuple[str, ...], stage: str) -> str:
    """``name`` if ``stage`` offers it, else ValueError naming the stage's choices."""
    unknown = [n for n in offered if n not in PRESET_NAMES]
    if unknown:
        raise ValueError(f"{stage} presets {unknown} are not in the shared list {PRESET_NAMES}")
    if name not in offered:
        raise ValueError(f"unknown {stage} preset {name!r}; choose one of {', '.join(offered)}")
    return name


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
    check_preset(name, PRESETS, "VAE/prior")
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
    raise AssertionError(name)  # unreachable: check_preset refused it
