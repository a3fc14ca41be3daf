"""Convolutional VAE over demonstration features (paper Section 2.2, App. C.1).

Encoder and decoder are residual 1-D conv nets (Jukebox-style): kernel 3, 64 channels, 4 residual
blocks, a 32-d latent per frame (no temporal down-sampling). The encoder ends in a 32-channel
convolution from which a 1x1 convolution predicts the mean ``mu`` and standard deviation ``std`` of
q(u|x) = N(mu, std^2), KL-regularised towards N(0, 1). The latent state is ``z = tanh(u)`` (App. C.2:
"tanh activations to encoded states"); ``lsp encode`` stores ``mu`` and ``std`` (pre-tanh), so the
latent of a frame is ``tanh(mu)`` and a posterior sample is ``tanh(mu + std * eps)``.
The decoder mirrors the encoder, its last layer a transposed convolution, then an output convolution
back to the F = 177 features of :mod:`lsp_core.body.features` (normalised by the store's feature stats).

Shapes: B batch, T frames, F features, D latent dims.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn

from lsp_core.body import features as feats


@dataclass(frozen=True)
class VAEConfig:
    """VAE architecture (App. C.1)."""

    num_features: int = feats.NUM_FEATURES  # App. A / C.1 inputs: X/Y velocity, Z, orientation, joint rotations
    channels: int = 64  # App. C.1: "64 output channels"
    kernel_size: int = 3  # App. C.1: "kernel size of 3"
    num_res_blocks: int = 4  # App. C.1: "4 residual blocks"
    latent_dim: int = 32  # App. C.1: "32 output channels"
    min_log_std: float = -8.0  # numerical floor on the posterior log-std

    def __post_init__(self) -> None:
        for name in ("num_features", "channels", "num_res_blocks", "latent_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"VAEConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"VAEConfig.kernel_size must be odd and >= 1, got {self.kernel_size}")

    @property
    def encoder_half_width(self) -> int:
        """k such that the latent of frame t sees frames t-k..t+k (the 2k+1 window of Section 2.3)."""
        return (self.kernel_size // 2) * (self.num_res_blocks + 2)


def _conv(cin: int, cout: int, kernel: int) -> nn.Conv1d:
    return nn.Conv1d(cin, cout, kernel, padding=kernel // 2, padding_mode="replicate")


class ResBlock(nn.Module):
    """x + conv1x1(relu(conv_k(relu(x)))) over [B, C, T]."""

    def __init__(self, channels: int, kernel: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.ReLU(), _conv(channels, channels, kernel), nn.ReLU(), nn.Conv1d(channels, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class VAE(nn.Module):
    """Per-frame conv VAE; inputs and outputs are un-normalised features [B, T, F]."""

    def __init__(self, cfg: VAEConfig = VAEConfig(), feature_mean=None, feature_std=None) -> None:
        super().__init__()
        self.cfg = cfg
        c, k, d = cfg.channels, cfg.kernel_size, cfg.latent_dim
        blocks = [ResBlock(c, k) for _ in range(cfg.num_res_blocks)]
        self.encoder = nn.Sequential(_conv(cfg.num_features, c, k), *blocks, _conv(c, d, k))
        self.to_stats = nn.Conv1d(d, 2 * d, 1)
        self.decoder = nn.Sequential(
            _conv(d, c, k), *[ResBlock(c, k) for _ in range(cfg.num_res_blocks)],
            nn.ConvTranspose1d(c, c, k, padding=k // 2), nn.ReLU(), _conv(c, cfg.num_features, k))
        mean = torch.zeros(cfg.num_features) if feature_mean is None else torch.as_tensor(feature_mean, dtype=torch.float32)
        std = torch.ones(cfg.num_features) if feature_std is None else torch.as_tensor(feature_std, dtype=torch.float32)
        self.register_buffer("feature_mean", mean.clone())
        self.register_buffer("feature_std", std.clone())

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    def _check_features(self, x: torch.Tensor) -> None:
        if x.dim() != 3 or x.shape[-1] != self.cfg.num_features:
            raise ValueError(f"features must have shape [B, T, {self.cfg.num_features}], got {tuple(x.shape)}")

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features [B,T,F] -> (mu, std) [B,T,D] of q(u|x), pre-tanh."""
        self._check_features(x)
        h = (x - self.feature_mean) / self.feature_std
        stats = self.to_stats(self.encoder(h.transpose(1, 2))).transpose(1, 2)
        mu, raw_log_std = stats.chunk(2, dim=-1)
        log_std = self.cfg.min_log_std + nn.functional.softplus(raw_log_std - self.cfg.min_log_std)
        return mu, log_std.exp()

    def decode_normalised(self, z: torch.Tensor) -> torch.Tensor:
        """Latents z [B,T,D] in (-1,1) -> normalised features [B,T,F]."""
        if z.dim() != 3 or z.shape[-1] != self.latent_dim:
            raise ValueError(f"latents must have shape [B, T, {self.latent_dim}], got {tuple(z.shape)}")
        return self.decoder(z.transpose(1, 2)).transpose(1, 2)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents z [B,T,D] (squashed, as the prior samples them) -> un-normalised features [B,T,F]."""
        return self.decode_normalised(z) * self.feature_std + self.feature_mean

    def decode_qpos(self, z: torch.Tensor, start_xy: torch.Tensor | None = None) -> torch.Tensor:
        """Latents [B,T,D] -> qpos [B,T,63], root X/Y integrated from ``start_xy`` [B,2] (default 0)."""
        return feats.features_to_qpos_torch(self.decode(z), start_xy)

    def decode_root_xy(self, z: torch.Tensor, start_xy: torch.Tensor | None = None) -> torch.Tensor:
        """Latents [B,T,D] -> root X/Y path [B,T,2] (m), integrated from ``start_xy`` (planning, App. "Planning")."""
        vel = self.decode(z)[..., feats.ROOT_VEL]
        xy = torch.cumsum(vel * feats.DT_S, dim=-2) - vel * feats.DT_S
        return xy if start_xy is None else xy + start_xy.unsqueeze(-2)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None):
        """Features [B,T,F] -> (reconstructed features [B,T,F], mu, std); z = tanh(mu + std eps)."""
        mu, std = self.encode(x)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return self.decode(torch.tanh(mu + std * eps)), mu, std


def kl_to_standard_normal(mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, std^2) || N(0, 1)) per element [..., D] (summed by the caller as it needs)."""
    return 0.5 * (mu.square() + std.square() - 1.0) - torch.log(std)


def feature_layout() -> list[str]:
    """The feature names the VAE was trained on; a checkpoint with a different layout is refused."""
    return feats.feature_names()


def vae_checkpoint(model: VAE) -> dict:
    return {"config": asdict(model.cfg), "feature_layout": feature_layout(), "model": model.state_dict()}


def load_vae(run_dir: str | Path, name: str = "vae", expect_latent_dim: int | None = None,
             expect_num_features: int | None = None) -> VAE:
    """Load the VAE of a run directory (``<run_dir>/<name>.pt``, weights_only) in eval mode.

    Refuses a checkpoint whose feature layout differs from :mod:`lsp_core.body.features`, or whose latent
    size / feature count differs from what the caller expects, naming both values.
    """
    from lsp_core.runio import load_torch

    path = Path(run_dir) / f"{name}.pt"
    if not path.exists():
        raise FileNotFoundError(f"no VAE checkpoint at {path} (run `lsp train vae --out {run_dir}`)")
    ckpt = load_torch(path)
    check_vae_checkpoint(ckpt, str(path), expect_latent_dim, expect_num_features)
    model = VAE(VAEConfig(**ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def check_vae_checkpoint(ckpt: dict, where: str, expect_latent_dim: int | None = None,
                         expect_num_features: int | None = None) -> None:
    """Raise ValueError naming both sides when a checkpoint does not fit the data or config."""
    layout = ckpt.get("feature_layout")
    if layout != feature_layout():
        got = "missing" if layout is None else f"{len(layout)} features starting {layout[:3]}"
        raise ValueError(f"VAE checkpoint {where} has feature layout {got}, but lsp_core.body.features has "
                         f"{len(feature_layout())} features starting {feature_layout()[:3]}")
    cfg = ckpt["config"]
    if expect_latent_dim is not None and cfg["latent_dim"] != expect_latent_dim:
        raise ValueError(f"VAE checkpoint {where} has latent size {cfg['latent_dim']}, "
                         f"but the config asks for {expect_latent_dim}")
    if expect_num_features is not None and cfg["num_features"] != expect_num_features:
        raise ValueError(f"VAE checkpoint {where} has {cfg['num_features']} features, but the data has {expect_num_features}")
