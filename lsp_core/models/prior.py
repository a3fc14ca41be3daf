"""Latent space priors: the shared interface and the causal Transformer (paper Section 2.2, App. C.2).

A prior models latent sequences auto-regressively, p(z) = prod_t pi_0(z_t | z_<t). Every prior
downstream code uses (explore, regularize, options, planning; Sec. 3) offers:

- ``sample(context [B,c,D], horizon, temperature, mixture_temperature, generator) -> [B,h,D]``;
  ``temperature=0`` is the deterministic mode (mean of the most likely component, App. C.4 options);
- ``log_prob(z [B,T,D]) -> [B,T]``: log pi_0(z_t | z_<t), the first step conditioned on nothing.

Sequence priors (Transformer here, LSTM in ``lstm_prior``) share the sampling loop of
:class:`SequencePrior` and predict with the tanh-squashed mixture of ``gmm``. A learned start token
stands for "no earlier latents", so a training window, a sampling context and a re-anchored sampling
window all look alike to the model.

The Transformer (App. C.2): inputs mapped to 256-d embeddings plus learned positions; 4 blocks of
single-head dense causal attention followed by layer norm, a 2-layer GELU MLP and another layer
norm (post-norm, as the appendix words it). The sampler keeps a key-value cache, so each new latent
costs one token's forward pass (a 1024 x 64 plan query must be compute-bound; docs/results.md). When a
sequence would exceed ``max_len`` the window is re-anchored: the start token plus the newest
``max_len // 2`` latents are re-encoded once, then caching resumes.
"""
from __future__ import annotations

import abc
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from lsp_core.models import gmm


class PriorCapabilityError(RuntimeError):
    """Raised when a prior cannot do what is asked (e.g. the dataset prior has no density)."""


class LatentPrior(abc.ABC):
    """The interface every prior implements; call ``sample`` and ``log_prob`` in any order."""

    latent_dim: int

    @abc.abstractmethod
    def sample(self, context: torch.Tensor, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Continue ``context`` [B,c,D] (c may be 0) by ``horizon`` latents -> [B,horizon,D]."""

    @abc.abstractmethod
    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        """log pi_0(z_t | z_<t) for z [B,T,D] -> [B,T]."""


def check_latents(name: str, z: torch.Tensor, latent_dim: int) -> None:
    """Refuse latents of the wrong rank, size or with non-finite values, naming the argument."""
    if z.dim() != 3 or z.shape[-1] != latent_dim:
        raise ValueError(f"{name} must have shape [B, T, {latent_dim}], got {tuple(z.shape)}")
    if not torch.isfinite(z).all():
        raise ValueError(f"{name} contains NaN or infinite values")


class SequencePrior(nn.Module, LatentPrior):
    """Auto-regressive prior with a tanh-GMM head; subclasses provide the network and its stepping."""

    head_cfg: gmm.GMMHeadConfig

    @abc.abstractmethod
    def next_step_mixture(self, z: torch.Tensor) -> gmm.Mixture:
        """Teacher-forced predictions: for inputs z [B,T,D], the mixture of step t given z_<t, [B,T,...]."""

    @abc.abstractmethod
    def _start(self, context: torch.Tensor) -> tuple[gmm.Mixture, object]:
        """Encode start token + context [B,c,D]; return the mixture for the next step and a state."""

    @abc.abstractmethod
    def _advance(self, z_new: torch.Tensor, state: object) -> tuple[gmm.Mixture, object]:
        """Feed one new latent z_new [B,D]; return the next step's mixture and the new state."""

    @property
    def latent_dim(self) -> int:
        return self.head_cfg.latent_dim

    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        check_latents("z", z, self.latent_dim)
        return gmm.squashed_log_prob(self.next_step_mixture(z), z)

    @torch.no_grad()
    def sample(self, context: torch.Tensor, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        check_latents("context", context, self.latent_dim)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        mix, state = self._start(context)
        out = []
        for step in range(horizon):
            z_next = gmm.sample(mix, temperature, mixture_temperature, generator)
            out.append(z_next)
            if step + 1 < horizon:
                mix, state = self._advance(z_next, state)
        return torch.stack(out, dim=1)


@dataclass(frozen=True)
class TransformerPriorConfig:
    """Causal Transformer prior (App. C.2)."""

    latent_dim: int = 32  # App. C.1
    embed_dim: int = 256  # App. C.2: "256-dimensional embeddings"
    num_blocks: int = 4  # App. C.2: "4 blocks"
    mlp_hidden: int = 256  # App. C.2 two-layer GELU MLP; width as Jukebox's m_mlp=1 (~3.4 MFLOP/latent)
    max_len: int = 64  # App. C.2: windows of length 64
    num_components: int = 8  # App. C.2: 8 mixture components (1 = single Gaussian baseline)
    head: gmm.GMMHeadConfig = field(init=False)

    def __post_init__(self) -> None:
        for name in ("latent_dim", "embed_dim", "num_blocks", "mlp_hidden", "num_components"):
            if getattr(self, name) < 1:
                raise ValueError(f"TransformerPriorConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_len < 2:
            raise ValueError(f"TransformerPriorConfig.max_len must be >= 2, got {self.max_len}")
        object.__setattr__(self, "head", gmm.GMMHeadConfig(self.num_components, self.latent_dim))


class _Block(nn.Module):
    """Single-head causal self-attention -> LayerNorm -> GELU MLP -> LayerNorm (residuals around each)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, kv_buffer: tuple[torch.Tensor, torch.Tensor] | None = None, index: int = 0):
        """Without buffers: causal attention over x [B,T,E]; returns (output, keys and values [B,T,2E]).

        With preallocated buffers (keys, values [B,L,E], separate so each is read contiguously) and one new
        token x [B,1,E] at ``index``: its key and value are written in place and it attends to positions
        0..index; returns (output, buffers). The 1/sqrt(E) scale is applied to the [B,1,index+1] scores.
        """
        qkv = self.qkv(x)
        dim = x.shape[-1]
        q = qkv[..., :dim]
        if kv_buffer is None:
            k, v = qkv[..., dim:2 * dim], qkv[..., 2 * dim:]
            attn = F.scaled_dot_product_attention(q, k, v, is_causal=True)
            kv = qkv[..., dim:]
        else:
            if x.shape[1] != 1:
                raise ValueError("cached attention takes one new token at a time")
            kb, vb = kv_buffer
            kb[:, index] = qkv[:, 0, dim:2 * dim]
            vb[:, index] = qkv[:, 0, 2 * dim:]
            keys, values = kb[:, :index + 1], vb[:, :index + 1]
            scores = torch.bmm(q, keys.transpose(1, 2))  # [B,1,index+1]
            attn = torch.bmm(torch.softmax(scores * dim ** -0.5, dim=-1), values)
            kv = kv_buffer
        x = self.norm1(x + self.proj(attn))
        return self.norm2(x + self.mlp(x)), kv


class TransformerPrior(SequencePrior):
    """pi_0(z_t | z_<t) with a causal Transformer and a tanh-squashed GMM head (App. C.2)."""

    def __init__(self, cfg: TransformerPriorConfig = TransformerPriorConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.head_cfg = cfg.head
        self.embed = nn.Linear(cfg.latent_dim, cfg.embed_dim)
        self.start_token = nn.Parameter(torch.zeros(cfg.embed_dim))
        self.positions = nn.Parameter(torch.randn(cfg.max_len, cfg.embed_dim) * 0.02)
        self.blocks = nn.ModuleList(_Block(cfg.embed_dim, cfg.mlp_hidden) for _ in range(cfg.num_blocks))
        self.out = nn.Linear(cfg.embed_dim, cfg.head.raw_size)
        self.sampler = None  # a FastSampler (configure_sampling); None: the reference sampling path

    def configure_sampling(self, cfg=None) -> "TransformerPrior":
        """Sample through :class:`lsp_core.models.prior_sampler.FastSampler` with ``cfg`` (a SamplerConfig:
        precision, compile, device), or through the reference path when ``cfg`` is None. The sampler copies
        bf16 weights once: call again after changing the weights."""
        from lsp_core.models.prior_sampler import FastSampler

        self.sampler = None if cfg is None else FastSampler(self, cfg)
        return self

    @torch.no_grad()
    def sample(self, context: torch.Tensor, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        if self.sampler is not None:
            return self.sampler.sample(context, horizon, temperature, mixture_temperature, generator)
        return super().sample(context, horizon, temperature, mixture_temperature, generator)

    def _tokens(self, z: torch.Tensor) -> torch.Tensor:
        """[start, z_1..z_{T-1}] embedded with positions: z [B,T,D] -> [B,T,E] (T <= max_len)."""
        start = self.start_token.expand(z.shape[0], 1, -1)
        # contiguous: for a strided input F.linear's kernel (and its last bits) depends on whether the weights
        # require grad; a copy makes a frozen prior and a trained one, and the fast sampler, agree bit for bit
        tokens = torch.cat([start, self.embed(z[:, :-1].contiguous())], dim=1)
        return tokens + self.positions[: tokens.shape[1]]

    def _forward_tokens(self, x: torch.Tensor):
        """Full causal pass over tokens [B,T,E] -> (hidden [B,T,E], per-block (keys, values))."""
        kvs = []
        for block in self.blocks:
            x, kv = block(x)
            kvs.append(kv)
        return x, kvs

    def next_step_mixture(self, z: torch.Tensor) -> gmm.Mixture:
        """Teacher forcing over z [B,T,D]; sequences longer than max_len are scored in re-anchored windows."""
        length = self.cfg.max_len
        if z.shape[1] <= length:
            h, _ = self._forward_tokens(self._tokens(z))
            return gmm.split_raw(self.out(h), self.head_cfg)
        keep = length // 2
        raws = [self.out(self._forward_tokens(self._tokens(z[:, :length]))[0])]
        done = length
        while done < z.shape[1]:
            new = min(length - keep, z.shape[1] - done)
            window = z[:, done - keep:done + new]  # tokens [start, window[:-1]]; h[:, j] predicts window[j]
            h, _ = self._forward_tokens(self._tokens(window))
            raws.append(self.out(h[:, keep:]))
            done += new
        return gmm.split_raw(torch.cat(raws, dim=1), self.head_cfg)

    def _start(self, context: torch.Tensor):
        """KV-cached sampling state: per-block key and value buffers [B,L,E], a latent history buffer [B,L,D]
        and the number of latents in it (preallocated once, so each step copies one token, not the past)."""
        length = self.cfg.max_len
        context = context[:, -(length - 1):] if context.shape[1] >= length else context
        # tokens for [start, ctx_1..ctx_c]: pad one dummy so _tokens' shift keeps every context latent
        padded = torch.cat([context, context.new_zeros(context.shape[0], 1, context.shape[2])], dim=1)
        h, kvs = self._forward_tokens(self._tokens(padded))
        buffers = []
        for kv in kvs:
            e = kv.shape[2] // 2
            kb = kv.new_empty(kv.shape[0], length, e)
            vb = kv.new_empty(kv.shape[0], length, e)
            kb[:, :kv.shape[1]] = kv[..., :e]
            vb[:, :kv.shape[1]] = kv[..., e:]
            buffers.append((kb, vb))
        history = context.new_empty(context.shape[0], length, context.shape[2])
        history[:, :context.shape[1]] = context
        return gmm.split_raw(self.out(h[:, -1]), self.head_cfg), (buffers, history, context.shape[1])

    def _advance(self, z_new: torch.Tensor, state):
        buffers, history, count = state
        position = count + 1  # the new token sits after the start token and the earlier latents
        if position >= self.cfg.max_len:  # window full: re-anchor on the newest half (App. C.2 windows)
            keep = self.cfg.max_len // 2
            return self._start(torch.cat([history[:, count - keep + 1:count], z_new[:, None]], dim=1))
        history[:, count] = z_new
        x = self.embed(z_new[:, None]) + self.positions[position]
        for block, buffer in zip(self.blocks, buffers):
            x, _ = block(x, buffer, position)
        return gmm.split_raw(self.out(x[:, -1]), self.head_cfg), (buffers, history, count + 1)


def prior_from_config(kind: str, cfg_dict: dict) -> SequencePrior:
    """Build a sequence prior of ``kind`` ("transformer" or "lstm") from its saved config dict."""
    cfg_dict = {k: v for k, v in cfg_dict.items() if k != "head"}
    if kind == "transformer":
        return TransformerPrior(TransformerPriorConfig(**cfg_dict))
    if kind == "lstm":
        from lsp_core.models.lstm_prior import LSTMPrior, LSTMPriorConfig

        return LSTMPrior(LSTMPriorConfig(**cfg_dict))
    raise ValueError(f"unknown prior kind {kind!r} (expected 'transformer' or 'lstm')")


def prior_checkpoint(model: SequencePrior, kind: str) -> dict:
    """The self-describing part of a prior checkpoint: kind, config and weights."""
    cfg = {k: v for k, v in asdict(model.cfg).items() if k != "head"}
    return {"kind": kind, "config": cfg, "model": model.state_dict()}


def load_prior(run_dir: str | Path, name: str = "prior", expect_latent_dim: int | None = None) -> SequencePrior:
    """Load a trained prior from ``<run_dir>/<name>.pt`` (weights_only), in eval mode.

    Refuses a checkpoint whose latent size differs from ``expect_latent_dim``, naming both.
    """
    from lsp_core.runio import load_torch

    path = Path(run_dir) / f"{name}.pt"
    if not path.exists():
        raise FileNotFoundError(f"no prior checkpoint at {path} (run `lsp train prior --run-dir {run_dir}`)")
    ckpt = load_torch(path)
    model = prior_from_config(ckpt["kind"], ckpt["config"])
    if expect_latent_dim is not None and model.latent_dim != expect_latent_dim:
        raise ValueError(f"prior checkpoint {path} has latent size {model.latent_dim}, "
                         f"but the data/config has latent size {expect_latent_dim}")
    model.load_state_dict(ckpt["model"])
    return model.eval()
