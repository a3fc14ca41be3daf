"""Explore / Regularize / Options (paper Section 3): schedules, Poisson-length prior segments, the
step-conditioned transitions of Sec. 3.3 on a worked example, and resuming schedules from a checkpoint."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core.highlevel import harness
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.models.dataset_prior import DatasetPrior
from lsp_core.highlevel import integrations as integ

torch.set_num_threads(1)


def test_linear_schedule_hand_computed_and_paper_defaults():
    eps = integ.LinearSchedule(0.1, 0.0, 10_000_000)
    assert eps(0) == 0.1 and eps(5_000_000) == pytest.approx(0.05) and eps(10_000_000) == 0.0 and eps(20_000_000) == 0.0
    cfg = integ.ExploreConfig()
    assert (cfg.eps_start, cfg.eps_anneal_samples, cfg.poisson_lambda) == (0.1, 10_000_000, 5.0)
    assert harness.HighLevelConfig().prior_context == 1          # Sec. 4 / Fig. 5: c = 1 for every integration
    reg = integ.RegularizeConfig()
    assert (reg.delta_start, reg.delta_anneal_samples) == (0.01, 1_000_000)
    assert integ.OptionsConfig().length == 2
    with pytest.raises(ValueError, match="over_samples"):
        integ.LinearSchedule(1.0, 0.0, 0)


def test_explore_follows_prior_segments_of_poisson_length():
    """eps = 1: every idle env starts a prior segment of k ~ Poisson(5) steps (k = 0: one policy step).

    Segments are dataset snippets, so every prior latent is a row of the data; mean length of the
    non-empty segments is lambda / (1 - exp(-lambda)) = 5.034.
    """
    rng = np.random.default_rng(0)
    data = rng.uniform(-1, 1, size=(500, 4)).astype(np.float32)
    cfg = integ.ExploreConfig(eps_start=1.0, eps_anneal_samples=10**9)
    explore = integ.Explore(cfg, integ.LocalPrior(DatasetPrior([data])), num_envs=1, latent_dim=4, seed=0)
    policy_z = np.full((1, 4), 5.0, np.float32)  # outside the data: marks policy steps
    for _ in range(6000):
        z, from_prior = explore.select(policy_z, np.zeros((1, 1, 4), np.float32), samples=0)
        if from_prior[0]:
            assert np.isclose(data, z[0]).all(-1).any()
        else:
            assert (z == 5.0).all()
    counts = explore.counts
    assert counts["explore/prior_steps"] / counts["explore/segments"] == pytest.approx(5 / (1 - np.exp(-5)), rel=0.08)
    assert 0 < counts["explore/policy_steps"] < 0.03 * 6000  # P(k = 0) = exp(-5) per idle step
    never = integ.Explore(integ.ExploreConfig(eps_start=0.0), integ.LocalPrior(DatasetPrior([data])), 1, 4)
    assert not any(never.select(policy_z, np.zeros((1, 1, 4), np.float32), 0)[1][0] for _ in range(50))


def test_step_conditioned_transitions_worked_example():
    """k = 3, rewards 1, 0, 2, gamma 0.5 (Sec. 3.3): i=0: R = 1 + 0.5*0 + 0.25*2 = 1.5, discount 0.125;
    i=1: R = 0 + 0.5*2 = 1, discount 0.25; i=2: R = 2, discount 0.5; all bootstrap from s_3."""
    pending = harness.OptionSteps(1)
    for i, r in enumerate([1.0, 0.0, 2.0]):
        pending.add(0, np.array([i], np.float32), np.array([9.0]), i, r, np.zeros((1, 1)), 0)
    rows = {int(r["step_index"]): r for r in pending.flush(0, np.array([3.0]), False, 0.5)}
    assert [rows[i]["rewards"] for i in range(3)] == [1.5, 1.0, 2.0]
    assert [rows[i]["discount"] for i in range(3)] == [0.125, 0.25, 0.5]
    assert all(rows[i]["next_obs"][0] == 3.0 and rows[i]["obs"][0] == i for i in range(3))


def test_options_continue_deterministically_with_the_prior_and_repeat_repeats(tiny_models):
    _, _, prior = tiny_models
    first = np.tanh(np.random.default_rng(0).normal(size=(2, 32))).astype(np.float32)
    opts = integ.OptionController(integ.OptionsConfig(3, "prior"), 2, 32, integ.LocalPrior(prior))
    opts.begin(np.arange(2), first, np.zeros((2, 1, 32), np.float32))
    expected = prior.sample(torch.as_tensor(first)[:, None], 2, temperature=0.0).numpy()
    steps = [opts.next() for _ in range(3)]
    assert np.allclose(steps[0][0], first) and np.allclose(steps[1][0], expected[:, 0], atol=1e-5)
    assert np.allclose(steps[2][0], expected[:, 1], atol=1e-5) and [s[1].tolist() for s in steps] == [[0, 0], [1, 1], [2, 2]]
    assert opts.needs_decision.all()
    rep = integ.OptionController(integ.OptionsConfig(2, "repeat"), 2, 32)
    rep.begin(np.arange(2), first, np.zeros((2, 1, 32), np.float32))
    assert np.allclose(rep.next()[0], first) and np.allclose(rep.next()[0], first)


def test_regularize_adds_prior_samples_and_anneals_delta(tiny_models):
    _, _, prior = tiny_models
    reg = integ.Regularize(integ.RegularizeConfig(delta_start=0.01, delta_anneal_samples=1000), integ.LocalPrior(prior))
    batch = {"context": torch.zeros(5, 8, 32), "obs": torch.zeros(5, 3)}
    out = reg.augment(batch, samples=250)
    assert out["prior_z0"].shape == (5, 32) and float(out["reg_weight"]) == pytest.approx(0.0075)
    assert (out["prior_z0"].abs() < 1).all() and "prior_z0" not in reg.augment(batch, samples=1000)


def test_trainer_restored_from_checkpoint_continues_its_schedules(tiny_models):
    _, vae, prior = tiny_models
    cfg = harness.preset("tiny", method="explore", total_samples=4000, num_envs=4, eval_episodes=2)
    cfg = harness.HighLevelConfig(**{**cfg.__dict__, "sac": harness.SACConfig(**{**cfg.sac.__dict__, "warmup_samples": 200,
                                                                                  "hidden": 16, "grad_steps": 2})})

    def make_task(n):
        return make_kinematic_task("gototargets", vae, n, area_m=4.0, max_steps=50)

    first = harness.HighLevelTrainer(cfg, make_task, 0, integ.LocalPrior(prior), log=lambda m: None)
    first.run(600)
    state = first.state_dict()
    second = harness.HighLevelTrainer(cfg, make_task, 0, integ.LocalPrior(prior), log=lambda m: None)
    assert second.explore.eps(second.samples) == pytest.approx(0.1)
    second.load_state_dict(state)
    assert second.samples == first.samples == 600 and second.learner.version == first.learner.version > 0
    assert second.explore.eps(second.samples) == pytest.approx(0.1 * (1 - 600 / 2000))   # over half the budget
    assert second.curve == first.curve
