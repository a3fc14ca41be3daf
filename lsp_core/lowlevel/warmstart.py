"""Supervised warm start of pi_lo and its value before V-MPO (the ``cpu`` preset; a deviation from the paper).

The paper trains pi_lo with V-MPO from scratch for 10B samples (Sec. 2.3, App. C.3); on a 2-core CPU
that budget is out of reach. The ``cpu`` preset first fits pi_lo by behaviour cloning to a controller
that needs no learning: the reference controller (the activations of the reference pose a few frames
ahead, ``Tracking.reference_action``) with joint feedback (``evaluate.feedback_reference``), on states
visited by that controller with noise injected into the executed actions (DART, Laskey et al.
2017: the policy also sees the off-reference states its own errors lead to), and fits the value
heads to the discounted per-term returns of those rollouts, so that V-MPO's first
advantages are not noise. V-MPO then has to add what these controllers lack: balance corrections.
docs/CONTRACTS.md records the deviation.

Shapes: N samples, D policy input, Dv value input, A = 56 actions, K = 5 reward terms.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import torch

from lsp_core.envs.rewards import REWARD_TERMS
from lsp_core.lowlevel.policy import POLICY_KEYS, flatten_obs

VALUE_EXTRA_KEYS = ("future_root",)            # the value also sees future root positions (App. C)


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Behaviour cloning + value regression before V-MPO (not in the paper; see the module docstring)."""

    envs: int = 32                    # tracking envs stepped together while collecting
    samples: int = 200_000            # (state, action) pairs collected (100 s on a quiet 2-core host)
    teacher_gain: float = 1.0         # labels: evaluate.feedback_reference(gain, offset); gain 0, offset 1 is the
    teacher_offset: int = 2           # open-loop reference controller (measured on held-out walk starts, loaded CPU:
    #                                   39.9 steps / 0.407 reward per step vs 38.7 / 0.350 open loop)
    noise_std: float = 0.2            # DART: each env's executed action adds N(0, s^2), s ~ U(0, noise_std)
    steps: int = 8000                 # gradient steps (190 s there; BC MSE 0.23, against 0.37 after 2000 steps on 60k)
    batch_size: int = 256
    lr: float = 1e-3
    target_std: float = 0.15          # the policy's std after the warm start (V-MPO's exploration)
    discount: float = 0.95            # as VMPOConfig.discount: the value targets' discount
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("envs", "samples", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"WarmStartConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.teacher_offset < 1 or self.teacher_gain < 0:
            raise ValueError(f"WarmStartConfig: need teacher_offset >= 1 and teacher_gain >= 0; got {self}")
        if self.noise_std < 0 or not self.lr > 0 or not self.target_std > 0 or not 0 <= self.discount < 1:
            raise ValueError(f"WarmStartConfig: need noise_std >= 0, lr > 0, target_std > 0, 0 <= discount < 1; got {self}")


def discounted_returns(rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, discount: float) -> np.ndarray:
    """Per-term returns of recorded rollouts. rewards [T, n, K], flags [T, n] -> [T, n, K].

    G_t = r_t + gamma G_{t+1}; at a terminal step G_t = r_t; where the episode was cut without
    terminating (clip end, the recording's end) the unseen future is taken to continue at the last
    reward: G_t = r_t / (1 - gamma).
    """
    T = len(rewards)
    out = np.zeros_like(rewards, dtype=np.float64)
    following = rewards[-1] / (1.0 - discount)
    for t in range(T - 1, -1, -1):
        cut = truncated[t][:, None] & ~terminated[t][:, None]
        nxt = np.where(cut, rewards[t] / (1.0 - discount), following)
        nxt = np.where(terminated[t][:, None], 0.0, nxt)
        out[t] = rewards[t] + discount * nxt
        following = out[t]
    return out


def collect(env, cfg: WarmStartConfig, log: Callable[[str], None] = lambda m: None) -> dict:
    """Roll out the noisy reference controller on ``env`` (a tracking BatchEnv) for ``cfg.samples`` steps.

    Returns ``obs_policy`` [N, D], ``obs_value`` [N, Dv] (policy input + ``future_root``), ``actions``
    [N, A] (the reference controller's, the labels), ``returns`` [N, K] and ``episode_lengths``.
    """
    from lsp_core.lowlevel.evaluate import feedback_reference

    teacher = feedback_reference(cfg.teacher_gain, cfg.teacher_offset)
    rng = np.random.default_rng(cfg.seed)
    scale = rng.uniform(0.0, cfg.noise_std, size=(env.n, 1))
    obs = env.reset()
    obs_p, obs_v, labels, rewards, term, trunc = [], [], [], [], [], []
    lengths, t0 = [], time.monotonic()
    for _ in range(-(-cfg.samples // env.n)):
        p = flatten_obs(obs, POLICY_KEYS)
        obs_p.append(p)
        obs_v.append(np.concatenate([p, flatten_obs(obs, VALUE_EXTRA_KEYS)], axis=1))
        label = teacher(env, obs)
        labels.append(label.astype(np.float32))
        executed = np.clip(label + scale * rng.standard_normal(label.shape), -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(executed)
        rewards.append(np.stack([info[k] for k in REWARD_TERMS], axis=1))
        term.append(np.asarray(terminated, bool))
        trunc.append(np.asarray(truncated, bool))
        done = np.flatnonzero(term[-1] | trunc[-1])
        lengths += info["episode_step"][done].astype(int).tolist()
        scale[done] = rng.uniform(0.0, cfg.noise_std, size=(done.size, 1))
    returns = discounted_returns(np.stack(rewards), np.stack(term), np.stack(trunc), cfg.discount)
    N = cfg.samples
    log(f"warm start: collected {len(obs_p) * env.n} steps in {time.monotonic() - t0:.1f} s, "
        f"{len(lengths)} episodes of mean length {np.mean(lengths) if lengths else float('nan'):.1f}")
    flat = lambda xs: np.concatenate(xs, axis=0)[:N]  # noqa: E731  [T, n, ...] step-major -> [N, ...]
    return {"obs_policy": flat(obs_p), "obs_value": flat(obs_v), "actions": flat(labels),
            "returns": np.concatenate(list(returns), axis=0)[:N].astype(np.float32), "episode_lengths": lengths}


def fit(policy, critic, data: dict, cfg: WarmStartConfig, log: Callable[[str], None] = lambda m: None) -> dict:
    """Behaviour cloning (mean: MSE to the labels; std: pulled to ``target_std``) and value regression
    (MSE to the per-term returns), Adam, ``cfg.steps`` mini-batches. Returns final losses."""
    gen = torch.Generator().manual_seed(cfg.seed)
    tensors = {k: torch.from_numpy(np.ascontiguousarray(data[k])) for k in ("obs_policy", "obs_value", "actions", "returns")}
    N = len(tensors["actions"])
    opt = torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    stats, t0 = {}, time.monotonic()
    for step in range(cfg.steps):
        rows = torch.randint(N, (min(cfg.batch_size, N),), generator=gen)
        mean, std = policy(tensors["obs_policy"][rows])
        bc = ((mean - tensors["actions"][rows]) ** 2).sum(-1).mean()
        std_loss = ((std - cfg.target_std) ** 2).sum(-1).mean()
        value = ((critic(tensors["obs_value"][rows]) - tensors["returns"][rows]) ** 2).sum(-1).mean()
        loss = bc + std_loss + value
        bc, std_loss, value = bc.detach(), std_loss.detach(), value.detach()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        stats = {"warmstart/bc_mse": bc.item(), "warmstart/std_loss": std_loss.item(), "warmstart/value_mse": value.item()}
        if step % 250 == 0 or step == cfg.steps - 1:
            log(f"warm start: step {step + 1}/{cfg.steps} bc {stats['warmstart/bc_mse']:.4f} "
                f"value {stats['warmstart/value_mse']:.3f} ({time.monotonic() - t0:.0f} s)")
    policy.eval()
    critic.eval()
    return stats


def warm_start(learner, env, cfg: WarmStartConfig, log: Callable[[str], None] = lambda m: None) -> dict:
    """Collect and fit in place on a :class:`lsp_core.lowlevel.vmpo.VMPOLearner` (policy, critic, target);
    the learner's optimisers are reset so V-MPO's Adam starts from fresh moments."""
    data = collect(env, cfg, log)
    stats = fit(learner.policy.train(), learner.critic.train(), data, cfg, log)
    learner.target_policy.load_state_dict(learner.policy.state_dict())
    learner.optimizer = torch.optim.Adam([*learner.policy.parameters(), *learner.critic.parameters()], lr=learner.cfg.lr)
    stats["warmstart/collect_episode_length"] = float(np.mean(data["episode_lengths"])) if data["episode_lengths"] else 0.0
    stats["warmstart/samples"] = int(len(data["actions"]))
    return stats
