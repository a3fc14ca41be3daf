"""One rule for the prior's context (paper Sec. 3): c past latents, the same in-process and distributed;
right after a reset the prior sees only its start token (what reaches the model is inspected with a
forward hook on the real Transformer's latent embedding); the distributed actor's step logic and the
in-process trainer produce the same Options transitions for the same seeds."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lsp_core.highlevel import harness
from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.methods import DISTRIBUTED_METHODS, METHODS, NO_PRIOR_METHODS, method

torch.set_num_threads(1)


class _EmbedInputs:
    """Records the latents the Transformer embeds when a sampling call starts (the context it conditions on)."""

    def __init__(self, prior) -> None:
        self.calls: list[np.ndarray] = []
        self.handle = prior.embed.register_forward_hook(
            lambda mod, args, out: self.calls.append(args[0].detach().numpy().copy()))

    def close(self) -> None:
        self.handle.remove()


def test_sample_ragged_gives_reset_rows_the_start_token_only(tiny_models):
    """Rows with 0 real latents are sampled exactly as a context of length 0 (the start token), never as zeros."""
    prior = tiny_models[2]
    rng = np.random.default_rng(0)
    context = np.tanh(rng.normal(size=(3, 2, prior.latent_dim))).astype(np.float32)
    context[0] = 0.0                                     # env 0 was just reset: its history holds no latents
    lengths = np.array([0, 1, 2])
    out = integ.sample_ragged(prior, context, lengths, 1, temperature=0.0)
    alone = [prior.sample(torch.as_tensor(context[i:i + 1, 2 - n:]), 1, temperature=0.0).numpy()
             for i, n in enumerate(lengths)]
    np.testing.assert_allclose(out, np.concatenate(alone), atol=1e-6)
    as_zeros = prior.sample(torch.as_tensor(context[:1, 1:]), 1, temperature=0.0).numpy()   # a zero "latent"
    assert np.abs(out[0] - as_zeros).max() > 1e-4        # the rule changes what the prior is asked
    with pytest.raises(ValueError, match="lengths must lie in"):
        integ.sample_ragged(prior, context, np.array([0, 1, 3]), 1)


def test_after_a_reset_the_prior_sees_the_start_token(tiny_models):
    """Options k = 2, c = 2 on a task whose episodes last 3 steps: the first decision of every episode
    conditions the prior on the first latent alone (embed input [m,1,D] = first); a decision with history
    conditions on [z_prev, first]; the transition of an episode's first step records context_len 0."""
    _, vae, prior = tiny_models
    dim = prior.latent_dim
    task = make_kinematic_task("gototargets", vae, 2, area_m=4.0, max_steps=3)
    ctrl = integ.OptionController(integ.OptionsConfig(2, "prior"), 2, dim, integ.LocalPrior(prior))
    stepper = harness.TransferStepper(task, ctrl, None, 2, 0.9, [5, 6])
    rng = np.random.default_rng(1)
    firsts, executed, rows = [], [], []
    seen = _EmbedInputs(prior)
    try:
        for _ in range(6):                               # decisions at steps 0, 2 (history 2), 3 (reset), 5
            def choose(obs):
                firsts.append(rng.uniform(-1, 1, (len(obs), dim)).astype(np.float32))
                return firsts[-1]
            transitions, _, _ = stepper.step(choose, 0)
            executed.append(stepper.history.latents[:, -1].copy())      # zeros once an episode ended
            rows += transitions
    finally:
        seen.close()
    assert len(seen.calls) == len(firsts) == 4
    np.testing.assert_array_equal(seen.calls[0], firsts[0][:, None])          # after the reset: first latent only
    np.testing.assert_array_equal(seen.calls[1], np.stack([executed[1], firsts[1]], axis=1))   # [z_1, first]
    np.testing.assert_array_equal(seen.calls[2], firsts[2][:, None])          # episode ended at step 2: reset
    lens = sorted({int(r["context_len"]) for r in rows if r["step_index"] == 0})
    assert lens == [0, 2] and all((r["context_len"] == 0) == (np.abs(r["context"]).sum() == 0) for r in rows)


def test_explore_right_after_reset_conditions_on_nothing(tiny_models):
    """Explore with eps = 1 on fresh envs: the prior's sampling starts from the start token (embed input of
    time length 0), then each further latent is fed one at a time."""
    prior = tiny_models[2]
    dim = prior.latent_dim
    explore = integ.Explore(integ.ExploreConfig(eps_start=1.0, poisson_lambda=3.0), integ.LocalPrior(prior), 3, dim, seed=2)
    history = integ.LatentHistory(3, 4, dim)
    history.push(np.full((3, dim), 0.5, np.float32))
    history.reset([0, 1, 2])
    seen = _EmbedInputs(prior)
    try:
        _, from_prior = explore.select(np.zeros((3, dim), np.float32), history.latents, 0, history.lengths)
    finally:
        seen.close()
    assert from_prior.any() and seen.calls[0].shape[1] == 0        # no latent reached the model: start token only
    assert all(call.shape[1] == 1 for call in seen.calls[1:])       # later calls feed sampled latents one by one


def test_actor_step_logic_and_harness_give_identical_options_transitions(tiny_models):
    """For one seed, the in-process trainer (HighLevelTrainer) and the distributed actor's stepper
    (HighLevelStepper) with the same policy, generator seed and a local prior emit the same transitions."""
    from services.actors.highlevel import HighLevelActorConfig, HighLevelStepper

    _, vae, prior = tiny_models
    seed, steps, n = 4, 10, 3
    base = harness.preset("tiny", method="options", num_envs=n, eval_episodes=1, total_samples=10_000, prior_context=2)
    sac = dataclasses.replace(base.sac, warmup_samples=0, batch_size=5_000, hidden=16)   # policy acts, no update
    cfg = dataclasses.replace(base, sac=sac)

    def make_task(m):
        return make_kinematic_task("gototargets", vae, m, area_m=4.0, max_steps=4)

    trainer = harness.HighLevelTrainer(cfg, make_task, seed, integ.LocalPrior(prior, seed=9), log=lambda m: None)
    for _ in range(steps):
        trainer._env_step()
        trainer._update()
    assert trainer.learner.version == 0                              # nothing trained: the policies stay equal

    actor_cfg = HighLevelActorConfig(envs=n, batch_steps=steps, method="options", seed=seed)
    actor = HighLevelStepper(actor_cfg, make_task(n), integ.LocalPrior(prior, seed=9), cfg.option_length, sac.gamma,
                             prior_context=2)
    fields, taken = actor.collect(trainer.learner.policy, torch.Generator().manual_seed(seed), samples=0)
    count = len(trainer.replay)
    assert taken == steps * n and count == len(fields["obs"]) > n
    for name in ("obs", "actions", "rewards", "next_obs", "step_index", "discount"):   # one record, the same names
        np.testing.assert_array_equal(trainer.replay.data[name][:count], fields[name], err_msg=name)
    np.testing.assert_array_equal(trainer.replay.data["terminated"][:count], fields["terminated"].astype(np.float32))


def test_method_table_is_what_every_path_reads():
    from services.actors import highlevel as actor
    from services.launch import highlevel as launch
    from services.learner import sac

    assert harness.METHODS == tuple(METHODS) and actor.METHODS == DISTRIBUTED_METHODS == launch.DISTRIBUTED_METHODS
    assert launch.NO_PRIOR_METHODS == NO_PRIOR_METHODS == ("none", "repeat", "raw")
    assert set(DISTRIBUTED_METHODS) == {"none", "explore", "explore-released", "regularize", "options", "repeat"}
    opt, rep, reg = method("options"), method("repeat"), method("regularize")
    assert (opt.option_length, rep.continuation, reg.learner_prior, reg.actor_prior) == (2, "repeat", True, False)
    with pytest.raises(ValueError, match="unknown distributed high-level method 'raw'"):
        method("raw", distributed=True)
    with pytest.raises(ValueError, match="'raw' is not one of"):
        sac.SACPluginConfig(method="raw")
