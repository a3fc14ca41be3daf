"""Benchmarks of the prior against its targets (docs/results.md) (``lsp bench prior``), as ratios to the same machine.

- :func:`matmul_flops_per_s`: the machine's matmul throughput at a dtype and shape, measured now;
  :func:`matmul_rates`: fp32 and bf16, square (1024^3) and at the prior's shapes ([1024,256] x [256,1024]),
  in one run, with the best of them (the limit for the prior on a CPU with bf16 matrix units).
- :func:`plan_query`: one plan query of N candidates x h latents (App. "Planning": 1024 x 64): KV-cached
  sampling from the prior plus one batched VAE decode of the root paths; FLOPs counted by torch's
  FlopCounterMode (matmuls, convolutions and attention), time by the wall clock.
- :func:`explore_sampling`: explore-sized samples in-process, the reference path and the fast sampler
  timed alternately;
- :func:`latency_stats`: p50 / p99 of a list of latencies.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from lsp_core.highlevel.kinematic_lowlevel import rollout_root_paths


def matmul_flops_per_s(size: int = 1024, repeats: int = 20, dtype: torch.dtype = torch.float32,
                       inner: int | None = None, device: str = "cpu") -> float:
    """FLOP/s of [size, inner] x [inner, size] matmuls (inner defaults to size) in ``dtype`` (best of three rounds)."""
    inner = size if inner is None else inner
    a = torch.randn(size, inner, device=device).to(dtype)
    b = torch.randn(inner, size, device=device).to(dtype)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(3):
        _sync(device)
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        _sync(device)
        best = min(best, time.perf_counter() - start)
    return 2.0 * size * size * inner * repeats / best


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def matmul_rates(device: str = "cpu") -> dict:
    """GFLOP/s of fp32 and bf16 matmuls, square 1024^3 and the prior's [1024,256] x [256,1024], measured in one
    run; ``best`` is the fastest of the four, ``fp32`` the faster fp32 one."""
    rates = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        rates[f"{name}_square_gflop_per_s"] = matmul_flops_per_s(1024, 20, dtype, device=device) / 1e9
        rates[f"{name}_prior_shape_gflop_per_s"] = matmul_flops_per_s(1024, 80, dtype, inner=256, device=device) / 1e9
    best = max(rates, key=rates.get)
    return {**rates, "fp32_gflop_per_s": max(rates["fp32_square_gflop_per_s"], rates["fp32_prior_shape_gflop_per_s"]),
            "best_gflop_per_s": rates[best], "best": best.removesuffix("_gflop_per_s")}


def _count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


@torch.no_grad()
def plan_query(vae, prior, candidates: int = 1024, horizon: int = 64, context: int = 1, seed: int = 0,
               flops: tuple[float, float] | None = None, warmup: bool = True) -> dict:
    """Time and FLOPs of one plan query (sampling + decode), and of its sampling alone; ``flops`` (query, sample)
    from an earlier call with the same sizes skips counting them again; ``warmup`` runs one untimed query first."""
    g = torch.Generator().manual_seed(seed)
    ctx = torch.zeros(candidates, context, prior.latent_dim)

    def sample():
        return prior.sample(ctx, horizon, 3.0, 9.0, g)

    def query():
        z = sample()
        return rollout_root_paths(vae, ctx, z)

    sampler = getattr(prior, "sampler", None)
    if sampler is not None:  # count the model's FLOPs on the reference path (same maths, no compiled graph)
        prior.sampler = None
    try:
        total_flops, sample_flops = flops if flops is not None else (_count_flops(query), _count_flops(sample))
    finally:
        if sampler is not None:
            prior.sampler = sampler
    if warmup:
        query()
    start = time.perf_counter()
    query()
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    sample()
    sample_seconds = time.perf_counter() - start
    return {"flops": total_flops, "seconds": seconds, "flops_per_s": total_flops / seconds,
            "sample_flops": sample_flops, "sample_seconds": sample_seconds,
            "mflop_per_latent": sample_flops / (candidates * horizon) / 1e6}


def latency_stats(latencies_s: list[float]) -> dict:
    arr = np.asarray(latencies_s) * 1000
    return {"p50_ms": float(np.percentile(arr, 50)), "p99_ms": float(np.percentile(arr, 99)), "count": int(arr.size)}


@torch.no_grad()
def explore_sampling(prior, sampler, batches: tuple[int, ...] = (1, 16), horizon: int = 5, context: int = 1,
                     repeats: int = 30, seed: int = 0) -> dict:
    """Explore-sized samples in-process (``horizon`` latents from a ``context``-latent context, Sec. 3.1): the
    prior's reference path and ``sampler`` (a :class:`~lsp_core.models.prior_sampler.FastSampler`) timed
    alternately, ``repeats`` times each, per batch size; medians, their ratio, and the largest difference of the
    two paths' latents for the same seed (0 when the fast path is bit-identical). Wall-clock and this thread's CPU
    time (``*_cpu_ms``: the work done, less disturbed when other processes share the cores)."""
    def reference_sample(*args):
        configured, prior.sampler = getattr(prior, "sampler", None), None
        try:
            return prior.sample(*args)
        finally:
            prior.sampler = configured

    out = {}
    for batch in batches:
        ctx = torch.tanh(torch.randn(batch, context, prior.latent_dim, generator=torch.Generator().manual_seed(seed)))
        reference = reference_sample(ctx, horizon, 1.0, 1.0, torch.Generator().manual_seed(seed))
        fast = sampler.sample(ctx, horizon, 1.0, 1.0, torch.Generator().manual_seed(seed))
        g = torch.Generator().manual_seed(seed)
        wall: dict[str, list[float]] = {"reference": [], "fast": []}
        cpu: dict[str, list[float]] = {"reference": [], "fast": []}
        for _ in range(repeats):
            for name, fn in (("reference", reference_sample), ("fast", sampler.sample)):
                start, start_cpu = time.perf_counter(), time.thread_time()
                fn(ctx, horizon, 1.0, 1.0, g)
                wall[name].append(time.perf_counter() - start)
                cpu[name].append(time.thread_time() - start_cpu)
        ref_ms, fast_ms = (float(np.median(wall[k])) * 1000 for k in ("reference", "fast"))
        ref_cpu, fast_cpu = (float(np.median(cpu[k])) * 1000 for k in ("reference", "fast"))
        out[f"batch_{batch}"] = {"reference_ms": ref_ms, "fast_ms": fast_ms, "speedup": ref_ms / fast_ms,
                                 "reference_cpu_ms": ref_cpu, "fast_cpu_ms": fast_cpu, "cpu_speedup": ref_cpu / fast_cpu,
                                 "max_abs_diff": float((fast - reference).abs().max())}
    return {"horizon": horizon, "context": context, "repeats": repeats, **out}
