"""V-MPO (Song et al., 2019, "V-MPO: on-policy maximum a posteriori policy optimization for
discrete and continuous control") as the paper trains its low-level policy (Section 2.3, App. C.3).

Per update on a batch of B unrolls of T steps (Song et al. Sec. 4):
- n-step returns G_t^k per reward term k from the value head V^k (one output per reward term,
  App. C.3), bootstrapped from V at the unroll's end and, at a time-limit truncation, from V of the
  true final observation (which the actor sends, since the unroll's next observation already belongs
  to the new episode); advantages A_t = sum_k (G_t^k - V^k(s_t)).
- E-step: keep the top half of advantages; weights psi = softmax(A / eta) over that half (Eq. 2).
- temperature loss L_eta = eta * eps_eta + eta * log mean_top exp(A / eta) (Eq. 4).
- policy loss L_pi = -sum_top psi * log pi(a | s) (Eq. 3).
- KL constraints on the decoupled Gaussian mean and std against a target policy refreshed every
  100 updates: L_alpha = alpha * (eps - sg[KL]) + sg[alpha] * KL (Eq. 5), with the textbook KL of
  diagonal Gaussians.
- value loss 0.5 * sum_k (G^k - V^k)^2.

Shapes: T time, B batch (trajectories), K reward terms, A action dims, D observation dims.
No bus, no files, no printing: :class:`VMPOLearner` is handed batches and returns metrics.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import nn

from lsp_core.runio import load_optimizer_state


@dataclass(frozen=True)
class VMPOConfig:
    lr: float = 1e-4                      # App. C.3: Adam, learning rate 0.0001
    dual_lr: float = 1e-4                 # App. C.3 (one optimiser setting; duals in log space)
    unroll_len: int = 32                  # App. C.3: trajectories of length 32
    batch_trajectories: int = 160         # App. C.3: each gradient step on 160 trajectories
    target_update_interval: int = 100     # App. C.3: 100 gradient steps per target policy
    top_fraction: float = 0.5             # Song et al. Sec. 4.1: top 50% of advantages
    eps_eta: float = 0.1                  # Song et al. Table 4: temperature constraint
    eps_alpha_mu: float = 0.1             # mean KL bound
    eps_alpha_sigma: float = 1e-5         # std KL bound
    discount: float = 0.95                # not stated in the paper; our choice for per-step tracking rewards
    init_eta: float = 1.0                 # Song et al. initialise the duals to O(1)
    init_alpha_mu: float = 1.0
    init_alpha_sigma: float = 1.0
    min_dual: float = 1e-8                # duals are projected to stay positive (Song et al. Sec. 4)
    value_loss_scale: float = 0.5
    max_grad_norm: float = 40.0
    hidden: int = 1024                    # App. C.3: 4 hidden layers of 1024 units
    layers: int = 4
    precision: str = "fp32"               # "bf16": policy/critic forward under bf16 autocast, losses fp32 (CONTRACTS.md)
    lr_decay_updates: int = 0             # 0: constant lr (App. C.3); N: lr falls linearly to lr * lr_final_fraction
    lr_final_fraction: float = 0.1        # over updates 0..N and stays there (the cpu preset's deviation)

    def __post_init__(self) -> None:
        from lsp_core.hardware import check_precision

        check_precision("VMPOConfig.precision", self.precision)
        for name in ("lr", "dual_lr", "eps_eta", "eps_alpha_mu", "eps_alpha_sigma", "init_eta", "init_alpha_mu",
                     "init_alpha_sigma", "min_dual", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VMPOConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("unroll_len", "batch_trajectories", "target_update_interval", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"VMPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr_decay_updates < 0:
            raise ValueError(f"VMPOConfig.lr_decay_updates must be >= 0, got {self.lr_decay_updates}")
        if not 0.0 < self.lr_final_fraction <= 1.0:
            raise ValueError(f"VMPOConfig.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"VMPOConfig.top_fraction must be in (0, 1], got {self.top_fraction}")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"VMPOConfig.discount must be in [0, 1], got {self.discount}")

    @classmethod
    def from_dict(cls, values: dict) -> "VMPOConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"VMPOConfig has no field(s) {sorted(unknown)}")
        from lsp_core.config_types import check_field_types

        check_field_types(cls, values, "--set ")          # true for an int, 64.5 for an int, nan for a float
        return cls(**values)


def scheduled_lr(cfg: VMPOConfig, updates: int) -> float:
    """The policy/critic step size after ``updates`` gradient updates: ``cfg.lr`` throughout when
    ``cfg.lr_decay_updates`` is 0 (App. C.3's constant rate); otherwise falling linearly from ``cfg.lr`` to
    ``cfg.lr * cfg.lr_final_fraction`` at update ``lr_decay_updates`` and constant after. Keyed to updates, not
    wall time, so a resumed run (``version`` comes back from the checkpoint) continues the same schedule."""
    if cfg.lr_decay_updates == 0:
        return cfg.lr
    progress = min(max(updates, 0) / cfg.lr_decay_updates, 1.0)
    return cfg.lr * (1.0 - (1.0 - cfg.lr_final_fraction) * progress)


FINAL_KEYS = ("final_index", "final_obs_policy", "final_obs_value_extra")


def dense_final_obs(msg: dict) -> tuple[np.ndarray, np.ndarray]:
    """(value input of the true final observation [T, B, Dp + De] at truncated steps, zeros elsewhere; known [T, B] bool)
    from an ``unroll`` message's optional final-observation fields (all False when it has none)."""
    steps, batch = msg["truncated"].shape
    dim = msg["obs_policy"].shape[2] + msg["obs_value_extra"].shape[2]
    dense, known = np.zeros((steps, batch, dim), np.float32), np.zeros((steps, batch), bool)
    if "final_index" in msg:
        t, b = msg["final_index"][:, 0], msg["final_index"][:, 1]
        dense[t, b] = np.concatenate([msg["final_obs_policy"], msg["final_obs_value_extra"]], axis=-1)
        known[t, b] = True
    return dense, known


def split_unroll_columns(msg: dict, width: int, column_keys: tuple[str, ...]) -> tuple[dict, dict]:
    """(first ``width`` envs, the rest) of an ``unroll`` message: ``column_keys`` [T(+1), B, ...] are sliced on B and
    the final-observation rows (:data:`FINAL_KEYS`) go with their env, re-indexed."""
    head = {**msg, **{k: msg[k][:, :width] for k in column_keys}}
    rest = {**msg, **{k: msg[k][:, width:] for k in column_keys}}
    if "final_index" in msg:
        left = msg["final_index"][:, 1] < width
        for part, rows, shift in ((head, left, 0), (rest, ~left, width)):
            part["final_index"] = (msg["final_index"][rows] - np.array([0, shift], np.int32)).astype(np.int32)
            for k in FINAL_KEYS[1:]:
                part[k] = msg[k][rows]
    return head, rest


@dataclass
class Unroll:
    """A batch of trajectories: obs_* [T+1, B, D], actions [T, B, A], rewards [T, B, K], flags [T, B] bool;
    ``final_obs_value`` [T, B, D] the value input of the true final observation at truncated steps where
    ``final_known`` [T, B] (None: no unroll of the batch carried them)."""
    obs_policy: torch.Tensor
    obs_value: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    final_obs_value: torch.Tensor | None = None
    final_known: torch.Tensor | None = None

    @classmethod
    def from_arrays(cls, parts: list[dict], device: str | torch.device = "cpu") -> "Unroll":
        """Concatenate decoded ``unroll`` messages (numpy arrays) along B; the value input is
        [obs_policy, obs_value_extra] along D."""
        def cat(name: str) -> torch.Tensor:
            return torch.from_numpy(np.concatenate([p[name] for p in parts], axis=1)).to(device)
        obs_policy = cat("obs_policy")
        final = None, None
        if any("final_index" in p for p in parts):
            dense = [dense_final_obs(p) for p in parts]
            final = tuple(torch.from_numpy(np.concatenate([d[i] for d in dense], axis=1)).to(device) for i in (0, 1))
        return cls(obs_policy=obs_policy, obs_value=torch.cat([obs_policy, cat("obs_value_extra")], dim=-1),
                   actions=cat("actions"), rewards=cat("rewards"), terminated=cat("terminated"), truncated=cat("truncated"),
                   final_obs_value=final[0], final_known=final[1])

    def to(self, device: str | torch.device) -> "Unroll":
        """On ``device``; CPU -> GPU copies via pinned memory, non-blocking (lsp_core.hardware.to_device)."""
        from lsp_core.hardware import to_device

        return Unroll(**{f.name: None if getattr(self, f.name) is None else to_device(getattr(self, f.name), device)
                         for f in fields(self)})

    @property
    def batch_size(self) -> int:
        return self.actions.shape[1]


def nstep_returns(rewards: torch.Tensor, values: torch.Tensor, terminated: torch.Tensor,
                  truncated: torch.Tensor, discount: float, final_values: torch.Tensor | None = None) -> torch.Tensor:
    """Per-term n-step returns within an unroll, bootstrapped at its end (Song et al. Sec. 4.2).

    rewards [T, B, K], values [T+1, B, K] (V^k(s_0..s_T)), terminated / truncated [T, B] bool,
    final_values [T, B, K]: V^k of the true final observation at truncated steps (read there only).
    G_t = r_t + gamma * G_{t+1}; at a terminal step G_t = r_t; at a truncated step (time limit,
    the next observation already belongs to a new episode) G_t = r_t + gamma * V(s_final), the
    episode's true last observation. Without ``final_values`` (unrolls from actors that do not send
    the final observation) the fallback is V(s_t). Returns [T, B, K], detached.
    """
    values = values.detach()
    bootstrap = values[:-1] if final_values is None else final_values.detach()
    steps = rewards.shape[0]
    returns = torch.empty_like(rewards)
    next_return = values[steps]
    for t in range(steps - 1, -1, -1):
        term = terminated[t].unsqueeze(-1).to(rewards.dtype)
        trunc = truncated[t].unsqueeze(-1)
        following = torch.where(trunc, bootstrap[t], next_return)
        next_return = rewards[t] + discount * (1.0 - term) * following
        returns[t] = next_return
    return returns


def top_half_weights(adv: torch.Tensor, log_eta: torch.Tensor, fraction: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """E-step weights (Song et al. Eq. 2): softmax of A / eta over the top ``fraction`` of advantages.

    adv [N] (any shape, flattened), log_eta scalar. Returns (weights [N] summing to 1, zero outside
    the top set; mask [N] bool of the top set); both without gradient.
    """
    flat = adv.detach().reshape(-1)
    k = max(1, int(math.ceil(fraction * flat.numel())))
    top = torch.topk(flat, k).indices
    mask = torch.zeros_like(flat, dtype=torch.bool)
    mask[top] = True
    eta = log_eta.detach().exp()
    logits = torch.where(mask, flat / eta, torch.full_like(flat, -math.inf))
    return torch.softmax(logits, dim=0), mask


def temperature_loss(adv: torch.Tensor, mask: torch.Tensor, log_eta: torch.Tensor, eps_eta: float) -> torch.Tensor:
    """L_eta = eta * eps_eta + eta * log( mean_{top} exp(A / eta) ) (Song et al. Eq. 4); adv, mask [N]."""
    eta = log_eta.exp()
    top = adv.detach().reshape(-1)[mask.reshape(-1)]
    return eta * eps_eta + eta * (torch.logsumexp(top / eta, dim=0) - math.log(top.numel()))


def weighted_log_prob_loss(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """L_pi = -sum psi * log pi(a|s) (Song et al. Eq. 3); log_prob, weights [N]."""
    return -(weights.reshape(-1) * log_prob.reshape(-1)).sum()


def diag_gaussian_kl(mean_p: torch.Tensor, std_p: torch.Tensor, mean_q: torch.Tensor, std_q: torch.Tensor) -> torch.Tensor:
    """Textbook KL(N(mean_p, std_p^2) || N(mean_q, std_q^2)) of diagonal Gaussians, summed over A: [..., A] -> [...]."""
    var_ratio = (std_p / std_q) ** 2
    return (torch.log(std_q / std_p) + 0.5 * (var_ratio + ((mean_p - mean_q) / std_q) ** 2) - 0.5).sum(-1)


def gaussian_kl_loss(old: tuple[torch.Tensor, torch.Tensor], new: tuple[torch.Tensor, torch.Tensor],
                     log_alpha: tuple[torch.Tensor, torch.Tensor], eps: tuple[float, float]) -> tuple[torch.Tensor, dict]:
    """Decoupled mean/std KL constraints (Song et al. Eq. 5 and App. "decoupled KL").

    old, new: (mean [N, A], std [N, A]); log_alpha: (log alpha_mu, log alpha_sigma) scalars; eps:
    (eps_mu, eps_sigma). KL_mu = KL(old || N(mean_new, std_old)), KL_sigma = KL(old || N(mean_old,
    std_new)), each averaged over N. Loss = sum over both of alpha * (eps - sg[KL]) + sg[alpha] * KL.
    """
    (mean_old, std_old), (mean_new, std_new) = (old[0].detach(), old[1].detach()), new
    kl_mu = diag_gaussian_kl(mean_old, std_old, mean_new, std_old).mean()
    kl_sigma = diag_gaussian_kl(mean_old, std_old, mean_old, std_new).mean()
    loss = mean_new.new_zeros(())
    stats = {}
    for name, kl, log_a, bound in (("mu", kl_mu, log_alpha[0], eps[0]), ("sigma", kl_sigma, log_alpha[1], eps[1])):
        alpha = log_a.exp()
        loss = loss + alpha * (bound - kl.detach()) + alpha.detach() * kl
        stats[f"kl/{name}"] = kl.detach()
        stats[f"dual/alpha_{name}"] = alpha.detach()
    return loss, stats


def gaussian_log_prob(mean: torch.Tensor, std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log N(actions; mean, std^2) summed over A: [..., A] -> [...]."""
    z = (actions - mean) / std
    return (-0.5 * z ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


@torch.no_grad()
def truncation_values(critic: nn.Module, batch: Unroll, values: torch.Tensor) -> tuple[torch.Tensor, int]:
    """(bootstrap values [T, B, K] for truncated steps: V(true final obs) where the unroll carried it, else the
    documented V(s_t) fallback; how many truncated steps fell back)."""
    fallback = values[:-1].detach()
    truncated = batch.truncated.bool()
    if batch.final_known is None:
        return fallback, int(truncated.sum())
    known = batch.final_known.bool() & truncated
    out = fallback.clone()
    if known.any():
        out[known] = critic(batch.final_obs_value[known]).to(out.dtype)
    return out, int((truncated & ~known).sum())
def grads_finite(params) -> bool:
    """True when every gradient of ``params`` (tensors with ``.grad``) is finite (None counts as finite)."""
    return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)


class VMPOLearner:
    """V-MPO learner. Call sequence: ``step(batch)`` repeatedly; ``policy_weights()`` whenever the
    caller wants to broadcast; ``state_dict()`` / ``load_state_dict()`` to checkpoint and resume.

    ``version`` counts gradient updates; the target policy (KL anchor) is refreshed every
    ``cfg.target_update_interval`` updates (App. C.3). ``device`` holds networks and batches (pinned,
    non-blocking copies to a GPU); ``step`` returns metrics as device tensors without reading them
    (lsp_core.hardware.floats reads them all at once), so an update needs no host synchronisation.
    """

    name = "vmpo"

    def __init__(self, cfg: VMPOConfig, policy: nn.Module, critic: nn.Module, device: str | torch.device = "cpu") -> None:
        from lsp_core.hardware import check_device

        self.cfg, self.device = cfg, check_device(device)
        self.policy, self.critic = policy.to(self.device), critic.to(self.device)
        self.target_policy = copy.deepcopy(self.policy).requires_grad_(False)
        init = [cfg.init_eta, cfg.init_alpha_mu, cfg.init_alpha_sigma]
        self.log_duals = nn.Parameter(torch.tensor([math.log(v) for v in init], device=self.device))
        self.optimizer = torch.optim.Adam([*self.policy.parameters(), *self.critic.parameters()], lr=cfg.lr)
        self.dual_optimizer = torch.optim.Adam([self.log_duals], lr=cfg.dual_lr)
        self.version = 0

    def step(self, batch: Unroll) -> dict:
        """One gradient update on ``batch``; returns a flat metrics dict (``loss/...``, ``kl/...``, ``dual/...``)
        of 0-d device tensors (and the version).

        A batch whose loss or gradients are not finite changes nothing (no optimiser step, same version) and
        returns ``{"train/skipped_nonfinite": 1}`` (DESIGN.md "Trust": never adopt non-finite weights)."""
        from lsp_core.hardware import autocast

        cfg = self.cfg
        batch = batch.to(self.device)
        with autocast(self.device, cfg.precision):
            values = self.critic(batch.obs_value)
            mean, std = self.policy(batch.obs_policy[:-1])
            with torch.no_grad():
                mean_old, std_old = self.target_policy(batch.obs_policy[:-1])
        values, mean, std, mean_old, std_old = (t.float() for t in (values, mean, std, mean_old, std_old))  # [T+1,B,K]
        final_values, unknown = truncation_values(self.critic, batch, values)
        returns = nstep_returns(batch.rewards, values, batch.terminated, batch.truncated, cfg.discount, final_values)
        value_loss = cfg.value_loss_scale * ((returns - values[:-1]) ** 2).sum(-1).mean()
        adv = (returns - values[:-1].detach()).sum(-1)                          # [T, B]
        log_eta, log_alpha_mu, log_alpha_sigma = self.log_duals[0], self.log_duals[1], self.log_duals[2]
        weights, mask = top_half_weights(adv, log_eta, cfg.top_fraction)
        eta_loss = temperature_loss(adv, mask, log_eta, cfg.eps_eta)
        log_prob = gaussian_log_prob(mean, std, batch.actions)
        pi_loss = weighted_log_prob_loss(log_prob, weights)
        kl_loss, kl_stats = gaussian_kl_loss((mean_old.reshape(-1, mean.shape[-1]), std_old.reshape(-1, std.shape[-1])),
                                             (mean.reshape(-1, mean.shape[-1]), std.reshape(-1, std.shape[-1])),
                                             (log_alpha_mu, log_alpha_sigma), (cfg.eps_alpha_mu, cfg.eps_alpha_sigma))
        total = pi_loss + kl_loss + eta_loss + value_loss
        eta = log_eta.detach().exp()
        self.optimizer.zero_grad(set_to_none=True)
        self.dual_optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = nn.utils.clip_grad_norm_([*self.policy.parameters(), *self.critic.parameters()], cfg.max_grad_norm)
        if not (torch.isfinite(total) and torch.isfinite(grad_norm) and grads_finite([self.log_duals])):
            self.optimizer.zero_grad(set_to_none=True)      # a batch that would poison the networks: skipped
            self.dual_optimizer.zero_grad(set_to_none=True)
            return {"train/skipped_nonfinite": 1.0, "train/version": self.version}
        lr = scheduled_lr(cfg, self.version)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        self.dual_optimizer.step()
        with torch.no_grad():
            self.log_duals.clamp_(min=math.log(cfg.min_dual))
        self.version += 1
        if self.version % cfg.target_update_interval == 0:
            self.target_policy.load_state_dict(self.policy.state_dict())
        return {"loss/policy": pi_loss.detach(), "loss/value": value_loss.detach(),
                "loss/temperature": eta_loss.detach(), "loss/kl": kl_loss.detach(),
                "loss/total": total.detach(), "dual/eta": eta, **kl_stats,
                "train/advantage_mean": adv.detach().mean(), "train/return_mean": returns.sum(-1).mean(),
                "train/reward_mean": batch.rewards.sum(-1).mean(), "train/grad_norm": grad_norm.detach(),
                "train/policy_std": std.detach().mean(), "train/version": self.version, "train/lr": lr,
                "train/truncations_without_final_obs": unknown}

    def policy_weights(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(arch, params as float32 numpy arrays) of the online policy, for the ``weights`` message."""
        params = {k: v.detach().to("cpu", torch.float32).numpy().copy() for k, v in self.policy.state_dict().items()}
        return self.policy.arch(), params

    def state_dict(self) -> dict:
        """Everything needed to resume: networks, target, optimisers, duals, version, config."""
        config = {f.name: getattr(self.cfg, f.name) for f in fields(self.cfg)}
        return {"algo": self.name, "version": self.version, "config": config, "policy_arch": self.policy.arch(),
                "policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "target_policy": self.target_policy.state_dict(), "log_duals": self.log_duals.detach().clone(),
                "optimizer": self.optimizer.state_dict(), "dual_optimizer": self.dual_optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; a ValueError names a missing key or a different algorithm."""
        required = ("algo", "version", "policy", "critic", "target_policy", "log_duals", "optimizer", "dual_optimizer")
        for key in required:
            if key not in state:
                raise ValueError(f"V-MPO checkpoint is missing {key!r}")
        if state["algo"] != self.name:
            raise ValueError(f"checkpoint is for algo {state['algo']!r}, not {self.name!r}")
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.target_policy.load_state_dict(state["target_policy"])
        with torch.no_grad():
            self.log_duals.copy_(state["log_duals"])
        self.version = int(state["version"])
        # the config's step size (its schedule at the checkpoint's update count), not the checkpoint's
        load_optimizer_state(self.optimizer, state["optimizer"], scheduled_lr(self.cfg, self.version))
        load_optimizer_state(self.dual_optimizer, state["dual_optimizer"], self.cfg.dual_lr)
