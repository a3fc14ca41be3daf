"""V-MPO at a time-limit truncation (Song et al. Sec. 4.2; paper App. C.3): the n-step target of a truncated step
bootstraps from V of the episode's true final observation, which the actor sends with the unroll, not from V(s_t)
and not from the next episode's first observation that follows it in the unroll."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core import wire
from lsp_core.lowlevel.vmpo import Unroll, nstep_returns, split_unroll_columns, truncation_values
from services.actors.lowlevel import ActorConfig, EpisodeStats, collect_unroll, make_envs, obs_spec_from_env
from lsp_core.lowlevel.batcher import _COLUMN_KEYS
from services.learner.service import make_vmpo

torch.set_num_threads(1)


def test_nstep_targets_with_a_truncation_in_the_middle_by_hand():
    """T = 3, gamma = 0.5, rewards 1, 2, 3, V(s_0..s_3) = 0.5, 0.5, 0.5, 10; the episode is cut by its time limit after
    step 1 and V(final obs of that episode) = 4:
    G_2 = 3 + 0.5 * 10 = 8 (a new episode: its own bootstrap), G_1 = 2 + 0.5 * 4 = 4, G_0 = 1 + 0.5 * G_1 = 3.
    The old target, V(s_1) = 0.5 in place of V(final): G_1 = 2.25, G_0 = 2.125."""
    rewards = torch.tensor([1.0, 2.0, 3.0]).reshape(3, 1, 1)
    values = torch.tensor([0.5, 0.5, 0.5, 10.0]).reshape(4, 1, 1)
    none = torch.zeros(3, 1, dtype=torch.bool)
    trunc = torch.tensor([[False], [True], [False]])
    final = torch.tensor([99.0, 4.0, 99.0]).reshape(3, 1, 1)        # read only at the truncated step
    out = nstep_returns(rewards, values, none, trunc, 0.5, final).flatten().tolist()
    assert out == pytest.approx([3.0, 4.0, 8.0])
    assert nstep_returns(rewards, values, none, trunc, 0.5).flatten().tolist() == pytest.approx([2.125, 2.25, 8.0])
    # two terms, a termination at step 0 and the truncation at step 1: G_0 = r_0 alone
    rewards2 = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]]).reshape(3, 1, 2)
    final2 = torch.tensor([[0.0, 0.0], [4.0, 40.0], [0.0, 0.0]]).reshape(3, 1, 2)
    term = torch.tensor([[True], [False], [False]])
    out2 = nstep_returns(rewards2, torch.zeros(4, 1, 2), term, trunc, 0.5, final2)
    assert out2[:, 0].flatten().tolist() == pytest.approx([1.0, 10.0, 4.0, 40.0, 3.0, 30.0])


@pytest.fixture(scope="module")
def truncated_unroll(small_store):
    """A real tracking unroll of 8 steps for 2 envs whose episodes hit a 5-step time limit (truncated at t = 4)."""
    envs = make_envs("tracking", 2, 0, str(small_store.path), use_latents=False, max_steps=5,
                     termination_error_threshold=1e9)   # only the time limit ends an episode
    spec = obs_spec_from_env(make_envs("tracking", 1, 0, str(small_store.path), use_latents=False))
    learner, _ = make_vmpo(spec, "tiny", {}, 10, seed=0)
    cfg = ActorConfig(envs_per_actor=2, unroll_len=8)
    obs = envs.reset()
    unroll, _ = collect_unroll(cfg, envs, learner.policy, obs, torch.Generator().manual_seed(0), EpisodeStats(2))
    return unroll, learner


def test_actor_sends_the_true_final_observation_of_truncated_steps(truncated_unroll):
    unroll, _ = truncated_unroll
    assert unroll["truncated"][4].all() and unroll["truncated"].sum() == 2 and not unroll["terminated"].any()
    assert unroll["final_index"].tolist() == [[4, 0], [4, 1]]
    # the unroll's next observation is the new episode's first; the final one is the ended episode's last
    assert not np.allclose(unroll["final_obs_policy"], unroll["obs_policy"][5])
    decoded = wire.decode(wire.encode("unroll", actor_id=0, policy_version=0, seq=0, **unroll), expect="unroll")
    assert np.array_equal(decoded["final_obs_value_extra"], unroll["final_obs_value_extra"])
    bad = {**unroll, "final_index": unroll["final_index"][:1], "final_obs_policy": unroll["final_obs_policy"][:1],
           "final_obs_value_extra": unroll["final_obs_value_extra"][:1]}
    with pytest.raises(wire.WireError, match="final_index"):
        wire.decode(wire.encode("unroll", actor_id=0, policy_version=0, seq=0, **bad), expect="unroll")


def test_learner_bootstraps_the_truncated_step_from_v_of_the_final_observation(truncated_unroll):
    unroll, learner = truncated_unroll
    batch = Unroll.from_arrays([unroll])
    with torch.no_grad():
        values = learner.critic(batch.obs_value)
        final_values, fallback = truncation_values(learner.critic, batch, values)
        final_obs = torch.from_numpy(np.concatenate([unroll["final_obs_policy"], unroll["final_obs_value_extra"]], -1))
        expected = learner.critic(final_obs)                              # V(final obs) of env 0 and env 1
    assert fallback == 0
    assert torch.allclose(final_values[4], expected, atol=1e-6)
    assert not torch.allclose(final_values[4], values[4]) and not torch.allclose(final_values[4], values[5])
    returns = nstep_returns(batch.rewards, values, batch.terminated, batch.truncated, 0.95, final_values)
    assert torch.allclose(returns[4], batch.rewards[4] + 0.95 * expected, atol=1e-5)
    assert torch.allclose(returns[3], batch.rewards[3] + 0.95 * returns[4], atol=1e-5)
    assert learner.step(batch)["train/truncations_without_final_obs"] == 0


def test_splitting_an_unroll_by_envs_keeps_each_final_observation_with_its_env(truncated_unroll):
    unroll, _ = truncated_unroll
    head, rest = split_unroll_columns(unroll, 1, _COLUMN_KEYS)
    assert head["final_index"].tolist() == [[4, 0]] and rest["final_index"].tolist() == [[4, 0]]
    assert np.array_equal(rest["final_obs_policy"][0], unroll["final_obs_policy"][1])
    whole, parts = Unroll.from_arrays([unroll]), Unroll.from_arrays([head, rest])
    assert torch.equal(whole.final_obs_value, parts.final_obs_value) and torch.equal(whole.final_known, parts.final_known)
