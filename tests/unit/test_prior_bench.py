"""`lsp bench prior` reports the plan query against both fp32 and bf16 matmul rates measured in the same run."""
from __future__ import annotations

import json

import pytest
import torch

torch.set_num_threads(1)


@pytest.mark.slow  # paper-sized models and four matmul timings: ~1.5 min on the loaded 2-core host
def test_bench_prior_reports_ratios_to_fp32_and_best_matmul(capsys):
    from services.cli import main

    assert main(["bench", "prior", "--candidates", "8", "--horizon", "3", "--skip-explore", "--precision", "bf16",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rates = result["matmul"]
    four = [rates[f"{p}_{s}_gflop_per_s"] for p in ("fp32", "bf16") for s in ("square", "prior_shape")]
    assert rates["best_gflop_per_s"] == max(four) and rates["fp32_gflop_per_s"] == max(four[:2])
    plan = result["plan"]
    assert abs(plan["ratio_to_matmul"] * rates["fp32_gflop_per_s"] - plan["gflop_per_s"]) < 1e-6 * plan["gflop_per_s"]
    assert abs(plan["ratio_to_best_matmul"] * rates["best_gflop_per_s"] - plan["gflop_per_s"]) < 1e-6 * plan["gflop_per_s"]
    assert plan["ratio_to_best_matmul"] <= plan["ratio_to_matmul"]
    assert result["sampler"] == {"precision": "bf16", "compile": False}
    assert "plan_reference_fp32_eager" in result and plan["speedup_vs_reference"] > 0
    assert result["explore"] is None


def test_explore_sampling_times_both_paths_and_reports_their_difference():
    """`explore_sampling` (the bench's in-process explore figures) runs the reference path and the fast sampler on
    the same seed: 0 difference for the bit-identical fp32 sampler, a non-zero one for bf16, and the prior's own
    configured sampler is left in place."""
    from lsp_core.highlevel.bench import explore_sampling
    from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig
    from lsp_core.models.prior_sampler import FastSampler, SamplerConfig

    torch.manual_seed(0)
    prior = TransformerPrior(TransformerPriorConfig(embed_dim=32, mlp_hidden=32, num_blocks=1, max_len=4)).eval()
    fast = FastSampler(prior, SamplerConfig())
    prior.sampler = fast
    out = explore_sampling(prior, fast, batches=(1, 3), horizon=6, repeats=2)
    assert prior.sampler is fast
    for key in ("batch_1", "batch_3"):
        assert out[key]["max_abs_diff"] == 0 and out[key]["reference_ms"] > 0 and out[key]["fast_cpu_ms"] > 0
    bf16 = explore_sampling(prior, FastSampler(prior, SamplerConfig("bf16", bf16_min_batch=1)), batches=(3,), repeats=1)
    assert bf16["batch_3"]["max_abs_diff"] > 0
