"""Benchmarks of the prior against its targets (docs/results.md) (``lsp bench prior``), as ratios to the same machine.

- :func:`matmul_flops_per_s`: the machine's fp32 matmul throughput (square matmuls), measured now.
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


def matmul_flops_per_s(size: int = 1024, repeats: int = 20) -> float:
    """fp32 FLOP/s of ``size`` x ``size`` matmuls (best of three timed rounds)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, time.perf_counter() - start)
    return 2.0 * size**3 * repeats / best


def _count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


@torch.no_grad()
def plan_query(vae, prior, candidates: int = 1024, horizon: int = 64, context: int = 1, seed: int = 0) -> dict:
    """Time and FLOPs of one plan query (sampling + decode), and of its sampling alone."""
    g = torch.Generator().manual_seed(seed)
    ctx = torch.zeros(candidates, context, prior.latent_dim)

    def sample():
        return prior.sample(ctx, horizon, 3.0, 9.0, g)

    def query():
        z = sample()
        return rollout_root_paths(vae, ctx, z)

    sample_flops = _count_flops(sample)
    total_flops = _count_flops(query)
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
