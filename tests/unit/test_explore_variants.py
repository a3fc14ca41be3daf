"""Explore's two readings (paper Sec. 3.1; docs/CONTRACTS.md "Explore, two readings"): the paper's text (the default
``explore``) and the authors' released code (``explore-released``: prior segments through the warm-up, one at every
episode start, length Poisson(lambda) + 1 capped at 64), and the in-process random streams kept apart as the
distributed actor keeps them."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core.highlevel import harness, methods
from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.models.dataset_prior import DatasetPrior

torch.set_num_threads(1)
DIM = 4
POLICY_Z = np.full((1, DIM), 5.0, np.float32)   # outside the data: marks policy steps
HISTORY = np.zeros((1, 1, DIM), np.float32)


def _prior():
    data = np.random.default_rng(0).uniform(-1, 1, size=(500, DIM)).astype(np.float32)
    return integ.LocalPrior(DatasetPrior([data]))


def _explore(variant: str, **cfg) -> integ.Explore:
    base = integ.ExploreConfig(**{"eps_anneal_samples": 10**9, **cfg})
    return integ.Explore(integ.explore_variant(base, variant), _prior(), num_envs=1, latent_dim=DIM, seed=0)


def test_released_variant_is_a_method_row_beside_the_paper_default():
    row = methods.method("explore-released")
    assert row.integration == "explore" and row.actor_prior and row.explore_variant == "released"
    assert methods.method("explore").explore_variant == "paper"
    assert "explore-released" in methods.DISTRIBUTED_METHODS and "explore-released" in harness.METHODS
    released = integ.released_explore(integ.ExploreConfig())
    assert (released.length_offset, released.max_length) == (1, 64)
    assert released.warmup_prior and released.segment_at_reset
    assert (released.eps_start, released.eps_anneal_samples, released.poisson_lambda) == (0.1, 10_000_000, 5.0)
    paper = integ.ExploreConfig()
    assert (paper.length_offset, paper.max_length, paper.warmup_prior, paper.segment_at_reset) == (0, None, False, False)
    with pytest.raises(ValueError, match="variant 'bogus'"):
        integ.explore_variant(paper, "bogus")


def test_released_segments_are_poisson_plus_one_never_empty():
    """eps = 1: every idle env starts a segment; released lengths are Poisson(5) + 1 (mean 6, never 0, so the policy
    never acts), where the paper's Poisson(5) has mean 5 / (1 - e^-5) over its non-empty segments and k = 0 steps."""
    explore = _explore("released", eps_start=1.0)
    for _ in range(6000):
        assert explore.select(POLICY_Z, HISTORY, samples=0)[1][0]
    counts = explore.counts
    assert counts["explore/policy_steps"] == 0
    assert counts["explore/prior_steps"] / counts["explore/segments"] == pytest.approx(6.0, rel=0.06)


def test_released_segments_are_capped_at_64():
    explore = _explore("released", eps_start=1.0, poisson_lambda=500.0)
    lengths, run = [], 0
    for _ in range(64 * 20):
        from_prior = explore.select(POLICY_Z, HISTORY, samples=0)[1][0]
        assert from_prior
        run += 1
        if not explore.queue[0].size:
            lengths.append(run)
            run = 0
    assert lengths == [64] * 20


def test_released_follows_the_prior_through_warmup_paper_does_not():
    released, paper = _explore("released", eps_start=0.0), _explore("paper", eps_start=0.0)
    assert all(released.select(POLICY_Z, HISTORY, 0, warmup=True)[1][0] for _ in range(300))
    assert not any(paper.select(POLICY_Z, HISTORY, 0, warmup=True)[1][0] for _ in range(300))


def test_released_forces_a_segment_at_every_episode_start_while_eps_anneals():
    """eps = 0 after warm-up: the released variant still starts a segment at each episode start (the first step,
    and the step after every ``reset``), then follows the policy; once eps has annealed to 0 it no longer does."""
    explore = _explore("released", eps_start=0.0, eps_anneal_samples=1000)
    paper = _explore("paper", eps_start=0.0, eps_anneal_samples=1000)
    for episode in range(3):
        steps = [explore.select(POLICY_Z, HISTORY, samples=10)[1][0] for _ in range(200)]
        first_policy = steps.index(False)
        assert first_policy >= 1 and not any(steps[first_policy:]), episode     # one segment, then the policy
        assert not any(paper.select(POLICY_Z, HISTORY, samples=10)[1][0] for _ in range(200))
        explore.reset([0])
        paper.reset([0])
    assert explore.counts["explore/segments"] == 3
    assert not explore.select(POLICY_Z, HISTORY, samples=1000)[1][0]           # annealed: no forced segment


def _make_task(vae):
    return lambda n: make_kinematic_task("gototargets", vae, n, area_m=4.0, max_steps=40)


def _cfg(method: str):
    cfg = harness.preset("tiny", method=method, total_samples=400, num_envs=4, eval_episodes=2)
    return harness.HighLevelConfig(**{**cfg.__dict__, "sac": harness.SACConfig(
        **{**cfg.sac.__dict__, "warmup_samples": 200, "hidden": 16, "grad_steps": 1, "batch_size": 16})})


def test_trainer_explore_stream_is_apart_from_the_trainers_as_on_the_actor(tiny_models):
    """The trainer's rng (warm-up latents, replay sampling) and Explore's were both default_rng(seed); Explore now
    takes seed + EXPLORE_SEED_OFFSET, the seed the distributed actor gives it."""
    from services.actors.highlevel import HighLevelActorConfig, HighLevelStepper

    _, vae, prior = tiny_models
    trainer = harness.HighLevelTrainer(_cfg("explore"), _make_task(vae), 7, integ.LocalPrior(prior), log=lambda m: None)
    assert trainer.explore.rng.random() != trainer.rng.random()
    actor = HighLevelStepper(HighLevelActorConfig(seed=7, method="explore"), _make_task(vae)(2), integ.LocalPrior(prior),
                             option_length=1, gamma=0.99)
    fresh = harness.HighLevelTrainer(_cfg("explore"), _make_task(vae), 7, integ.LocalPrior(prior), log=lambda m: None)
    assert fresh.explore.rng.bit_generator.state == actor.explore.rng.bit_generator.state


def test_trainer_runs_released_explore_with_prior_warmup(tiny_models):
    """Through the harness: during the 200 warm-up samples every step is a prior step (segments back to back);
    the paper's variant follows prior samples only at eps ~ 0.1 there."""
    _, vae, prior = tiny_models
    counts = {}
    for method in ("explore-released", "explore"):
        trainer = harness.HighLevelTrainer(_cfg(method), _make_task(vae), 0, integ.LocalPrior(prior), log=lambda m: None)
        trainer.run(200)
        counts[method] = dict(trainer.explore.counts)
    assert counts["explore-released"]["explore/prior_steps"] == 200 and counts["explore-released"]["explore/policy_steps"] == 0
    assert counts["explore"]["explore/prior_steps"] < 100


def test_actor_runs_released_explore_with_prior_warmup_while_it_holds_no_policy(tiny_models):
    """On the bus the warm-up is while the actor holds version 0 (policy None): every step follows the prior; the
    paper's variant acts with uniform latents there except at eps ~ 0.1."""
    from services.actors.highlevel import HighLevelActorConfig, HighLevelStepper

    _, vae, prior = tiny_models
    counts = {}
    for method in ("explore-released", "explore"):
        actor = HighLevelStepper(HighLevelActorConfig(seed=1, method=method), _make_task(vae)(2), integ.LocalPrior(prior),
                                 option_length=1, gamma=0.99)
        for step in range(60):
            actor.step(None, torch.Generator().manual_seed(0), samples=2 * step)
        counts[method] = actor.counts(120)
    assert counts["explore-released"]["explore/prior_steps"] == 120 and counts["explore-released"]["explore/policy_steps"] == 0
    assert counts["explore"]["explore/prior_steps"] < 80


def test_compare_prior_stream_is_apart_from_the_policys_noise():
    """`lsp compare` / `lsp train highlevel` seed the in-process prior apart from the trainer's torch generator
    (both were ``seed``: the prior's draws and the policy's action noise were one stream)."""
    from lsp_core.highlevel.compare import prior_sources_for

    source = prior_sources_for("explore-released", {"prior": _prior().prior}, seed=3)
    trainer_noise = torch.Generator().manual_seed(3)              # HighLevelTrainer.generator of seed 3
    assert source.generator.initial_seed() == 3 + integ.PRIOR_SEED_OFFSET
    assert not torch.equal(torch.randn(8, generator=source.generator), torch.randn(8, generator=trainer_noise))
