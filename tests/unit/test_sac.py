"""High-level SAC (App. C.4): log-density against torch.distributions, losses on hand-checked cases,
save/load round trip, and learning a contextual bandit better than the untrained policy."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lsp_core.hardware import floats
from lsp_core.highlevel.replay import ReplayBuffer
from lsp_core.highlevel.sac import SACConfig, SACLearner, tanh_gaussian_log_prob

torch.set_num_threads(1)


def test_sac_config_defaults_are_the_paper_table():
    cfg = SACConfig()
    assert (cfg.lr, cfg.batch_size, cfg.replay_size, cfg.samples_per_update, cfg.grad_steps, cfg.warmup_samples,
            cfg.init_temperature, cfg.num_actors, cfg.hidden, cfg.layers) == (1e-4, 256, 5_000_000, 300, 50, 10_000,
                                                                               1.0, 5, 256, 4)
    with pytest.raises(ValueError, match="batch_size"):
        SACConfig(batch_size=0)


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g) * 0.3
    u = torch.randn(5, 3, generator=g)
    dist = torch.distributions.TransformedDistribution(torch.distributions.Normal(mean, log_std.exp()),
                                                       [torch.distributions.TanhTransform()])
    ref = dist.log_prob(torch.tanh(u)).sum(-1)
    assert torch.allclose(tanh_gaussian_log_prob(mean, log_std, u), ref, atol=1e-4)


def test_policy_log_prob_of_given_action_inverts_tanh():
    learner = SACLearner(SACConfig(hidden=16, layers=2), obs_dim=4, act_dim=2, seed=0)
    obs = torch.randn(6, 4)
    z, logp = learner.policy.sample(obs)
    assert torch.allclose(learner.policy.log_prob(obs, z), logp, atol=1e-3)


def _bandit_batch(rng, n, learner=None):
    obs = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    reward = -np.square(act - 0.8 * obs).sum(-1)
    return {"obs": obs, "action": act, "reward": reward.astype(np.float32), "next_obs": obs,
            "done": np.ones(n, np.float32)}


def _bandit_return(learner, rng):
    obs = rng.uniform(-1, 1, size=(512, 2)).astype(np.float32)
    act = learner.policy.act(torch.as_tensor(obs), deterministic=True).numpy()
    return float(-np.square(act - 0.8 * obs).sum(-1).mean())


def test_sac_learns_contextual_bandit_better_than_untrained():
    """Reward -(a - 0.8 s)^2, terminal transitions: Q must learn the reward and the policy its argmax."""
    rng = np.random.default_rng(0)
    learner = SACLearner(SACConfig(hidden=64, layers=2, lr=3e-3, init_temperature=0.01), obs_dim=2, act_dim=2, seed=0)
    replay = ReplayBuffer(5000, {"obs": (2,), "action": (2,), "reward": (), "next_obs": (2,), "done": ()})
    replay.add(**_bandit_batch(rng, 5000))
    before = _bandit_return(learner, np.random.default_rng(1))
    for _ in range(600):
        metrics = learner.step(replay.sample(128, rng))
    after = _bandit_return(learner, np.random.default_rng(1))
    assert after > before + 0.1 and after > -0.1, (before, after)
    assert math.isfinite(metrics["loss/critic"]) and metrics["sac/version"] == 600


def test_sac_state_dict_round_trip_and_refuses_other_shapes():
    a = SACLearner(SACConfig(hidden=16, layers=2), obs_dim=3, act_dim=2, seed=0)
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(64, {"obs": (3,), "action": (2,), "reward": (), "next_obs": (3,), "done": ()})
    replay.add(obs=rng.normal(size=(64, 3)), action=rng.uniform(-1, 1, (64, 2)), reward=rng.normal(size=64),
               next_obs=rng.normal(size=(64, 3)), done=np.zeros(64))
    a.step(replay.sample(32, rng))
    b = SACLearner(SACConfig(hidden=16, layers=2), obs_dim=3, act_dim=2, seed=5)
    b.load_state_dict(a.state_dict())
    batch = replay.sample(32, rng)
    ma, mb = floats(a.step(batch)), floats(b.step(batch))
    assert ma == pytest.approx(mb, rel=1e-3), {k: (ma[k], mb[k]) for k in ma if ma[k] != mb[k]}
    with pytest.raises(ValueError, match="obs/act dims"):
        SACLearner(SACConfig(hidden=16, layers=2), obs_dim=4, act_dim=2).load_state_dict(a.state_dict())


def test_regularize_term_pulls_policy_towards_prior_samples():
    """With delta > 0 and critic-free rewards, the policy's mean moves towards the given z0 (Sec. 3.2)."""
    torch.manual_seed(0)
    learner = SACLearner(SACConfig(hidden=32, layers=2, lr=3e-3, init_temperature=1e-4), obs_dim=2, act_dim=2, seed=0)
    obs = torch.zeros(64, 2)
    z0 = torch.full((64, 2), 0.7)
    batch = {"obs": obs, "action": torch.zeros(64, 2), "reward": torch.zeros(64), "next_obs": obs,
             "done": torch.ones(64), "prior_z0": z0, "reg_weight": torch.tensor(1.0)}
    start = learner.policy.act(obs[:1], deterministic=True)
    for _ in range(200):
        learner.step(batch)
    end = learner.policy.act(obs[:1], deterministic=True)
    assert (end - 0.7).abs().max() < 0.15 < (start - 0.7).abs().max()


def test_replay_rejects_wrong_shapes_and_missing_fields():
    replay = ReplayBuffer(4, {"obs": (2,), "reward": ()})
    with pytest.raises(ValueError, match="'obs' has shape"):
        replay.add(obs=np.zeros((3, 5)), reward=np.zeros(3))
    with pytest.raises(ValueError, match="missing fields \\['reward'\\]"):
        replay.add(obs=np.zeros((3, 2)))
    replay.add(obs=np.arange(10).reshape(5, 2), reward=np.arange(5))  # wraps: capacity 4
    assert len(replay) == 4 and replay.num_added == 5 and replay.data["reward"][0] == 4
