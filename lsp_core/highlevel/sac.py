"""Soft Actor-Critic for the high-level policy (Haarnoja et al. 2018; paper Section 3, App. C.4).

pi_hi(z | s) is a tanh-squashed diagonal Gaussian over latents (the high-level action space), on a
D2RL trunk (4 hidden layers of 256 with input skips, App. C.4); twin critics of the same shape.
Automatic entropy tuning with target entropy -D, initial temperature 1 (App. C.4 table).

Two extensions, both from Section 3, enter through the batch (compose, don't subclass):

- Regularize (Sec. 3.2): with ``batch["prior_z0"]`` [B,D] and ``batch["reg_weight"]`` (delta), the
  policy loss gains delta * -log pi_hi(z0 | s) (forward KL to the prior up to its constant).
- Step-conditioned critic (Sec. 3.3, Whitney et al. 2020): with ``option_length`` k > 1 the critics
  take (s_t, z_{t-i}, i) (i one-hot); ``batch["discount"]`` holds gamma^(k-i) and ``batch["rewards"]``
  the discounted reward sum to the option's end, so the target is R + gamma^(k-i) V(s_{t+k-i}); the
  policy is scored with Q(s, z, 0).

Batch keys (float32 tensors), the names of the ``transitions`` wire message and the replay buffer (one
transition record from the env step to the gradient step): obs [B,O], actions [B,D], rewards [B], next_obs [B,O],
terminated [B] (1 = no bootstrap), optional discount [B], step_index [B], context [B,c,D], context_len [B],
prior_z0 [B,D], reg_weight [] or [B].
"""
from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from lsp_core.models.d2rl import D2RLMLP
from lsp_core.runio import load_optimizer_state

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def make_d2rl(in_dim: int, out_dim: int, hidden: int, layers: int) -> D2RLMLP:
    """A D2RL trunk (input skips, App. C.4) without the per-sample input LayerNorm.

    LayerNorm over one input vector removes its mean and scale; for a critic's [s, z] input that
    discards how far the goal is and how large the action is (a contextual bandit is not learnable),
    so the high level feeds raw inputs (the paper asks layer norm of the low-level networks only).
    """
    net = D2RLMLP(in_dim, out_dim, hidden, layers)
    net.input_norm = nn.Identity()
    return net
ATANH_EPS = 1e-6


@dataclass(frozen=True)
class SACConfig:
    """High-level SAC (App. C.4 table; others as Haarnoja et al. 2018)."""

    lr: float = 1e-4  # App. C.4: learning rate 0.0001
    batch_size: int = 256  # App. C.4
    replay_size: int = 5_000_000  # App. C.4: replay buffer 5M
    samples_per_update: int = 300  # App. C.4: samples between gradient steps
    grad_steps: int = 50  # App. C.4: gradient steps
    warmup_samples: int = 10_000  # App. C.4: uniform random latents, no updates
    init_temperature: float = 1.0  # App. C.4: initial temperature coefficient
    num_actors: int = 5  # App. C.4
    hidden: int = 256  # App. C.4: 4 hidden layers of 256 with input skips
    layers: int = 4
    gamma: float = 0.99  # Haarnoja et al. 2018
    tau: float = 0.005  # Haarnoja et al. 2018 target smoothing
    option_length: int = 1  # k of the step-conditioned critic (Sec. 3.3); 1 = plain SAC
    precision: str = "fp32"  # "bf16": networks' forward passes under bf16 autocast, losses fp32 (docs/CONTRACTS.md)

    def __post_init__(self) -> None:
        from lsp_core.hardware import check_precision

        check_precision("SACConfig.precision", self.precision)
        for name in ("batch_size", "replay_size", "samples_per_update", "grad_steps", "num_actors", "hidden", "layers",
                     "option_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"SACConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.init_temperature <= 0:
            raise ValueError(f"SACConfig.lr and init_temperature must be > 0, got {self.lr}, {self.init_temperature}")
        if not 0 < self.gamma <= 1 or not 0 < self.tau <= 1:
            raise ValueError(f"SACConfig.gamma and tau must be in (0, 1], got {self.gamma}, {self.tau}")
        if self.warmup_samples < 0:
            raise ValueError(f"SACConfig.warmup_samples must be >= 0, got {self.warmup_samples}")


def grad_steps_due(samples: int, cfg: SACConfig) -> int:
    """The App. C.4 update schedule, the one definition: after ``samples`` environment samples, how many
    gradient steps are due. None during the first ``warmup_samples``; then ``grad_steps`` at warm-up's end
    and ``grad_steps`` more every ``samples_per_update`` samples. The in-process trainer and the
    distributed learner's feeder both step until they have taken this many."""
    after = samples - cfg.warmup_samples
    return 0 if after < 0 else (after // cfg.samples_per_update + 1) * cfg.grad_steps


def samples_when_due(steps_taken: int, cfg: SACConfig) -> int:
    """The sample count at which the gradient step after ``steps_taken`` falls due (inverse of
    :func:`grad_steps_due`: the smallest ``s`` with ``grad_steps_due(s) > steps_taken``)."""
    return cfg.warmup_samples + (steps_taken // cfg.grad_steps) * cfg.samples_per_update


class TanhGaussianPolicy(nn.Module):
    """pi(z | s): z = tanh(u), u ~ N(mu(s), sigma(s)^2); ``forward(obs [B,O]) -> (mean, log_std) [B,D]``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 4) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.trunk = make_d2rl(obs_dim, 2 * act_dim, hidden, layers)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.trunk(obs).float().chunk(2, dim=-1)  # fp32 also under bf16 autocast
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised z [B,D] and log pi(z|s) [B]."""
        mean, log_std = self(obs)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        u = mean + log_std.exp() * eps
        return torch.tanh(u), tanh_gaussian_log_prob(mean, log_std, u)

    def act(self, obs: torch.Tensor, deterministic: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        with torch.no_grad():
            if deterministic:
                return torch.tanh(self(obs)[0])
            return self.sample(obs, generator)[0]

    def log_prob(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """log pi(z | s) [B] of given squashed actions z [B,D] (clamped inside (-1, 1))."""
        mean, log_std = self(obs)
        u = torch.atanh(z.clamp(-1 + ATANH_EPS, 1 - ATANH_EPS))
        return tanh_gaussian_log_prob(mean, log_std, u)


def tanh_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log density of z = tanh(u) for u ~ N(mean, exp(log_std)^2): [B,D] -> [B] (change of variables)."""
    normal = -0.5 * ((u - mean) / log_std.exp()).square() - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable
    return (normal - log_det).sum(-1)


def soft_q_target(reward: torch.Tensor, done: torch.Tensor, discount: torch.Tensor, next_q1: torch.Tensor,
                  next_q2: torch.Tensor, next_log_prob: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """Soft TD target (Haarnoja et al. 2018, Eq. 3 with twin critics): r + (1 - done) discount (min(Q1', Q2') - alpha log pi').

    All [B]: ``done`` 1 = no bootstrap; ``discount`` per row (gamma, or gamma^(k-i) for an option step, Sec. 3.3).
    """
    value = torch.min(next_q1, next_q2) - alpha * next_log_prob
    return reward + (1.0 - done) * discount * value


class TwinCritic(nn.Module):
    """Q_1, Q_2 (s, z[, i]) -> [B] each; i one-hot over the option length when k > 1."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 4, option_length: int = 1) -> None:
        super().__init__()
        self.option_length = option_length
        in_dim = obs_dim + act_dim + (option_length if option_length > 1 else 0)
        self.q1 = make_d2rl(in_dim, 1, hidden, layers)
        self.q2 = make_d2rl(in_dim, 1, hidden, layers)

    def forward(self, obs, action, step_index=None) -> tuple[torch.Tensor, torch.Tensor]:
        parts = [obs, action]
        if self.option_length > 1:
            index = torch.zeros(obs.shape[0], dtype=torch.long, device=obs.device) if step_index is None else step_index.long()
            parts.append(F.one_hot(index.clamp(0, self.option_length - 1), self.option_length).to(obs.dtype))
        x = torch.cat(parts, dim=-1)
        return self.q1(x).float().squeeze(-1), self.q2(x).float().squeeze(-1)  # fp32 also under bf16 autocast


def _finite_step(loss: torch.Tensor, params, optimizer) -> bool:
    """``optimizer.step()`` when ``loss`` and every gradient are finite, else clear the gradients; whether it stepped."""
    params = list(params)
    if bool(torch.isfinite(loss)) and all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params):
        optimizer.step()
        return True
    optimizer.zero_grad(set_to_none=True)
    return False


class SACLearner:
    """``step(batch) -> metrics``; ``state_dict`` / ``load_state_dict`` cover nets, optimisers, alpha and counters.

    Call sequence: build, then ``step`` per gradient step; ``policy`` is what actors run
    (``export_weights()`` gives its version and parameters). ``device`` holds the networks and batches;
    ``step`` returns its losses as device tensors (read with lsp_core.hardware.floats), no host sync.
    """

    def __init__(self, cfg: SACConfig, obs_dim: int, act_dim: int, seed: int = 0, device: str = "cpu") -> None:
        from lsp_core.hardware import check_device

        self.device = check_device(device)
        torch.manual_seed(seed)
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.policy = TanhGaussianPolicy(obs_dim, act_dim, cfg.hidden, cfg.layers).to(self.device)
        self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden, cfg.layers, cfg.option_length).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), requires_grad=True, device=self.device)
        self.target_entropy = -float(act_dim)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.version = 0

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    @torch.no_grad()
    def td_target(self, batch) -> torch.Tensor:
        """The value the critics regress to, [B]: :func:`soft_q_target` with z' ~ pi(. | s') (one sample drawn from
        ``self.generator``), the target critics at (s', z', 0) (a new option starts, Sec. 3.3), per-row
        ``discount`` (gamma when absent) and the current temperature."""
        discount = batch.get("discount")
        discount = torch.full_like(batch["rewards"], self.cfg.gamma) if discount is None else discount
        next_z, next_logp = self.policy.sample(batch["next_obs"], self.generator)
        tq1, tq2 = self.critic_target(batch["next_obs"], next_z, None)
        return soft_q_target(batch["rewards"], batch["terminated"], discount, tq1, tq2, next_logp, self.log_alpha.exp())

    def _critic_loss(self, batch) -> tuple[torch.Tensor, dict]:
        target = self.td_target(batch)
        q1, q2 = self.critic(batch["obs"], batch["actions"], batch.get("step_index"))
        loss = 0.5 * ((q1 - target).square().mean() + (q2 - target).square().mean())
        return loss, {"loss/critic": loss.detach(), "sac/q_mean": q1.detach().mean(), "sac/target_mean": target.mean()}

    def _policy_loss(self, batch) -> tuple[torch.Tensor, torch.Tensor, dict]:
        z, logp = self.policy.sample(batch["obs"], self.generator)
        q1, q2 = self.critic(batch["obs"], z, None)  # Q(s, z, 0) (Sec. 3.3)
        alpha = self.log_alpha.exp().detach()
        loss = (alpha * logp - torch.min(q1, q2)).mean()
        metrics = {"sac/entropy": -logp.detach().mean()}
        if "prior_z0" in batch:  # Sec. 3.2: + delta * -log pi(z0 | s)
            reg = -self.policy.log_prob(batch["obs"], batch["prior_z0"])
            delta = torch.as_tensor(batch.get("reg_weight", 0.0), dtype=reg.dtype, device=reg.device)
            loss = loss + (delta * reg).mean()
            metrics["loss/regularize_nll"] = reg.detach().mean()
        return loss, logp.detach(), metrics

    def step(self, batch: dict[str, torch.Tensor]) -> dict:
        """One gradient step on critics, policy and temperature; returns flat metrics (0-d device tensors).

        Each of the three updates happens only when its loss and gradients are finite; otherwise the step stops
        there (version unchanged) and returns ``{"train/skipped_nonfinite": 1}`` (DESIGN.md "Trust")."""
        from lsp_core.hardware import autocast, to_device

        batch = to_device(batch, self.device)
        skipped = {"train/skipped_nonfinite": 1.0, "sac/version": float(self.version)}
        with autocast(self.device, self.cfg.precision):  # networks in bf16; their outputs and the losses fp32
            critic_loss, metrics = self._critic_loss(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        if not _finite_step(critic_loss, self.critic.parameters(), self.critic_opt):
            return skipped
        self.critic.requires_grad_(False)
        with autocast(self.device, self.cfg.precision):
            policy_loss, logp, pol_metrics = self._policy_loss(batch)
        self.policy_opt.zero_grad(set_to_none=True)
        policy_loss.backward()
        self.critic.requires_grad_(True)
        if not _finite_step(policy_loss, self.policy.parameters(), self.policy_opt):
            return skipped
        alpha_loss = -(self.log_alpha * (logp + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        if not _finite_step(alpha_loss, [self.log_alpha], self.alpha_opt):
            return skipped
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, self.cfg.tau)
        self.version += 1
        return {**metrics, **pol_metrics, "loss/policy": policy_loss.detach(), "loss/alpha": alpha_loss.detach(),
                "sac/alpha": self.log_alpha.detach().exp(), "sac/version": float(self.version)}

    def export_weights(self) -> tuple[int, dict]:
        return self.version, {k: v.detach().clone() for k, v in self.policy.state_dict().items()}

    def policy_weights(self) -> tuple[dict, dict]:
        """(arch, params as numpy) for the learner service's weights messages (services.learner.service.Algorithm)."""
        arch = {"net": "sac_tanh_gaussian_d2rl", "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "hidden": self.cfg.hidden, "layers": self.cfg.layers}
        return arch, {k: v.detach().cpu().numpy() for k, v in self.policy.state_dict().items()}

    def state_dict(self) -> dict:
        return {"config": asdict(self.cfg), "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "policy_opt": self.policy_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "version": self.version, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        if (state.get("obs_dim"), state.get("act_dim")) != (self.obs_dim, self.act_dim):
            raise ValueError(f"SAC checkpoint has obs/act dims {(state.get('obs_dim'), state.get('act_dim'))}, "
                             f"this learner has {(self.obs_dim, self.act_dim)}")
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for name in ("policy_opt", "critic_opt", "alpha_opt"):          # moments from the run, lr from the config
            load_optimizer_state(getattr(self, name), state[name], self.cfg.lr)
        self.version = int(state["version"])
        self.generator.set_state(state["generator"])
