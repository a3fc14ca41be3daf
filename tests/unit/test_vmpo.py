"""V-MPO losses against hand-worked 3-sample examples and torch.distributions; learner behaviour."""
import copy
import math

import numpy as np
import pytest
import torch

from lsp_core.hardware import floats
from lsp_core.models.d2rl import GaussianPolicy, MultiHeadValue, policy_from_arch
from lsp_core.lowlevel.vmpo import (Unroll, VMPOConfig, VMPOLearner, diag_gaussian_kl, gaussian_kl_loss, gaussian_log_prob,
                              nstep_returns, scheduled_lr, temperature_loss, top_half_weights, weighted_log_prob_loss)

torch.set_num_threads(1)


def test_top_half_weights_three_samples():
    adv = torch.tensor([1.0, 3.0, 2.0])
    weights, mask = top_half_weights(adv, torch.tensor(0.0))     # eta = 1; ceil(1.5) = 2 samples kept
    assert mask.tolist() == [False, True, True]
    e3, e2 = math.exp(3), math.exp(2)
    assert weights.tolist() == pytest.approx([0.0, e3 / (e3 + e2), e2 / (e3 + e2)], abs=1e-6)
    weights_hot, _ = top_half_weights(adv, torch.tensor(math.log(2.0)))   # eta = 2 flattens them
    assert weights_hot[1] == pytest.approx(math.exp(1.5) / (math.exp(1.5) + math.exp(1.0)), abs=1e-6)


def test_temperature_loss_value_and_gradient_three_samples():
    adv = torch.tensor([1.0, 3.0, 2.0])
    log_eta = torch.tensor(0.0, requires_grad=True)
    _, mask = top_half_weights(adv, log_eta)
    loss = temperature_loss(adv, mask, log_eta, eps_eta=0.1)
    expected = 0.1 + math.log((math.exp(3) + math.exp(2)) / 2)          # eta * eps + eta * log mean exp(A / eta)
    assert float(loss.detach()) == pytest.approx(expected, abs=1e-6)
    loss.backward()
    psi3 = math.exp(3) / (math.exp(3) + math.exp(2))
    # d/d log(eta) at eta = 1: eps + log mean exp(A) - sum psi * A
    assert float(log_eta.grad) == pytest.approx(expected - (3 * psi3 + 2 * (1 - psi3)), abs=1e-6)


def test_weighted_log_prob_loss_three_samples():
    loss = weighted_log_prob_loss(torch.tensor([-1.0, -2.0, -4.0]), torch.tensor([0.0, 0.75, 0.25]))
    assert float(loss) == pytest.approx(0.75 * 2 + 0.25 * 4)


def test_nstep_returns_three_steps():
    rewards = torch.tensor([1.0, 2.0, 3.0]).reshape(3, 1, 1)
    values = torch.tensor([0.5, 0.5, 0.5, 10.0]).reshape(4, 1, 1)
    none = torch.zeros(3, 1, dtype=torch.bool)
    at_one = torch.tensor([[False], [True], [False]])
    plain = nstep_returns(rewards, values, none, none, 0.5).flatten().tolist()
    assert plain == pytest.approx([4.0, 6.0, 8.0])                     # 3 + .5*10, 2 + .5*8, 1 + .5*6
    assert nstep_returns(rewards, values, at_one, none, 0.5).flatten().tolist() == pytest.approx([2.0, 2.0, 8.0])
    assert nstep_returns(rewards, values, none, at_one, 0.5).flatten().tolist() == pytest.approx([2.125, 2.25, 8.0])


def test_nstep_returns_per_reward_term():
    rewards = torch.tensor([[1.0, 10.0], [2.0, 20.0]]).reshape(2, 1, 2)
    values = torch.zeros(3, 1, 2)
    none = torch.zeros(2, 1, dtype=torch.bool)
    out = nstep_returns(rewards, values, none, none, 1.0)
    assert out[0, 0].tolist() == pytest.approx([3.0, 30.0])


def test_diag_gaussian_kl_matches_torch_distributions():
    gen = torch.Generator().manual_seed(0)
    mp, mq = torch.randn(3, 4, generator=gen), torch.randn(3, 4, generator=gen)
    sp, sq = torch.rand(3, 4, generator=gen) + 0.1, torch.rand(3, 4, generator=gen) + 0.1
    ref = torch.distributions.kl_divergence(torch.distributions.Independent(torch.distributions.Normal(mp, sp), 1),
                                            torch.distributions.Independent(torch.distributions.Normal(mq, sq), 1))
    assert torch.allclose(diag_gaussian_kl(mp, sp, mq, sq), ref, atol=1e-5)


def test_gaussian_kl_loss_decoupled_hand_values_and_dual_gradient():
    old = (torch.zeros(3, 1), torch.ones(3, 1))
    mean_new = torch.ones(3, 1, requires_grad=True)
    std_new = torch.full((3, 1), 2.0, requires_grad=True)
    log_alpha = (torch.tensor(0.0, requires_grad=True), torch.tensor(math.log(2.0), requires_grad=True))
    loss, stats = gaussian_kl_loss(old, (mean_new, std_new), log_alpha, (0.1, 0.01))
    kl_mu, kl_sigma = 0.5, math.log(2) + 1 / 8 - 0.5                     # (1-0)^2/2; log2 + 1/(2*4) - 1/2
    assert stats["kl/mu"] == pytest.approx(kl_mu, abs=1e-6)
    assert stats["kl/sigma"] == pytest.approx(kl_sigma, abs=1e-6)
    assert float(loss.detach()) == pytest.approx(1.0 * 0.1 + 2.0 * 0.01, abs=1e-6)   # alpha*(eps - sg KL) + sg(alpha)*KL
    loss.backward()
    assert float(log_alpha[0].grad) == pytest.approx(1.0 * (0.1 - kl_mu), abs=1e-6)
    assert float(log_alpha[1].grad) == pytest.approx(2.0 * (0.01 - kl_sigma), abs=1e-6)
    assert float(mean_new.grad.sum()) == pytest.approx(1.0 * 1.0, abs=1e-6)   # d/dmu of mean KL_mu = (mu - 0)/3 each


def test_gaussian_log_prob_matches_torch():
    mean, std, act = torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.5]]), torch.tensor([[0.3, -0.2]])
    ref = torch.distributions.Normal(mean, std).log_prob(act).sum(-1)
    assert torch.allclose(gaussian_log_prob(mean, std, act), ref)


def test_config_rejects_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="eps_eta"):
        VMPOConfig(eps_eta=0.0)
    with pytest.raises(ValueError, match="top_fraction"):
        VMPOConfig(top_fraction=1.5)
    with pytest.raises(ValueError, match="nonsense"):
        VMPOConfig.from_dict({"nonsense": 1})


def _bandit(batch, gen, w):
    """One-step tracking problem: reward terms -(a_i - tanh(W x)_i)^2, each step terminal."""
    x = torch.randn(2, batch, 4, generator=gen)
    return x, torch.tanh(x[0] @ w)


def _learner(seed=0, **overrides):
    torch.manual_seed(seed)
    cfg = VMPOConfig(**{"hidden": 32, "layers": 2, "lr": 3e-3, "dual_lr": 1e-2, "target_update_interval": 10,
                        "eps_alpha_sigma": 1e-3, **overrides})
    return VMPOLearner(cfg, GaussianPolicy(4, 2, 32, 2, init_std=0.5), MultiHeadValue(4, 2, 32, 2))


def _bandit_batch(learner, gen, w, batch=64):
    x, target = _bandit(batch, gen, w)
    with torch.no_grad():
        mean, std = learner.policy(x[0])
        actions = mean + std * torch.randn(mean.shape, generator=gen)
    rewards = -(actions - target) ** 2
    done = torch.ones(1, batch, dtype=torch.bool)
    return Unroll(x, x, actions[None], rewards[None], done, torch.zeros_like(done))


def _mean_reward(learner, gen, w):
    x, target = _bandit(512, gen, w)
    with torch.no_grad():
        mean, _ = learner.policy(x[0])
    return float(-((mean - target) ** 2).sum(-1).mean())


def test_vmpo_learner_improves_over_its_untrained_policy():
    gen = torch.Generator().manual_seed(1)
    w = torch.randn(4, 2, generator=gen)
    learner = _learner()
    before = _mean_reward(learner, torch.Generator().manual_seed(7), w)
    for _ in range(150):
        metrics = learner.step(_bandit_batch(learner, gen, w))
    after = _mean_reward(learner, torch.Generator().manual_seed(7), w)
    assert all(math.isfinite(v) for v in metrics.values())
    assert after > before + 0.5 * abs(before), (before, after)
    assert learner.version == 150


def test_vmpo_learner_resume_reproduces_the_next_update():
    gen = torch.Generator().manual_seed(2)
    w = torch.randn(4, 2, generator=gen)
    first = _learner(seed=3)
    for _ in range(12):
        first.step(_bandit_batch(first, gen, w))
    state = copy.deepcopy(first.state_dict())          # a checkpoint does not share tensors with the live learner
    second = _learner(seed=99)
    second.load_state_dict(state)
    batch = _bandit_batch(first, gen, w)
    a, b = first.step(batch), second.step(batch)
    assert floats(a) == pytest.approx(floats(b), rel=1e-5, abs=1e-6)
    assert second.version == 13
    for p, q in zip(first.policy.parameters(), second.policy.parameters()):
        assert torch.allclose(p, q)


def _saved_after_five_updates(seed):
    """(learner after 5 bandit updates, a deep copy of its checkpoint, the batch generator, the bandit's W)."""
    gen = torch.Generator().manual_seed(seed)
    w = torch.randn(4, 2, generator=gen)
    saved = _learner(seed=3)
    for _ in range(5):
        saved.step(_bandit_batch(saved, gen, w))
    return saved, copy.deepcopy(saved.state_dict()), gen, w


def _largest_move(learner, before):
    """The largest change of any policy weight from ``before``."""
    return max((p - q).abs().max().item() for p, q in zip(learner.policy.parameters(), before))


def test_vmpo_resume_with_another_learning_rate_steps_at_the_configured_one():
    """A checkpoint restores Adam's moments, not its step size: a learner configured with lr 1e-3 that resumes a
    run saved at lr 3e-3 takes the lr 1e-3 step (and the same for the duals' optimiser)."""
    saved, state, gen, w = _saved_after_five_updates(5)
    resumed = _learner(seed=3, lr=1e-3, dual_lr=2e-3)
    resumed.load_state_dict(state)
    assert [g["lr"] for g in resumed.optimizer.param_groups] == [1e-3]
    assert [g["lr"] for g in resumed.dual_optimizer.param_groups] == [2e-3]
    same_lr = _learner(seed=3)
    same_lr.load_state_dict(copy.deepcopy(state))
    batch = _bandit_batch(saved, gen, w)
    before = [p.detach().clone() for p in resumed.policy.parameters()]
    resumed.step(batch)
    same_lr.step(batch)
    # Adam's first steps move each weight by about lr: the resumed learner's moves are a third of the saved lr's
    assert _largest_move(resumed, before) == pytest.approx(_largest_move(same_lr, before) / 3, rel=0.05)


def test_scheduled_lr_falls_linearly_then_holds():
    """Hand-computed: lr 1e-4 falling to a fifth over 100 updates is 1e-4 at 0, 6e-5 at 50, 2e-5 at 100 and after;
    lr_decay_updates 0 (the paper's constant rate) is 1e-4 everywhere."""
    cfg = VMPOConfig(lr=1e-4, lr_decay_updates=100, lr_final_fraction=0.2)
    assert [scheduled_lr(cfg, u) for u in (0, 50, 100, 5000)] == pytest.approx([1e-4, 6e-5, 2e-5, 2e-5], rel=1e-12)
    assert {scheduled_lr(VMPOConfig(lr=1e-4), u) for u in (0, 50, 10**6)} == {1e-4}
    with pytest.raises(ValueError, match="lr_final_fraction"):
        VMPOConfig(lr_final_fraction=0.0)
    with pytest.raises(ValueError, match="lr_decay_updates"):
        VMPOConfig(lr_decay_updates=-1)


def test_vmpo_learner_steps_at_the_scheduled_lr_also_after_resuming():
    """Halfway through a 10-update decay to 0.2, the update is 0.6 times the size a constant-lr learner takes from
    the same state; a learner resumed from that checkpoint carries the scheduled lr, not the configured one."""
    saved, state, gen, w = _saved_after_five_updates(6)
    decaying = _learner(seed=3, lr_decay_updates=10, lr_final_fraction=0.2)
    decaying.load_state_dict(copy.deepcopy(state))
    assert [g["lr"] for g in decaying.optimizer.param_groups] == pytest.approx([3e-3 * 0.6])
    constant = _learner(seed=3)
    constant.load_state_dict(copy.deepcopy(state))
    batch = _bandit_batch(saved, gen, w)
    before = [p.detach().clone() for p in constant.policy.parameters()]
    metrics = decaying.step(batch)
    constant.step(batch)
    assert metrics["train/lr"] == pytest.approx(3e-3 * 0.6)
    assert _largest_move(decaying, before) == pytest.approx(0.6 * _largest_move(constant, before), rel=0.05)


def test_vmpo_target_policy_refreshes_every_interval():
    gen = torch.Generator().manual_seed(4)
    w = torch.randn(4, 2, generator=gen)
    learner = _learner()
    for i in range(10):
        learner.step(_bandit_batch(learner, gen, w))
        same = all(torch.equal(p, q) for p, q in zip(learner.policy.parameters(), learner.target_policy.parameters()))
        assert same == (i == 9)


def test_vmpo_load_state_dict_rejects_bad_checkpoints():
    learner = _learner()
    state = learner.state_dict()
    with pytest.raises(ValueError, match="log_duals"):
        learner.load_state_dict({k: v for k, v in state.items() if k != "log_duals"})
    with pytest.raises(ValueError, match="sac"):
        learner.load_state_dict({**state, "algo": "sac"})


def test_policy_weights_rebuild_the_same_policy():
    learner = _learner()
    arch, params = learner.policy_weights()
    clone = policy_from_arch(arch)
    clone.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in params.items()})
    x = torch.randn(5, 4)
    assert all(torch.allclose(a, b) for a, b in zip(learner.policy(x), clone(x)))
    with pytest.raises(ValueError, match="in_dim"):
        policy_from_arch({k: v for k, v in arch.items() if k != "in_dim"})


def _displaced(learner, scale=0.3, seed=5):
    """Move the target policy (the KL anchor) away from the online policy, so the KL term has a gradient."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in learner.target_policy.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))
    return learner


def test_vmpo_update_gradient_is_the_sum_of_its_losses():
    """The learner's total loss is L_pi + L_alpha + L_eta + L_V (Song et al. Sec. 4): the gradients it leaves on the
    policy, the critic and the duals equal those of the parts computed here from the module's loss functions. On a
    one-step terminal bandit the returns are the rewards; the target policy is displaced so L_alpha's gradient is not 0."""
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(4, 2, generator=gen)
    learner = _displaced(_learner(seed=1, max_grad_norm=1e9, init_alpha_mu=2.0, init_alpha_sigma=3.0))
    batch = _bandit_batch(learner, gen, w)
    policy, critic = copy.deepcopy(learner.policy), copy.deepcopy(learner.critic)
    log_duals = learner.log_duals.detach().clone().requires_grad_(True)
    cfg = learner.cfg
    learner.step(batch)

    values = critic(batch.obs_value)
    returns = batch.rewards                                  # terminal one-step unroll: G_0 = r_0
    value_loss = cfg.value_loss_scale * ((returns - values[:-1]) ** 2).sum(-1).mean()
    adv = (returns - values[:-1].detach()).sum(-1)
    weights, mask = top_half_weights(adv, log_duals[0], cfg.top_fraction)
    eta_loss = temperature_loss(adv, mask, log_duals[0], cfg.eps_eta)
    mean, std = policy(batch.obs_policy[:-1])
    with torch.no_grad():
        mean_old, std_old = learner.target_policy(batch.obs_policy[:-1])
    pi_loss = weighted_log_prob_loss(gaussian_log_prob(mean, std, batch.actions), weights)
    kl_loss, stats = gaussian_kl_loss((mean_old.reshape(-1, 2), std_old.reshape(-1, 2)),
                                      (mean.reshape(-1, 2), std.reshape(-1, 2)),
                                      (log_duals[1], log_duals[2]), (cfg.eps_alpha_mu, cfg.eps_alpha_sigma))
    assert stats["kl/mu"] > 1e-3 and stats["kl/sigma"] > 1e-3
    params = [*policy.parameters(), *critic.parameters(), log_duals]
    expected = torch.autograd.grad(pi_loss + kl_loss + eta_loss + value_loss, params, retain_graph=True)
    got = [p.grad for p in (*learner.policy.parameters(), *learner.critic.parameters())] + [learner.log_duals.grad]
    for exp, actual in zip(expected, got):
        assert torch.allclose(actual, exp, rtol=1e-4, atol=1e-6)
    without_kl = torch.autograd.grad(pi_loss + eta_loss + value_loss, [*policy.parameters()])
    assert max((a - b).abs().max() for a, b in zip(without_kl, expected)) > 1e-3  # the KL term does move the policy


def test_vmpo_trust_region_pulls_the_policy_back_to_a_displaced_target():
    """With large KL duals (alpha 100) the update is dominated by the KL term: ten updates from a displaced target
    policy shrink KL(target || policy) on the batch states to under half of its start (measured: 0.26 -> 0.02;
    without the KL term the same updates leave it at 0.26)."""
    gen = torch.Generator().manual_seed(8)
    w = torch.randn(4, 2, generator=gen)
    learner = _displaced(_learner(seed=2, lr=1e-3, init_alpha_mu=100.0, init_alpha_sigma=100.0,
                                  target_update_interval=1000), scale=0.1)
    batch = _bandit_batch(learner, gen, w)
    obs = batch.obs_policy[:-1]

    def kl():
        with torch.no_grad():
            return float(diag_gaussian_kl(*learner.target_policy(obs), *learner.policy(obs)).mean())

    start = kl()
    for _ in range(10):
        learner.step(batch)
    assert kl() < 0.5 * start, (start, kl())
