"""The three ways a latent space prior helps the high-level policy (paper Section 3), plus baselines.

- :class:`Explore` (Sec. 3.1): with probability eps (annealed) an env follows a prior sample for
  k ~ Poisson(lambda) steps, conditioned on its last c executed latents.
- Regularize (Sec. 3.2): the policy loss gains delta * -log pi_hi(z0 | s), z0 ~ prior(. | last c
  latents before s); :class:`Regularize` draws z0 for a replay batch and anneals delta.
- :class:`OptionController` (Sec. 3.3): the policy picks the first latent, the prior continues it
  deterministically (temperature 0) for k - 1 more steps; SAC uses the step-conditioned critic.
  With ``continuation="repeat"`` it is the action-repeat baseline (App. "SAC and Action Repeat").

Schedules are functions of the number of environment samples seen, so a learner restored from a
checkpoint with its sample count continues them where they were. A *prior source* is anything with
``sample(context [B,c,D] np, horizon, temperature=1, mixture_temperature=1) -> [B,h,D] np``:
:class:`LocalPrior` in-process, or :class:`~services.bus.prior_client.PriorClient` over the bus.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


class PriorUnavailable(RuntimeError):
    """The prior could not answer (service down or timed out); callers fall back to the policy."""


@dataclass(frozen=True)
class LinearSchedule:
    """start -> end linearly over ``over_samples`` environment samples, then constant."""

    start: float
    end: float
    over_samples: int

    def __post_init__(self) -> None:
        if self.over_samples < 1:
            raise ValueError(f"LinearSchedule.over_samples must be >= 1, got {self.over_samples}")

    def __call__(self, samples: int) -> float:
        frac = min(1.0, max(0, samples) / self.over_samples)
        return self.start + (self.end - self.start) * frac


@dataclass(frozen=True)
class ExploreConfig:
    """z-prior Explore (Sec. 3.1, App. C.4 ablations)."""

    eps_start: float = 0.1  # App. ablations: eps 0.1
    eps_anneal_samples: int = 10_000_000  # annealed to 0 over 10M samples
    poisson_lambda: float = 5.0  # k ~ Poisson(lambda = 5)
    context: int = 1  # c in {1, 4, 8}: last c high-level actions condition the prior

    def __post_init__(self) -> None:
        if not 0 <= self.eps_start <= 1 or self.poisson_lambda <= 0 or self.context < 0:
            raise ValueError(f"ExploreConfig needs 0 <= eps_start <= 1, poisson_lambda > 0 and context >= 0, got {self}")


@dataclass(frozen=True)
class RegularizeConfig:
    """z-prior Regularize (Sec. 3.2)."""

    delta_start: float = 0.01  # delta 0.01
    delta_anneal_samples: int = 1_000_000  # annealed to 0 over 1M samples
    context: int = 1

    def __post_init__(self) -> None:
        if self.delta_start < 0 or self.context < 0:
            raise ValueError(f"RegularizeConfig needs delta_start >= 0 and context >= 0, got {self}")


@dataclass(frozen=True)
class OptionsConfig:
    """z-prior Options (Sec. 3.3): option length k in {2, 4, 6}."""

    length: int = 2
    continuation: str = "prior"  # "prior" (z-prior Options) or "repeat" (action-repeat baseline)

    def __post_init__(self) -> None:
        if self.length < 1 or self.continuation not in ("prior", "repeat"):
            raise ValueError(f"OptionsConfig needs length >= 1 and continuation in ('prior', 'repeat'), got {self}")


class LocalPrior:
    """In-process prior source around a :class:`~lsp_core.models.prior.LatentPrior`."""

    def __init__(self, prior, seed: int = 0) -> None:
        self.prior = prior
        self.latent_dim = prior.latent_dim
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0) -> np.ndarray:
        ctx = torch.as_tensor(np.asarray(context, np.float32))
        with torch.no_grad():
            return self.prior.sample(ctx, horizon, temperature, mixture_temperature, self.generator).numpy()


class Explore:
    """Per-env eps-greedy switching between the policy and prior sequences (Sec. 3.1).

    ``select(policy_z [n,D], history [n,c,D], samples) -> (z [n,D], from_prior [n] bool)``;
    ``reset(rows)`` drops queued prior latents of envs whose episode ended.
    """

    def __init__(self, cfg: ExploreConfig, prior_source, num_envs: int, latent_dim: int, seed: int = 0) -> None:
        self.cfg, self.prior, self.n, self.dim = cfg, prior_source, num_envs, latent_dim
        self.eps = LinearSchedule(cfg.eps_start, 0.0, cfg.eps_anneal_samples)
        self.rng = np.random.default_rng(seed)
        self.queue = [np.zeros((0, latent_dim), np.float32) for _ in range(num_envs)]
        self.counts = {"explore/prior_steps": 0, "explore/policy_steps": 0, "explore/segments": 0, "explore/prior_failures": 0}

    def reset(self, rows) -> None:
        for i in np.atleast_1d(rows):
            self.queue[int(i)] = self.queue[int(i)][:0]

    def _start_sequences(self, history: np.ndarray, samples: int) -> None:
        idle = [i for i in range(self.n) if len(self.queue[i]) == 0]
        eps = self.eps(samples)
        starts = [i for i in idle if self.rng.random() < eps]
        lengths = {i: int(self.rng.poisson(self.cfg.poisson_lambda)) for i in starts}
        starts = [i for i in starts if lengths[i] > 0]
        if not starts:
            return
        horizon = max(lengths[i] for i in starts)
        context = history[starts][:, history.shape[1] - self.cfg.context:] if self.cfg.context else history[starts][:, :0]
        try:
            seqs = self.prior.sample(context, horizon)
        except PriorUnavailable:
            self.counts["explore/prior_failures"] += len(starts)
            return
        for row, i in enumerate(starts):
            self.queue[i] = np.asarray(seqs[row, :lengths[i]], np.float32)
        self.counts["explore/segments"] += len(starts)

    def select(self, policy_z: np.ndarray, history: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
        self._start_sequences(history, samples)
        z = np.array(policy_z, np.float32, copy=True)
        from_prior = np.zeros(self.n, bool)
        for i in range(self.n):
            if len(self.queue[i]):
                z[i], self.queue[i] = self.queue[i][0], self.queue[i][1:]
                from_prior[i] = True
        self.counts["explore/prior_steps"] += int(from_prior.sum())
        self.counts["explore/policy_steps"] += int((~from_prior).sum())
        return z, from_prior


class Regularize:
    """Adds ``prior_z0`` and ``reg_weight`` to a replay batch that carries ``context`` [B,c,D] (Sec. 3.2)."""

    def __init__(self, cfg: RegularizeConfig, prior_source) -> None:
        self.cfg, self.prior = cfg, prior_source
        self.delta = LinearSchedule(cfg.delta_start, 0.0, cfg.delta_anneal_samples)

    def augment(self, batch: dict, samples: int) -> dict:
        delta = self.delta(samples)
        if delta <= 0:
            return batch
        context = batch["context"].numpy()
        context = context[:, context.shape[1] - self.cfg.context:] if self.cfg.context else context[:, :0]
        z0 = self.prior.sample(context, 1)[:, 0]
        return {**batch, "prior_z0": torch.as_tensor(z0, dtype=torch.float32), "reg_weight": torch.tensor(delta)}


class OptionController:
    """Temporally extended high-level actions of length k (Sec. 3.3; action repeat baseline).

    ``begin(rows, first [m,D], history [m,c,D])`` plans the next k latents for envs ``rows``;
    ``next()`` -> (z [n,D], step_index [n]) executes one step of every env's current option.
    """

    def __init__(self, cfg: OptionsConfig, num_envs: int, latent_dim: int, prior_source=None) -> None:
        if cfg.continuation == "prior" and prior_source is None and cfg.length > 1:
            raise ValueError("z-prior Options needs a prior source")
        self.cfg, self.prior, self.n = cfg, prior_source, num_envs
        self.plan = np.zeros((num_envs, cfg.length, latent_dim), np.float32)
        self.index = np.full(num_envs, cfg.length, int)  # >= length: the env needs a new decision

    @property
    def needs_decision(self) -> np.ndarray:
        return self.index >= self.cfg.length

    def end(self, rows) -> None:
        self.index[np.atleast_1d(rows)] = self.cfg.length

    def begin(self, rows: np.ndarray, first: np.ndarray, history: np.ndarray) -> None:
        rows = np.asarray(rows, int)
        if len(rows) == 0:
            return
        self.plan[rows, 0] = first
        if self.cfg.length > 1:
            if self.cfg.continuation == "repeat":
                self.plan[rows, 1:] = first[:, None]
            else:
                context = np.concatenate([history[:, 1:], first[:, None]], axis=1) if history.shape[1] else first[:, None]
                self.plan[rows, 1:] = self.prior.sample(context, self.cfg.length - 1, temperature=0.0)
        self.index[rows] = 0

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        if self.needs_decision.any():
            raise RuntimeError(f"envs {np.flatnonzero(self.needs_decision).tolist()} have no option; call begin first")
        step = self.index.copy()
        z = self.plan[np.arange(self.n), step]
        self.index += 1
        return z, step
