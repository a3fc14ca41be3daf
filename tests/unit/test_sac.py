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
    return {"obs": obs, "actions": act, "rewards": reward.astype(np.float32), "next_obs": obs,
            "terminated": np.ones(n, np.float32)}


def _bandit_return(learner, rng):
    obs = rng.uniform(-1, 1, size=(512, 2)).astype(np.float32)
    act = learner.policy.act(torch.as_tensor(obs), deterministic=True).numpy()
    return float(-np.square(act - 0.8 * obs).sum(-1).mean())


def test_sac_learns_contextual_bandit_better_than_untrained():
    """Reward -(a - 0.8 s)^2, terminal transitions: Q must learn the reward and the policy its argmax."""
    rng = np.random.default_rng(0)
    learner = SACLearner(SACConfig(hidden=64, layers=2, lr=3e-3, init_temperature=0.01), obs_dim=2, act_dim=2, seed=0)
    replay = ReplayBuffer(5000, {"obs": (2,), "actions": (2,), "rewards": (), "next_obs": (2,), "terminated": ()})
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
    replay = ReplayBuffer(64, {"obs": (3,), "actions": (2,), "rewards": (), "next_obs": (3,), "terminated": ()})
    replay.add(obs=rng.normal(size=(64, 3)), actions=rng.uniform(-1, 1, (64, 2)), rewards=rng.normal(size=64),
               next_obs=rng.normal(size=(64, 3)), terminated=np.zeros(64))
    a.step(replay.sample(32, rng))
    b = SACLearner(SACConfig(hidden=16, layers=2), obs_dim=3, act_dim=2, seed=5)
    b.load_state_dict(a.state_dict())
    batch = replay.sample(32, rng)
    ma, mb = floats(a.step(batch)), floats(b.step(batch))
    assert ma == pytest.approx(mb, rel=1e-3), {k: (ma[k], mb[k]) for k in ma if ma[k] != mb[k]}
    with pytest.raises(ValueError, match="obs/act dims"):
        SACLearner(SACConfig(hidden=16, layers=2), obs_dim=4, act_dim=2).load_state_dict(a.state_dict())
    other_lr = SACLearner(SACConfig(hidden=16, layers=2, lr=5e-5), obs_dim=3, act_dim=2, seed=5)
    other_lr.load_state_dict(a.state_dict())            # resumed with another lr: Adam steps at the configured one
    assert {g["lr"] for opt in (other_lr.policy_opt, other_lr.critic_opt, other_lr.alpha_opt)
            for g in opt.param_groups} == {5e-5} != {a.cfg.lr}


def test_regularize_term_pulls_policy_towards_prior_samples():
    """With delta > 0 and critic-free rewards, the policy's mean moves towards the given z0 (Sec. 3.2)."""
    torch.manual_seed(0)
    learner = SACLearner(SACConfig(hidden=32, layers=2, lr=3e-3, init_temperature=1e-4), obs_dim=2, act_dim=2, seed=0)
    obs = torch.zeros(64, 2)
    z0 = torch.full((64, 2), 0.7)
    batch = {"obs": obs, "actions": torch.zeros(64, 2), "rewards": torch.zeros(64), "next_obs": obs,
             "terminated": torch.ones(64), "prior_z0": z0, "reg_weight": torch.tensor(1.0)}
    start = learner.policy.act(obs[:1], deterministic=True)
    for _ in range(200):
        learner.step(batch)
    end = learner.policy.act(obs[:1], deterministic=True)
    assert (end - 0.7).abs().max() < 0.15 < (start - 0.7).abs().max()


def test_replay_rejects_wrong_shapes_and_missing_fields():
    replay = ReplayBuffer(4, {"obs": (2,), "rewards": ()})
    with pytest.raises(ValueError, match="'obs' has shape"):
        replay.add(obs=np.zeros((3, 5)), rewards=np.zeros(3))
    with pytest.raises(ValueError, match="missing fields \\['rewards'\\]"):
        replay.add(obs=np.zeros((3, 2)))
    replay.add(obs=np.arange(10).reshape(5, 2), rewards=np.arange(5))  # wraps: capacity 4
    assert len(replay) == 4 and replay.num_added == 5 and replay.data["rewards"][0] == 4


def test_soft_q_target_hand_worked():
    """Rows: bootstrap with discount 0.9 / 0.5, a terminal row, alpha 0.5:
    row 0: 1 + 0.9 * (min(2, 3) - 0.5 * -1) = 1 + 0.9 * 2.5 = 3.25; row 1: 0 + 0.5 * (min(4, 1) - 0.5 * 2) = 0;
    row 2 (done): 2."""
    from lsp_core.highlevel.sac import soft_q_target

    target = soft_q_target(torch.tensor([1.0, 0.0, 2.0]), torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.9, 0.5, 0.7]),
                           torch.tensor([2.0, 4.0, 9.0]), torch.tensor([3.0, 1.0, 9.0]), torch.tensor([-1.0, 2.0, 5.0]),
                           0.5)
    assert torch.allclose(target, torch.tensor([3.25, 0.0, 2.0]))


def _constant_head(net, bias: float, index_bonus: float = 0.0, option_length: int = 1):
    """Make a D2RL net output ``bias`` everywhere (+ ``index_bonus`` when the step index one-hot says i = 0)."""
    with torch.no_grad():
        net.output.weight.zero_()
        net.output.bias.fill_(bias)
        if option_length > 1:  # the input skip carries the one-hot last; its column for i = 0
            net.output.weight[:, -option_length] = index_bonus


def test_learner_critic_target_and_loss_hand_worked():
    """SAC's critic regresses to r + (1 - done) discount_row (min(Q1', Q2') - alpha log pi(z'|s')) with the target
    critics at step index 0 (Sec. 3.3). Fixed nets: target Q1' = 1 + 4 [i = 0], Q2' = 2 + 4 [i = 0] (so min is Q1' = 5),
    online Q1 = 0.5, Q2 = -1; policy pi(z'|s') = tanh N(0.3, 0.2^2) per dimension; alpha 0.5; discounts 0.9, 0.6,
    0.3 != gamma; row 2 is terminal. log pi(z'|s') comes from torch.distributions at the z' the learner draws."""
    cfg = SACConfig(hidden=8, layers=2, init_temperature=0.5, option_length=3, gamma=0.99)
    learner = SACLearner(cfg, obs_dim=3, act_dim=2, seed=0)
    _constant_head(learner.critic_target.q1, 1.0, 4.0, 3)
    _constant_head(learner.critic_target.q2, 2.0, 4.0, 3)
    _constant_head(learner.critic.q1, 0.5)
    _constant_head(learner.critic.q2, -1.0)
    with torch.no_grad():
        learner.policy.trunk.output.weight.zero_()
        learner.policy.trunk.output.bias.copy_(torch.tensor([0.3, 0.3, math.log(0.2), math.log(0.2)]))
    batch = {"obs": torch.randn(3, 3), "actions": torch.rand(3, 2), "rewards": torch.tensor([1.0, -2.0, 0.5]),
             "next_obs": torch.randn(3, 3), "terminated": torch.tensor([0.0, 0.0, 1.0]),
             "discount": torch.tensor([0.9, 0.6, 0.3]), "step_index": torch.tensor([2.0, 1.0, 0.0])}
    replay_gen = torch.Generator().manual_seed(0)
    replay_gen.set_state(learner.generator.get_state())
    eps = torch.randn((3, 2), generator=replay_gen)  # the noise the learner's policy sample draws
    z_next = torch.tanh(0.3 + 0.2 * eps)
    dist = torch.distributions.TransformedDistribution(torch.distributions.Normal(torch.tensor(0.3), torch.tensor(0.2)),
                                                       [torch.distributions.TanhTransform()])
    log_pi = dist.log_prob(z_next).sum(-1)
    bootstrap = torch.tensor([0.9, 0.6, 0.0]) * (5.0 - 0.5 * log_pi)
    expected = torch.tensor([1.0, -2.0, 0.5]) + bootstrap
    state = learner.generator.get_state()
    assert torch.allclose(learner.td_target(batch), expected, atol=1e-4), (learner.td_target(batch), expected)
    learner.generator.set_state(state)
    loss, metrics = learner._critic_loss(batch)
    expected_loss = 0.5 * ((0.5 - expected).square().mean() + (-1.0 - expected).square().mean())
    assert loss.item() == pytest.approx(float(expected_loss), rel=1e-4)
    assert metrics["sac/target_mean"] == pytest.approx(float(expected.mean()), rel=1e-4)
