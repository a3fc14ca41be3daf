"""Each update rule of the high-level SAC (paper App. C.4; Haarnoja et al. 2018) against numbers worked by hand.

The networks are made exactly linear in their input (hidden layers zeroed, so h = elu(0) = 0 and the D2RL
output reads only its input skip): Q_i(s, z) = w_i . [s, z] + c_i and pi(z | s) = tanh N(A s + a, exp(L s + l)^2).
One ``SACLearner.step`` on a 4-row batch with bootstrapped (non-terminal) rows and a terminal row is then
checked rule by rule:

- the critic target r + (1 - done) discount (min(Q1', Q2')(s', z') - alpha log pi(z' | s')), target critics,
  z' drawn from the policy at s';
- the critics' loss 0.5 (mean (Q1(s, a) - y)^2 + mean (Q2(s, a) - y)^2) on the stored actions;
- the policy loss mean(alpha log pi(z | s) - min(Q1, Q2)(s, z)) and the direction of its first Adam step;
- the temperature loss -log alpha (log pi + target entropy), target entropy -D, and its first Adam step;
- the target critics' Polyak step theta' <- (1 - tau) theta' + tau theta after the critic step.

The noise each sample draws is replayed from the learner's generator (the target's z' first, then the policy
loss's z). A last, learning test bootstraps through the target critics: reward only after a non-terminal step.
Checked by breaking 23 variants of these rules one at a time on a scratch copy of lsp_core/highlevel/sac.py (the
target from the online critics, max of the twins, the entropy sign or term, the done mask, z' from pi(.|s), the
per-row discount, alpha, tau <-> 1 - tau, no or hard target updates, the temperature's sign, target entropy or
log, the policy loss's max, entropy sign, target critics or s', either optimiser ascending, shuffled actions,
one critic regressed): each made at least one test here fail; 10 of them passed the tests of test_sac.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lsp_core.hardware import floats
from lsp_core.highlevel.replay import ReplayBuffer
from lsp_core.highlevel.sac import SACConfig, SACLearner

torch.set_num_threads(1)

OBS, ACT = 2, 2
LR, TAU, ALPHA0 = 1e-3, 0.1, 0.4
# policy: mean = A s + a, log_std = L s + l
POL_A, POL_a = torch.tensor([[0.5, 0.0], [0.0, -0.5]]), torch.tensor([0.1, -0.2])
POL_L, POL_l = torch.tensor([[0.2, 0.0], [0.0, 0.1]]), torch.tensor([math.log(0.3), math.log(0.5)])
# online critics Q_i = w_i . [s, z] + c_i; target critics with other weights, so using the wrong ones shows
Q_W = {"q1": torch.tensor([0.3, -0.2, 1.5, -1.0]), "q2": torch.tensor([-0.1, 0.4, 1.0, -2.0])}
Q_C = {"q1": 0.5, "q2": 0.2}
TQ_W = {"q1": torch.tensor([1.0, 0.5, 0.8, 0.3]), "q2": torch.tensor([-0.5, 1.0, -0.6, 0.9])}
TQ_C = {"q1": 1.0, "q2": 1.5}


def _set_linear(net, weight_x: torch.Tensor, bias: torch.Tensor) -> None:
    """Make a D2RL trunk compute ``weight_x @ x + bias`` exactly (hidden layers zero -> h = elu(0) = 0)."""
    with torch.no_grad():
        for layer in net.hidden_layers:
            layer.weight.zero_()
            layer.bias.zero_()
        net.output.weight.zero_()
        net.output.weight[:, net.hidden:] = weight_x
        net.output.bias.copy_(bias)


def _learner(**cfg) -> SACLearner:
    learner = SACLearner(SACConfig(hidden=8, layers=2, lr=LR, tau=TAU, init_temperature=ALPHA0, **cfg), OBS, ACT, seed=3)
    _set_linear(learner.policy.trunk, torch.cat([POL_A, POL_L]), torch.cat([POL_a, POL_l]))
    for name in ("q1", "q2"):
        _set_linear(getattr(learner.critic, name), Q_W[name][None], torch.tensor([Q_C[name]]))
        _set_linear(getattr(learner.critic_target, name), TQ_W[name][None], torch.tensor([TQ_C[name]]))
    return learner


def _batch() -> dict:
    """Rows 0, 1, 3 bootstrap (discounts 0.9, 0.6, 0.99), row 2 is terminal; s' differs from s in every row."""
    return {"obs": torch.tensor([[0.5, -1.0], [1.0, 0.3], [-0.4, 0.8], [0.0, 0.0]]),
            "actions": torch.tensor([[0.2, -0.5], [-0.7, 0.1], [0.9, 0.9], [0.0, -0.3]]),
            "rewards": torch.tensor([1.0, -0.5, 2.0, 0.3]),
            "next_obs": torch.tensor([[-1.0, 0.5], [0.2, -0.8], [1.5, 1.5], [0.7, 0.4]]),
            "terminated": torch.tensor([0.0, 0.0, 1.0, 0.0]),
            "discount": torch.tensor([0.9, 0.6, 0.8, 0.99])}


def _policy_sample(obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z, log pi(z | s) [B] by torch.distributions, std) of the hand-set linear policy with noise ``eps``."""
    mean, std = obs @ POL_A.T + POL_a, (obs @ POL_L.T + POL_l).exp()
    z = torch.tanh(mean + std * eps)
    dist = torch.distributions.TransformedDistribution(torch.distributions.Normal(mean, std),
                                                       [torch.distributions.TanhTransform()])
    return z, dist.log_prob(z).sum(-1), std


def _linear_q(w: dict, c: dict, name: str, obs, z) -> torch.Tensor:
    return torch.cat([obs, z], -1) @ w[name] + c[name]


def _run_step():
    """One learner step on the hand-set nets -> (learner, metrics, hand-worked quantities, target params before)."""
    learner, batch = _learner(), _batch()
    replay = torch.Generator()
    replay.set_state(learner.generator.get_state())
    eps_next = torch.randn((4, ACT), generator=replay)   # td_target's z' ~ pi(. | s')
    eps_pol = torch.randn((4, ACT), generator=replay)    # the policy loss's z ~ pi(. | s)
    z_next, logp_next, _ = _policy_sample(batch["next_obs"], eps_next)
    min_q_next = torch.min(_linear_q(TQ_W, TQ_C, "q1", batch["next_obs"], z_next),
                           _linear_q(TQ_W, TQ_C, "q2", batch["next_obs"], z_next))
    target = batch["rewards"] + (1 - batch["terminated"]) * batch["discount"] * (min_q_next - ALPHA0 * logp_next)
    z_pol, logp_pol, std_pol = _policy_sample(batch["obs"], eps_pol)
    hand = {"batch": batch, "target": target, "z_pol": z_pol, "logp_pol": logp_pol, "std_pol": std_pol,
            "eps_pol": eps_pol}
    target_before = [p.detach().clone() for p in learner.critic_target.parameters()]
    metrics = floats(learner.step(batch))
    return learner, metrics, hand, target_before


def test_critic_target_bootstraps_through_target_critics_with_entropy_hand_worked():
    learner, metrics, hand, _ = _run_step()
    target = hand["target"]
    # rows 0, 1, 3 bootstrap, so the target critics and the entropy term matter
    assert metrics["sac/target_mean"] == pytest.approx(float(target.mean()), abs=1e-5)
    learner2 = _learner()
    assert torch.allclose(learner2.td_target(hand["batch"]), target, atol=1e-5)
    assert float(target[2]) == pytest.approx(2.0)   # the terminal row is its reward


def test_critic_loss_regresses_both_critics_on_stored_actions_hand_worked():
    _, metrics, hand, _ = _run_step()
    batch, target = hand["batch"], hand["target"]
    q1 = _linear_q(Q_W, Q_C, "q1", batch["obs"], batch["actions"])
    q2 = _linear_q(Q_W, Q_C, "q2", batch["obs"], batch["actions"])
    expected = 0.5 * ((q1 - target).square().mean() + (q2 - target).square().mean())
    assert metrics["loss/critic"] == pytest.approx(float(expected), rel=1e-5)
    assert metrics["sac/q_mean"] == pytest.approx(float(q1.mean()), abs=1e-6)


def test_critic_step_descends_its_loss_and_targets_follow_by_polyak():
    """The online critics' input weights take Adam's first step against the hand-worked gradient
    (-lr sign(dL/dw)); the target critics become (1 - tau) theta' + tau theta with the stepped theta."""
    learner, _, hand, target_before = _run_step()
    batch, target = hand["batch"], hand["target"]
    x = torch.cat([batch["obs"], batch["actions"]], -1)
    for name in ("q1", "q2"):
        q = x @ Q_W[name] + Q_C[name]
        grad_w = 0.5 * 2 * ((q - target)[:, None] * x).mean(0)     # d/dw of 0.5 mean (q - y)^2
        stepped = getattr(learner.critic, name).output.weight.detach()[0, learner.critic.q1.hidden:]
        assert torch.allclose(stepped, Q_W[name] - LR * torch.sign(grad_w), atol=1e-6), (name, stepped, grad_w)
    for before, online, after in zip(target_before, learner.critic.parameters(), learner.critic_target.parameters()):
        assert torch.allclose(after, (1 - TAU) * before + TAU * online.detach(), atol=1e-7)
    moved = [not torch.equal(b, a) for b, a in zip(target_before, learner.critic_target.parameters())]
    assert any(moved)


def test_policy_loss_and_step_hand_worked():
    """loss = mean(alpha log pi(z|s) - min(Q1, Q2)(s, z)) with the critics after their step and alpha before its own;
    the policy mean's bias then takes Adam's first step against d loss / d a_j = mean_b[alpha 2 z_bj - dQmin/dz_j (1 - z_bj^2)]
    (reparameterised: u = m + sigma eps, d log pi / du = 2 tanh u)."""
    learner, metrics, hand, _ = _run_step()
    obs, z, logp = hand["batch"]["obs"], hand["z_pol"], hand["logp_pol"]
    with torch.no_grad():
        q1, q2 = learner.critic(obs, z)
    assert metrics["loss/policy"] == pytest.approx(float((ALPHA0 * logp - torch.min(q1, q2)).mean()), rel=1e-4)
    q1_hand, q2_hand = (_linear_q(Q_W, Q_C, n, obs, z) for n in ("q1", "q2"))
    dq_dz = torch.where((q1_hand <= q2_hand)[:, None], Q_W["q1"][OBS:], Q_W["q2"][OBS:])
    grad_mean_bias = (ALPHA0 * 2 * z - dq_dz * (1 - z.square())).mean(0)
    assert grad_mean_bias.abs().min() > 0.05        # a clear direction in every dimension
    stepped = learner.policy.trunk.output.bias.detach()[:ACT]
    assert torch.allclose(stepped, POL_a - LR * torch.sign(grad_mean_bias), atol=1e-6), (stepped, grad_mean_bias)


def test_temperature_loss_and_step_hand_worked():
    """loss = -mean(log alpha (log pi + H_target)), H_target = -D, log pi of the policy loss's sample; Adam's first
    step moves log alpha by -lr sign(-mean(log pi) - H_target): down while the entropy is above the target."""
    learner, metrics, hand, _ = _run_step()
    logp = hand["logp_pol"]
    log_alpha0 = math.log(ALPHA0)
    assert metrics["loss/alpha"] == pytest.approx(float(-(log_alpha0 * (logp - ACT)).mean()), rel=1e-4)
    grad = float(-(logp - ACT).mean())
    assert abs(grad) > 0.1
    assert float(learner.log_alpha.detach()) == pytest.approx(log_alpha0 - LR * math.copysign(1.0, grad), abs=1e-6)
    assert metrics["sac/alpha"] == pytest.approx(math.exp(log_alpha0 - LR * math.copysign(1.0, grad)), rel=1e-5)


def test_temperature_rises_when_entropy_is_below_target():
    """The other side of the rule: a nearly deterministic policy (std e^-4) has entropy far below -D, so alpha grows."""
    learner = _learner()
    with torch.no_grad():
        learner.policy.trunk.output.bias[ACT:] = -4.0
        learner.policy.trunk.output.weight[ACT:] = 0.0
    before = float(learner.log_alpha.detach())
    learner.step(_batch())
    assert float(learner.log_alpha.detach()) == pytest.approx(before + LR, abs=1e-6)


def _chain_batch(rng, n):
    """Two-step episodes: from s = A (obs [1, 0]) any latent gives reward 0 and leads to B (non-terminal);
    from B (obs [0, 1]) reward 1 - |a - 0.5|^2 and the episode ends. Q(A, .) is learnt only by bootstrapping."""
    half = n // 2
    obs = np.zeros((n, 2), np.float32)
    obs[:half, 0], obs[half:, 1] = 1.0, 1.0
    next_obs = np.zeros((n, 2), np.float32)
    next_obs[:half, 1] = 1.0
    next_obs[half:] = obs[half:]
    act = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    reward = np.where(np.arange(n) < half, 0.0, 1.0 - np.square(act - 0.5).sum(-1)).astype(np.float32)
    terminated = (np.arange(n) >= half).astype(np.float32)
    return {"obs": obs, "actions": act, "rewards": reward, "next_obs": next_obs, "terminated": terminated}


def test_value_propagates_through_target_critics_on_non_terminal_steps():
    """Q(A, a) must approach gamma V(B) ~ 0.9 * (1 - entropy cost), learnt through the target critics' bootstrap;
    a target that ignores the next state, or target critics that never follow, leave it near 0."""
    rng = np.random.default_rng(0)
    learner = SACLearner(SACConfig(hidden=32, layers=2, lr=3e-3, tau=0.05, gamma=0.9, init_temperature=0.01),
                         obs_dim=2, act_dim=2, seed=0)
    replay = ReplayBuffer(4000, {"obs": (2,), "actions": (2,), "rewards": (), "next_obs": (2,), "terminated": ()})
    replay.add(**_chain_batch(rng, 4000))
    for _ in range(500):
        learner.step(replay.sample(128, rng))
    probe = torch.as_tensor(rng.uniform(-1, 1, size=(256, 2)), dtype=torch.float32)
    with torch.no_grad():
        q_a = torch.min(*learner.critic(torch.tensor([[1.0, 0.0]]).expand(256, 2), probe)).mean()
        q_b = torch.min(*learner.critic(torch.tensor([[0.0, 1.0]]).expand(256, 2),
                                        learner.policy.act(torch.tensor([[0.0, 1.0]]).expand(256, 2), True))).mean()
    assert float(q_b) > 0.8, float(q_b)                        # V(B) ~ 1 at the learnt optimum
    assert 0.6 < float(q_a) < 1.05, (float(q_a), float(q_b))   # ~ 0.9 V(B), only through the bootstrap
