"""Tanh-squashed diagonal Gaussian mixture head of the latent space prior (paper Section 2.2, App. C.2).

The prior predicts, per step, logits of K mixture weights and a mean and standard deviation per
component over the pre-squash latent ``u`` (D dims); the latent itself is ``z = tanh(u)`` (App. C.2:
"we apply tanh activations to encoded states and sequence model outputs"). Densities over ``z``
include the change-of-variables correction ``log p(z) = log p(u) - sum_d log(1 - tanh(u_d)^2)``.

Shapes: ``...`` leading batch dims (B batch, T time), K components, D latent dims.
Temperatures (used by exploration and planning, App. "Planning with latent space priors"):
``temperature`` multiplies component standard deviations; ``mixture_temperature`` divides the
mixture logits (higher = more uniform component choice). A temperature of 0 is the deterministic
mode: the mean of the most likely component, squashed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

_LOG_2PI = math.log(2.0 * math.pi)
_Z_LIMIT = 1.0 - 1e-6  # z is clamped into (-1, 1) before atanh


@dataclass(frozen=True)
class GMMHeadConfig:
    """Output layer of the prior (App. C.2: "mean and standard deviation for each of the 8 mixture
    components as well as logits for mixture weights")."""

    num_components: int = 8  # App. C.2; 1 gives the single-Gaussian baseline
    latent_dim: int = 32  # App. C.1: 32-d latent
    min_log_std: float = -7.0  # numerical floor on component log standard deviations
    max_log_std: float = 2.0  # numerical ceiling

    def __post_init__(self) -> None:
        if self.num_components < 1:
            raise ValueError(f"GMMHeadConfig.num_components must be >= 1, got {self.num_components}")
        if self.latent_dim < 1:
            raise ValueError(f"GMMHeadConfig.latent_dim must be >= 1, got {self.latent_dim}")
        if not self.min_log_std < self.max_log_std:
            raise ValueError(f"GMMHeadConfig.min_log_std ({self.min_log_std}) must be < max_log_std ({self.max_log_std})")

    @property
    def raw_size(self) -> int:
        """Width of the linear layer feeding :func:`split_raw`: K logits + K*D means + K*D log-stds."""
        return self.num_components * (1 + 2 * self.latent_dim)


class Mixture(NamedTuple):
    """Parameters of a diagonal Gaussian mixture over the pre-squash latent u."""

    logits: torch.Tensor  # [..., K]
    means: torch.Tensor  # [..., K, D]
    log_stds: torch.Tensor  # [..., K, D]


def split_raw(raw: torch.Tensor, cfg: GMMHeadConfig) -> Mixture:
    """Cut a raw head output [..., K*(1+2D)] into a :class:`Mixture`; log-stds are soft-bounded."""
    k, d = cfg.num_components, cfg.latent_dim
    if raw.shape[-1] != cfg.raw_size:
        raise ValueError(f"raw head output has last size {raw.shape[-1]}, expected {cfg.raw_size} (K={k}, D={d})")
    logits = raw[..., :k]
    means = raw[..., k:k + k * d].unflatten(-1, (k, d))
    raw_log_std = raw[..., k + k * d:].unflatten(-1, (k, d))
    span = cfg.max_log_std - cfg.min_log_std
    log_stds = cfg.min_log_std + span * torch.sigmoid(raw_log_std * (4.0 / span) + _sigmoid_offset(cfg))
    return Mixture(logits, means, log_stds)


def _sigmoid_offset(cfg: GMMHeadConfig) -> float:
    """Offset so that a raw value of 0 maps to log-std 0 (std 1) when 0 lies inside the bounds."""
    frac = (0.0 - cfg.min_log_std) / (cfg.max_log_std - cfg.min_log_std)
    frac = min(max(frac, 1e-3), 1 - 1e-3)
    return math.log(frac / (1.0 - frac))


def gmm_log_prob(mix: Mixture, u: torch.Tensor) -> torch.Tensor:
    """log p(u) of the unsquashed mixture; u [..., D] -> [...]."""
    diff = (u.unsqueeze(-2) - mix.means) * torch.exp(-mix.log_stds)  # [..., K, D]
    comp = -0.5 * (diff.square() + _LOG_2PI).sum(-1) - mix.log_stds.sum(-1)  # [..., K]
    return torch.logsumexp(F.log_softmax(mix.logits, dim=-1) + comp, dim=-1)


def tanh_log_det(u: torch.Tensor) -> torch.Tensor:
    """sum_d log(1 - tanh(u_d)^2), computed stably as 2 (log 2 - u - softplus(-2u)); [..., D] -> [...]."""
    return (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)


def squashed_log_prob(mix: Mixture, z: torch.Tensor) -> torch.Tensor:
    """log p(z) for z = tanh(u), u ~ mixture; z [..., D] in (-1, 1) -> [...]."""
    u = torch.atanh(z.clamp(-_Z_LIMIT, _Z_LIMIT))
    return gmm_log_prob(mix, u) - tanh_log_det(u)


def entropy_estimate(mix: Mixture, generator: torch.Generator | None = None, squash: bool = True) -> torch.Tensor:
    """Reparameterised one-sample estimate of the entropy H of the (squashed) mixture; -> [...].

    H = -sum_k pi_k E_eps[log p(f(mu_k + sigma_k eps))]: the component expectation is exact (weights
    pi_k carry the gradient to the logits) and each component is sampled by reparameterisation, so
    the gradient is that of the true entropy (App. C.2's entropy term; a detached sample would give
    zero expected gradient). The mixture's density at the K samples is :func:`_log_prob_at_samples`.
    """
    eps = torch.randn(mix.means.shape, generator=generator, device=mix.means.device, dtype=mix.means.dtype)
    u_k = mix.means + torch.exp(mix.log_stds) * eps  # [..., K, D], one sample per component
    log_p = _log_prob_at_samples(mix, u_k)  # [..., K]: log density of the whole mixture at each sample
    if squash:
        log_p = log_p - tanh_log_det(u_k)
    return -(torch.softmax(mix.logits, dim=-1) * log_p).sum(-1)


def _log_prob_at_samples(mix: Mixture, u: torch.Tensor) -> torch.Tensor:
    """log p(u_j) of the unsquashed mixture at K points per row, u [..., K, D] -> [..., K].

    The same value as ``gmm_log_prob`` on the mixture broadcast against each point, without its [..., K, K, D]
    intermediates (the entropy term's cost in prior training): the K x K Mahalanobis terms
    sum_d w_kd (u_jd - m_kd)^2 = u^2 w^T - 2 u (m w)^T + sum_d m^2 w, with w = sigma^-2, are two matrix products.
    They are computed in float64, where the expansion's cancellation (terms of order w |u|^2, w up to
    exp(-2 min_log_std) ~ 1e6) stays below 1e-7; the result is returned in the mixture's dtype.
    """
    u64, m64, log_s64 = u.double(), mix.means.double(), mix.log_stds.double()
    w = torch.exp(-2.0 * log_s64)  # [..., K, D]
    quad = (torch.einsum("...jd,...kd->...jk", u64.square(), w) - 2.0 * torch.einsum("...jd,...kd->...jk", u64, m64 * w)
            + (m64.square() * w).sum(-1).unsqueeze(-2))  # [..., K(points j), K(components k)]
    comp = (-0.5 * quad - log_s64.sum(-1).unsqueeze(-2)).to(u.dtype) - 0.5 * u.shape[-1] * _LOG_2PI
    return torch.logsumexp(F.log_softmax(mix.logits, dim=-1).unsqueeze(-2) + comp, dim=-1)


def sample_unsquashed(mix: Mixture, temperature: float = 1.0, mixture_temperature: float = 1.0,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw u [..., D]: component from softmax(logits / mixture_temperature), then N(mu, (temperature*sigma)^2).

    temperature 0: the mean of the most likely component (deterministic mode for options);
    mixture_temperature 0: the most likely component, its noise still scaled by temperature.
    """
    if temperature < 0 or mixture_temperature < 0:
        raise ValueError(f"temperatures must be >= 0, got temperature={temperature}, "
                         f"mixture_temperature={mixture_temperature}")
    if temperature == 0 or mixture_temperature == 0:
        comp = mix.logits.argmax(-1)
    else:
        probs = torch.softmax(mix.logits / mixture_temperature, dim=-1)
        flat = probs.reshape(-1, probs.shape[-1])
        comp = torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])
    index = comp[..., None, None].expand(*comp.shape, 1, mix.means.shape[-1])
    mean = mix.means.gather(-2, index).squeeze(-2)
    if temperature == 0:
        return mean
    std = torch.exp(mix.log_stds.gather(-2, index).squeeze(-2))
    eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    return mean + temperature * std * eps


def sample(mix: Mixture, temperature: float = 1.0, mixture_temperature: float = 1.0,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw z = tanh(u) [..., D] (see :func:`sample_unsquashed`)."""
    return torch.tanh(sample_unsquashed(mix, temperature, mixture_temperature, generator))


def sample_raw(raw: torch.Tensor, cfg: GMMHeadConfig, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """``sample(split_raw(raw, cfg), ...)`` for a raw head output [B, K*(1+2D)]: the same draws from ``generator``
    and the same bits (the same element-wise arithmetic), in about half the kernels: the chosen component's mean
    and raw log-std are gathered in one op and only they are bounded (the fast sampler's per-step head)."""
    if temperature < 0 or mixture_temperature < 0:
        raise ValueError(f"temperatures must be >= 0, got temperature={temperature}, "
                         f"mixture_temperature={mixture_temperature}")
    k, d = cfg.num_components, cfg.latent_dim
    logits = raw[:, :k]
    if temperature == 0 or mixture_temperature == 0:
        comp = logits.argmax(-1)
    else:
        comp = torch.multinomial(torch.softmax(logits / mixture_temperature, dim=-1), 1, generator=generator)[:, 0]
    index = comp.view(-1, 1, 1, 1).expand(-1, 2, 1, d)
    chosen = raw[:, k:].view(-1, 2, k, d).gather(2, index)[:, :, 0]  # [B,2,D]: mean, raw log-std
    mean = chosen[:, 0]
    if temperature == 0:
        return torch.tanh(mean)
    span = cfg.max_log_std - cfg.min_log_std
    std = torch.exp(cfg.min_log_std + span * torch.sigmoid(chosen[:, 1] * (4.0 / span) + _sigmoid_offset(cfg)))
    eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    return torch.tanh(mean + temperature * std * eps)
