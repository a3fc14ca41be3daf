"""Fast sampling from the Transformer prior: bf16 matrix units and fused kernels (paper App. C.2 model, the
App. "Planning" query of 1024 x 64 latents; docs/CONTRACTS.md "Prior sampling precision").

:class:`FastSampler` runs the same network as :class:`~lsp_core.models.prior.TransformerPrior` with the
same key-value cache and the same window re-anchoring (start token + newest ``max_len // 2`` latents
re-encoded once the window is full); only how the arithmetic is carried out differs:

- ``precision="bf16"``: the weights are cast once to bfloat16 and the Transformer's matrix products
  (embedding, projections, MLP, attention) take bf16 inputs with fp32 accumulation (oneDNN / AMX on CPUs
  with AMX-BF16); the residual stream, layer norms, softmax and the mixture head (its matmul too: 8% of
  the FLOPs, a third of the log-likelihood change when it is bf16, docs/results.md) stay fp32, and the
  key-value cache is bf16 (half the memory traffic of the cached attention). The bf16 copy is taken at construction:
  build a new sampler after changing the prior's weights.
- ``compile=True``: one token's pass through all blocks is one ``torch.compile`` graph (inductor; on CPU
  it emits fused C++ kernels, gcc), with fixed shapes: the cached attention reads the whole ``max_len``
  cache with the positions after the new token masked out (exact zeros after the softmax), so one graph
  serves every step. If compiling fails the sampler logs it and runs the same step eagerly.

Random draws stay outside the network, through :func:`lsp_core.models.gmm.sample` with the caller's
generator in the reference order, so for a fixed seed the fp32 sampler draws the same components and
noise as the reference; fp32 eager is bit-identical, fp32 compiled differs only in the order of float
sums (tests/unit/test_prior_sampler.py bounds both, and the bf16 log-likelihood change).
Shapes: B batch, L = max_len, E embedding, D latent dims.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from lsp_core.hardware import PRECISIONS, check_device
from lsp_core.models import gmm

log = logging.getLogger("lsp.prior")

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class SamplerConfig:
    """How the prior's sampler does its arithmetic (defaults: the reference fp32 eager path)."""

    precision: str = "fp32"  # "fp32" (identical to the reference) or "bf16" (matmuls on bf16 units)
    compile: bool = False  # one token's pass as a torch.compile graph (falls back to eager on failure)
    compile_backend: str = "inductor"  # torch.compile backend name (inductor: fused C++ kernels on CPU)
    device: str = "cpu"  # where the sampler's weights and caches live ("cpu" or "cuda")
    bf16_min_batch: int = 64  # CPU: batches with fewer sequences sample in fp32 (few-row bf16 matmuls are slower)

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"SamplerConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        check_device(self.device)
        if self.bf16_min_batch < 1:
            raise ValueError(f"SamplerConfig.bf16_min_batch must be >= 1, got {self.bf16_min_batch}")

    @property
    def dtype(self) -> torch.dtype:
        return _DTYPES[self.precision]


class _Weights:
    """One block's parameters, cast once to the matmul dtype (layer norms stay fp32).

    ``fused``: the same parameters as one tuple for the fp32 single-token step (:func:`_block_fused`), the
    query rows of the QKV projection pre-multiplied by the attention scale 1/sqrt(E) when that scale is a power
    of two (E = 4^k, e.g. 256): then s * (W x + b) = (s W) x + s b holds bit for bit, so the scores need no
    separate multiply; otherwise the scale is kept and applied to the scores as in the reference."""

    def __init__(self, block, dtype: torch.dtype, device: torch.device) -> None:
        def cast(t):
            return t.detach().to(device=device, dtype=dtype)

        def keep(t):
            return t.detach().to(device=device, dtype=torch.float32)

        self.qkv_w, self.qkv_b = cast(block.qkv.weight), cast(block.qkv.bias)
        self.proj_w, self.proj_b = cast(block.proj.weight), cast(block.proj.bias)
        self.fc1_w, self.fc1_b = cast(block.mlp[0].weight), cast(block.mlp[0].bias)
        self.fc2_w, self.fc2_b = cast(block.mlp[2].weight), cast(block.mlp[2].bias)
        self.norm1 = (keep(block.norm1.weight), keep(block.norm1.bias), block.norm1.eps)
        self.norm2 = (keep(block.norm2.weight), keep(block.norm2.bias), block.norm2.eps)
        dim = self.proj_w.shape[0]
        scale = dim ** -0.5
        qkv_w, qkv_b, score_scale = self.qkv_w, self.qkv_b, scale
        if math.frexp(scale)[0] == 0.5:  # a power of two: folding it into the query rows is exact
            qkv_w, qkv_b = qkv_w.clone(), qkv_b.clone()
            qkv_w[:dim] *= scale
            qkv_b[:dim] *= scale
            score_scale = None
        self.fused = (qkv_w, qkv_b, self.proj_w, self.proj_b, self.fc1_w, self.fc1_b, self.fc2_w, self.fc2_b,
                      *self.norm1, *self.norm2, score_scale)


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """fp32 x [..., in] through weights of the matmul dtype -> fp32 [..., out] (no casts when fp32)."""
    if w.dtype == x.dtype:
        return F.linear(x, w, b)
    return F.linear(x.to(w.dtype), w, b).float()


def _block_tail(x: torch.Tensor, attn: torch.Tensor, p: _Weights) -> torch.Tensor:
    """Residual + norm around the attention output, then the GELU MLP + norm (the reference _Block's order)."""
    dim = x.shape[-1]
    x = F.layer_norm(x + _linear(attn, p.proj_w, p.proj_b), (dim,), *p.norm1)
    h = _linear(F.gelu(_linear(x, p.fc1_w, p.fc1_b)), p.fc2_w, p.fc2_b)
    return F.layer_norm(x + h, (dim,), *p.norm2)


def _block_full(x: torch.Tensor, p: _Weights) -> tuple[torch.Tensor, torch.Tensor]:
    """Causal pass over tokens x [B,T,E] -> (output [B,T,E], keys and values [B,T,2E] in the matmul dtype)."""
    dim = x.shape[-1]
    qkv = F.linear(x.to(p.qkv_w.dtype), p.qkv_w, p.qkv_b)
    q, k, v = qkv[..., :dim], qkv[..., dim:2 * dim], qkv[..., 2 * dim:]
    attn = F.scaled_dot_product_attention(q, k, v, is_causal=True).float()
    return _block_tail(x, attn, p), qkv[..., dim:]


def _block_cached(x: torch.Tensor, kv: torch.Tensor, index: int, p: _Weights) -> torch.Tensor:
    """One token x [B,1,E] at ``index``: writes its key and value into the cache kv [B,L,2E] (keys then
    values), attends to 0..index."""
    dim = x.shape[-1]
    qkv = _linear(x, p.qkv_w, p.qkv_b) if kv.dtype == torch.float32 else F.linear(x.to(kv.dtype), p.qkv_w, p.qkv_b)
    kv[:, index] = qkv[:, 0, dim:]
    scores = torch.bmm(qkv[..., :dim], kv[:, :index + 1, :dim].transpose(1, 2)).float()  # [B,1,index+1]
    weights = torch.softmax(scores * dim ** -0.5, dim=-1)
    attn = torch.bmm(weights.to(kv.dtype), kv[:, :index + 1, dim:]).float()
    return _block_tail(x, attn, p)


def _block_fused(x: torch.Tensor, kv: torch.Tensor, index: int, w: tuple) -> torch.Tensor:
    """fp32 single-token step of one block, x [B,E] at ``index`` with the cache kv [B,L,2E]: the reference's
    arithmetic (bit for bit, tests/unit/test_prior_sampler.py) in 12 kernels (QKV matmul, one cache write, two
    attention bmms, softmax, projection, two residual adds, two layer norms, the MLP), on 2-d rows with no
    reshapes, casts or per-module calls; ``w`` is :attr:`_Weights.fused`."""
    qkv_w, qkv_b, proj_w, proj_b, fc1_w, fc1_b, fc2_w, fc2_b, n1_w, n1_b, n1_eps, n2_w, n2_b, n2_eps, scale = w
    dim = x.shape[-1]
    qkv = F.linear(x, qkv_w, qkv_b)  # [B,3E]
    kv[:, index] = qkv[:, dim:]
    scores = torch.bmm(qkv[:, None, :dim], kv[:, :index + 1, :dim].transpose(1, 2))  # [B,1,index+1]
    if scale is not None:
        scores = scores * scale
    attn = torch.bmm(torch.softmax(scores, dim=-1), kv[:, :index + 1, dim:])[:, 0]
    x = F.layer_norm(x + F.linear(attn, proj_w, proj_b), (dim,), n1_w, n1_b, n1_eps)
    h = F.linear(F.gelu(F.linear(x, fc1_w, fc1_b)), fc2_w, fc2_b)
    return F.layer_norm(x + h, (dim,), n2_w, n2_b, n2_eps)


def _block_masked(x: torch.Tensor, kv: torch.Tensor, index: torch.Tensor, p: _Weights):
    """As :func:`_block_cached` with fixed shapes (for torch.compile): ``index`` a 0-d long tensor, the whole
    cache [B,L,2E] is read and the positions after ``index`` get weight exactly 0."""
    dim = x.shape[-1]
    qkv = F.linear(x.to(kv.dtype), p.qkv_w, p.qkv_b)
    kv.index_copy_(1, index.reshape(1), qkv[:, :, dim:])
    scores = torch.bmm(qkv[..., :dim], kv[..., :dim].transpose(1, 2)).float()  # [B,1,L]
    later = torch.arange(kv.shape[1], device=kv.device) > index
    weights = torch.softmax((scores * dim ** -0.5).masked_fill(later, float("-inf")), dim=-1)
    attn = torch.bmm(weights.to(kv.dtype), kv[..., dim:]).float()
    return _block_tail(x, attn, p)


class _Net:
    """The prior's network with its matmul weights in one dtype; the per-token step eager or compiled
    (fp32 eager: the fused step :func:`_block_fused`)."""

    def __init__(self, prior, dtype: torch.dtype, device: torch.device, compile_backend: str | None) -> None:
        self.dtype, self.device = dtype, device
        self.max_len, self.head_cfg = prior.cfg.max_len, prior.head_cfg
        self.blocks = [_Weights(b, dtype, device) for b in prior.blocks]
        self.embed_w = prior.embed.weight.detach().to(device, dtype)
        self.embed_b = prior.embed.bias.detach().to(device, dtype)
        self.out_w = prior.out.weight.detach().to(device, torch.float32)  # the mixture head stays fp32
        self.out_b = prior.out.bias.detach().to(device, torch.float32)
        self.start_token = prior.start_token.detach().to(device, torch.float32)
        self.positions = prior.positions.detach().to(device, torch.float32)
        self.compiled = compile_backend is not None
        self.step = self._step_fused if dtype == torch.float32 else self._step_eager
        if self.compiled:
            self._compiled = torch.compile(self._step_masked, backend=compile_backend)
            self.step = self._step_compiled

    def tokens(self, z: torch.Tensor) -> torch.Tensor:
        start = self.start_token.expand(z.shape[0], 1, -1)
        # contiguous, as the reference's _tokens: F.linear's kernel for a strided input depends on requires_grad
        tokens = torch.cat([start, _linear(z[:, :-1].contiguous(), self.embed_w, self.embed_b)], dim=1)
        return tokens + self.positions[: tokens.shape[1]]

    def head(self, h: torch.Tensor) -> gmm.Mixture:
        return gmm.split_raw(_linear(h, self.out_w, self.out_b), self.head_cfg)

    def full(self, x: torch.Tensor) -> tuple[torch.Tensor, list]:
        kvs = []
        for p in self.blocks:
            x, kv = _block_full(x, p)
            kvs.append(kv)
        return x, kvs

    def _step_fused(self, z_new: torch.Tensor, caches, position: int) -> torch.Tensor:
        x = F.linear(z_new, self.embed_w, self.embed_b) + self.positions[position]
        for p, kv in zip(self.blocks, caches):
            x = _block_fused(x, kv, position, p.fused)
        return F.linear(x, self.out_w, self.out_b)

    def _step_eager(self, z_new: torch.Tensor, caches, position: int) -> torch.Tensor:
        x = _linear(z_new[:, None], self.embed_w, self.embed_b) + self.positions[position]
        for p, kv in zip(self.blocks, caches):
            x = _block_cached(x, kv, position, p)
        return _linear(x[:, -1], self.out_w, self.out_b)

    def _step_masked(self, z_new: torch.Tensor, caches, position: torch.Tensor) -> torch.Tensor:
        x = _linear(z_new[:, None], self.embed_w, self.embed_b) + self.positions.index_select(0, position.reshape(1))
        for p, kv in zip(self.blocks, caches):
            x = _block_masked(x, kv, position, p)
        return _linear(x[:, -1], self.out_w, self.out_b)

    def _step_compiled(self, z_new: torch.Tensor, caches, position: int) -> torch.Tensor:
        try:
            return self._compiled(z_new, caches, torch.tensor(position, device=self.device))
        except Exception as exc:  # inductor/compiler failure: same maths, eagerly, from now on
            log.warning("torch.compile of the prior step failed (%s: %s); sampling eagerly", type(exc).__name__, exc)
            self.step = self._step_fused if self.dtype == torch.float32 else self._step_eager
            return self.step(z_new, caches, position)


class FastSampler:
    """KV-cached sampling of a :class:`~lsp_core.models.prior.TransformerPrior` at a chosen precision;
    ``sample(context [B,c,D], horizon, temperature, mixture_temperature, generator) -> [B,horizon,D]`` as
    :meth:`SequencePrior.sample`, ``next_step_mixture(z [B,T,D])`` as the prior's teacher forcing.

    With ``precision="bf16"`` a batch of fewer than ``cfg.bf16_min_batch`` sequences is sampled in fp32:
    on a CPU, bf16 matmuls with few rows are slower than fp32 ones (docs/results.md, prior sampling)."""

    def __init__(self, prior, cfg: SamplerConfig = SamplerConfig()) -> None:
        self.cfg, self.device = cfg, torch.device(cfg.device)
        self.max_len, self.head_cfg = prior.cfg.max_len, prior.head_cfg
        backend = cfg.compile_backend if cfg.compile else None
        self.nets = {torch.float32: _Net(prior, torch.float32, self.device, backend)}
        if cfg.dtype != torch.float32:
            self.nets[cfg.dtype] = _Net(prior, cfg.dtype, self.device, backend)

    def net_for(self, batch: int) -> _Net:
        """The network a batch of ``batch`` sequences is sampled with."""
        small = self.device.type == "cpu" and batch < self.cfg.bf16_min_batch
        return self.nets[torch.float32 if small else self.cfg.dtype]

    def next_step_mixture(self, z: torch.Tensor, net: _Net | None = None) -> gmm.Mixture:
        """Teacher-forced mixtures for z [B,T,D] (T <= max_len) at this sampler's precision."""
        if z.shape[1] > self.max_len:
            raise ValueError(f"FastSampler.next_step_mixture takes at most max_len={self.max_len} steps, got {z.shape[1]}")
        net = net or self.nets[self.cfg.dtype]
        h, _ = net.full(net.tokens(z.to(self.device, torch.float32)))
        return net.head(h)

    def _start(self, net: _Net, context: torch.Tensor):
        """Encode [start, context]; per block one cache [B,L,2E] of keys then values (zero beyond the context
        for the compiled step, whose masked reads must stay finite; left unset otherwise)."""
        length = self.max_len
        context = context[:, -(length - 1):] if context.shape[1] >= length else context
        b, c, d = context.shape
        h, kvs = net.full(net.tokens(torch.cat([context, context.new_zeros(b, 1, d)], dim=1)))
        caches = []
        for kv in kvs:
            cache = kv.new_zeros(b, length, kv.shape[-1]) if net.compiled else kv.new_empty(b, length, kv.shape[-1])
            cache[:, :c + 1] = kv
            caches.append(cache)
        history = context.new_empty(b, length, d)
        history[:, :c] = context
        return _linear(h[:, -1], net.out_w, net.out_b), (caches, history, c)

    def _advance(self, net: _Net, z_new: torch.Tensor, state):
        caches, history, count = state
        position = count + 1
        if position >= self.max_len:  # window full: re-anchor on the newest half (App. C.2 windows)
            keep = self.max_len // 2
            return self._start(net, torch.cat([history[:, count - keep + 1:count], z_new[:, None]], dim=1))
        history[:, count] = z_new
        return net.step(z_new, caches, position), (caches, history, count + 1)

    @torch.no_grad()
    def sample(self, context: torch.Tensor, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        from lsp_core.models.prior import check_latents

        check_latents("context", context, self.head_cfg.latent_dim)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        generator = self._device_generator(generator)
        net = self.net_for(context.shape[0])
        raw, state = self._start(net, context.to(self.device, torch.float32))
        out = []
        for step in range(horizon):  # the reference's draws: gmm.sample(split_raw(raw)) bit for bit
            z_next = gmm.sample_raw(raw, self.head_cfg, temperature, mixture_temperature, generator)
            out.append(z_next)
            if step + 1 < horizon:
                raw, state = self._advance(net, z_next, state)
        return torch.stack(out, dim=1).to(context.device)

    def _device_generator(self, generator: torch.Generator | None) -> torch.Generator | None:
        """A CPU generator is used as is on the CPU; on a GPU it seeds a generator of that device (one draw)."""
        if generator is None or generator.device == self.device or self.device.type == "cpu":
            return generator
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        return torch.Generator(device=self.device).manual_seed(seed)


SAMPLERS = ("fast", "reference")


def configure_prior(prior, precision: str = "fp32", compile: bool = False, device: str = "cpu", sampler: str = "reference"):
    """Give ``prior`` the sampler these flags ask for (``--precision``, ``--compile``, ``--device``, ``--sampler``).

    ``sampler="fast"`` samples a Transformer prior through :class:`FastSampler` even at the default settings
    (fp32 eager: bit-identical to the reference, with the fused single-token step); ``"reference"`` with the
    defaults keeps the model's own path. Only the Transformer prior has a fast sampler: an LSTM prior keeps its
    path at the defaults and refuses other precision / compile / device settings by name."""
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    cfg = SamplerConfig(precision=precision, compile=compile, device=device)
    if cfg == SamplerConfig() and (sampler == "reference" or not hasattr(prior, "configure_sampling")):
        if hasattr(prior, "configure_sampling"):
            prior.configure_sampling(None)
        return prior
    if not hasattr(prior, "configure_sampling"):
        raise ValueError(f"--precision {precision} / --compile / --device {device} need the Transformer prior; "
                         f"{type(prior).__name__} samples on the reference path only")
    return prior.configure_sampling(cfg)
