"""The fast prior sampler (lsp_core.models.prior_sampler) against the reference sampling path of TransformerPrior.

Reference: ``TransformerPrior.sample`` with no sampler configured (the module-based KV cache of prior.py).
- fp32 eager draws must be bit-identical (same ops on the same weights, same generator order);
- the fixed-shape masked step (the graph torch.compile gets) differs only by summing exact zeros for the
  masked cache positions, in another order: |dz| <= 1e-5 on z in (-1, 1) (float32 eps is 1.2e-7);
- bf16 changes the mixture parameters: the log-likelihood of the same latents moves by a bounded amount.
"""
from __future__ import annotations

import pytest
import torch

from lsp_core.models import gmm
from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig
from lsp_core.models.prior_sampler import FastSampler, SamplerConfig, check_device, configure_prior

torch.set_num_threads(1)
SMALL = TransformerPriorConfig(embed_dim=64, mlp_hidden=64, num_blocks=2, max_len=8)
SETTINGS = [(1.0, 1.0), (3.0, 9.0), (0.0, 1.0)]  # explore, plan, option (deterministic) temperatures


def _prior(cfg=SMALL, seed=0) -> TransformerPrior:
    torch.manual_seed(seed)
    return TransformerPrior(cfg).eval()


def _draw(prior, sampler_cfg, context, horizon, temps, seed=7):
    prior.configure_sampling(sampler_cfg)
    try:
        return prior.sample(context, horizon, *temps, torch.Generator().manual_seed(seed))
    finally:
        prior.configure_sampling(None)


@pytest.mark.parametrize("temps", SETTINGS)
def test_fast_sampler_fp32_eager_is_bit_identical_across_reanchoring(temps):
    prior = _prior()
    context = torch.tanh(torch.randn(5, 3, 32, generator=torch.Generator().manual_seed(1)))
    horizon = 20  # 3 context + 20 > max_len 8: the window is re-anchored several times
    reference = _draw(prior, None, context, horizon, temps)
    fast = _draw(prior, SamplerConfig(), context, horizon, temps)
    assert torch.equal(fast, reference)
    long_context = torch.tanh(torch.randn(2, 11, 32))  # longer than the window: only the newest max_len-1 kept
    assert torch.equal(_draw(prior, SamplerConfig(), long_context, 9, temps), _draw(prior, None, long_context, 9, temps))


@pytest.mark.parametrize("temps", SETTINGS)
def test_masked_fixed_shape_step_matches_reference(temps):
    """The step torch.compile traces (whole cache, later positions masked), run eagerly."""
    prior = _prior()
    prior.configure_sampling(SamplerConfig())
    net = prior.sampler.nets[torch.float32]
    net.compiled = True  # zeroed caches: the masked step reads the whole cache
    net.step = lambda z, caches, position: net._step_masked(z, caches, torch.tensor(position))
    context = torch.tanh(torch.randn(4, 2, 32, generator=torch.Generator().manual_seed(2)))
    masked = prior.sample(context, 19, *temps, torch.Generator().manual_seed(3))
    reference = _draw(prior, None, context, 19, temps, seed=3)
    assert (masked - reference).abs().max() <= 1e-5


def test_bf16_log_likelihood_of_same_latents_stays_close():
    """Mixture log-likelihoods of the same latents, fp32 reference vs the bf16 network (2 x 8-d latents)."""
    prior = _prior()
    z = prior.sample(torch.zeros(64, 1, 32), 8, generator=torch.Generator().manual_seed(4))
    reference = prior.log_prob(z)
    with torch.no_grad():
        bf16 = gmm.squashed_log_prob(FastSampler(prior, SamplerConfig("bf16")).next_step_mixture(z), z)
    diff = (bf16 - reference).abs()
    assert diff.mean() < 0.05 and diff.max() < 0.5  # nats per step; measured 0.014 / 0.057 for this prior
    assert diff.max() > 0  # bf16 really is a different arithmetic


def test_bf16_sampling_uses_bf16_for_large_batches_and_fp32_for_small_ones():
    prior = _prior()
    sampler = FastSampler(prior, SamplerConfig("bf16", bf16_min_batch=16))
    assert sampler.net_for(16).dtype == torch.bfloat16 and sampler.net_for(15).dtype == torch.float32
    context = torch.zeros(16, 1, 32)
    prior.sampler = sampler
    bf16 = prior.sample(context, 6, 1.0, 1.0, torch.Generator().manual_seed(5))
    reference = _draw(prior, None, context, 6, (1.0, 1.0), seed=5)
    assert not torch.equal(bf16, reference)
    assert (bf16 - reference).abs().median() < 0.05  # same draws, slightly different mixture parameters
    small = _draw(prior, SamplerConfig("bf16", bf16_min_batch=16), context[:3], 6, (1.0, 1.0), seed=5)
    assert torch.equal(small, _draw(prior, None, context[:3], 6, (1.0, 1.0), seed=5))


def test_failed_compile_falls_back_to_eager_with_the_same_samples(caplog):
    from torch._dynamo import register_backend

    @register_backend(name="lsp_test_broken")
    def broken(gm, example_inputs):  # a backend that cannot compile anything
        raise RuntimeError("this backend compiles nothing")

    prior = _prior()
    context = torch.tanh(torch.randn(3, 2, 32))
    with caplog.at_level("WARNING", logger="lsp.prior"):
        fast = _draw(prior, SamplerConfig(compile=True, compile_backend="lsp_test_broken"), context, 10, (1.0, 1.0))
    assert "torch.compile of the prior step failed" in caplog.text
    assert torch.equal(fast, _draw(prior, None, context, 10, (1.0, 1.0)))


@pytest.mark.slow
def test_compiled_sampler_matches_reference():
    """The inductor-compiled step (C++ kernels; tens of seconds to compile on 2 shared cores)."""
    prior = _prior()
    context = torch.tanh(torch.randn(4, 2, 32))
    compiled = _draw(prior, SamplerConfig(compile=True), context, 19, (3.0, 9.0))
    assert (compiled - _draw(prior, None, context, 19, (3.0, 9.0))).abs().max() <= 1e-5


def test_sampler_config_refuses_bad_values_and_missing_devices():
    with pytest.raises(ValueError, match="precision"):
        SamplerConfig(precision="fp16")
    with pytest.raises(ValueError, match="bf16_min_batch"):
        SamplerConfig(bf16_min_batch=0)
    with pytest.raises(ValueError, match="'cpu' or 'cuda'"):
        check_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda'.*no CUDA device"):
            SamplerConfig(device="cuda")


def test_configure_prior_defaults_keep_the_reference_path_and_refuse_other_priors():
    from lsp_core.models.lstm_prior import LSTMPrior, LSTMPriorConfig

    prior = configure_prior(_prior(), "bf16")
    assert prior.sampler is not None and prior.sampler.cfg.precision == "bf16"
    assert configure_prior(prior).sampler is None
    lstm = LSTMPrior(LSTMPriorConfig())
    assert configure_prior(lstm) is lstm
    with pytest.raises(ValueError, match="Transformer prior"):
        configure_prior(lstm, "bf16")


@pytest.mark.parametrize("embed_dim", [64, 48])  # 1/sqrt(E) a power of two (folded into the queries) or not
def test_fused_single_token_step_is_bit_identical_for_explore_sized_queries(embed_dim):
    """The fp32 decode step (:func:`_block_fused`: one cache of keys and values per block, 2-d rows) against the
    reference modules, for explore-sized queries (one context latent, batches of 1 and 6) across two re-anchorings."""
    prior = _prior(TransformerPriorConfig(embed_dim=embed_dim, mlp_hidden=64, num_blocks=2, max_len=8), seed=3)
    sampler = FastSampler(prior, SamplerConfig())
    assert sampler.nets[torch.float32].step == sampler.nets[torch.float32]._step_fused
    assert (sampler.nets[torch.float32].blocks[0].fused[-1] is None) == (embed_dim == 64)
    for batch, frozen in ((1, False), (6, False), (6, True)):  # a frozen prior (lsp serve prior's) as well
        prior.requires_grad_(not frozen)
        sampler = FastSampler(prior, SamplerConfig())
        context = torch.tanh(torch.randn(batch, 1, 32, generator=torch.Generator().manual_seed(batch)))
        for temps in SETTINGS:
            reference = _draw(prior, None, context, 14, temps, seed=batch)
            prior.sampler = sampler
            fast = prior.sample(context, 14, *temps, torch.Generator().manual_seed(batch))
            prior.sampler = None
            assert torch.equal(fast, reference)


def test_sample_raw_draws_what_split_then_sample_draws():
    """The fast sampler's per-step head: same generator draws and bits as gmm.sample(gmm.split_raw(raw))."""
    for cfg in (gmm.GMMHeadConfig(8, 32), gmm.GMMHeadConfig(1, 5), gmm.GMMHeadConfig(3, 7, -4.0, 1.0)):
        for batch in (1, 5, 64):
            raw = 3 * torch.randn(batch, cfg.raw_size, generator=torch.Generator().manual_seed(batch))
            for temps in SETTINGS + [(1.0, 0.0), (0.5, 2.0)]:
                reference = gmm.sample(gmm.split_raw(raw, cfg), *temps, torch.Generator().manual_seed(9))
                assert torch.equal(gmm.sample_raw(raw, cfg, *temps, torch.Generator().manual_seed(9)), reference)
    with pytest.raises(ValueError, match="temperatures"):
        gmm.sample_raw(raw, cfg, -1.0)
