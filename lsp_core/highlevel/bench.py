"""Benchmarks of the prior against its targets (docs/results.md) (``lsp bench prior``), as ratios to the same machine.

- :func:`matmul_flops_per_s`: the machine's matmul throughput at a dtype and shape, measured now;
  :func:`matmul_rates`: fp32 and bf16, square (1024^3) and at the prior's shapes ([1024,256] x [256,1024]),
  in one run, with the best of them (the limit for the prior on a CPU with bf16 matrix units).
- :func:`plan_query`: one plan query of N candidates x h latents (App. "Planning": 1024 x 64): KV-cached
  sampling from the prior plus one batched VAE decode of the root paths; FLOPs counted by torch's
  FlopCounterMode (matmuls, convolutions and attention), time by the wall clock.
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
               flops: tuple[float, float] | None = None) -> dict:
    """Time and FLOPs of one plan query (sampling + decode), and of its sampling alone; ``flops`` (query, sample)
    from an earlier call with the same sizes skips counting them again."""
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
    query()  # warm-up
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
