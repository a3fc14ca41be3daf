"""The three ways a latent space prior helps the high-level policy (paper Section 3), plus baselines.

- :class:`Explore` (Sec. 3.1): with probability eps (annealed) an env follows a prior sample for
  k ~ Poisson(lambda) steps, conditioned on its last c executed latents; :func:`released_explore` is the
  authors' released variant (prior segments through the warm-up and at each episode start, k = Poisson + 1 <= 64).
- Regularize (Sec. 3.2): the policy loss gains delta * -log pi_hi(z0 | s), z0 ~ prior(. | last c
  latents before s); :class:`Regularize` draws z0 for a replay batch and anneals delta.
- :class:`OptionController` (Sec. 3.3): the policy picks the first latent, the prior continues it
  deterministically (temperature 0) for k - 1 more steps; SAC uses the step-conditioned critic.
  With ``continuation="repeat"`` it is the action-repeat baseline (App. "SAC and Action Repeat").

The prior's context (Sec. 3, "context c"): every integration conditions the prior on the last c executed
latents, c = ``HighLevelConfig.prior_context`` in-process and on the bus alike (Options counts its first
latent as the newest of the c). :class:`LatentHistory` keeps them per env together with how many are real:
right after a reset there are none, and the prior then sees only its start token ("no earlier latents",
:mod:`lsp_core.models.prior`), never zeros posing as latents. :func:`sample_ragged` is the one place that
turns (context, lengths) into prior calls.

Schedules are functions of the number of environment samples seen, so a learner restored from a
checkpoint with its sample count continues them where they were. A *prior source*
(:class:`lsp_core.interfaces.PriorSource`) is anything with
``sample(context [B,c,D] np, horizon, temperature=1, mixture_temperature=1, lengths=None, seed=None) -> [B,h,D]``
(``lengths`` [B]: real latents at the end of each row, None: all c): :class:`LocalPrior` in-process, or
``services.bus.prior_client.PriorClient`` over the bus; a query with a ``seed`` has the same answer from both.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from lsp_core.interfaces import PriorUnavailable  # noqa: F401  (re-exported: where callers have always found it)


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


EXPLORE_SEED_OFFSET = 1_000_003  # Explore's rng seed = run seed + this: a stream apart from the warm-up latents
PRIOR_SEED_OFFSET = 2_000_029    # an in-process prior's generator: apart from the policy's action noise


@dataclass(frozen=True)
class ExploreConfig:
    """z-prior Explore (Sec. 3.1, App. C.4 ablations). The defaults are the paper's text; :func:`released_explore`
    gives the variant of the authors' released code (docs/CONTRACTS.md "Explore, two readings")."""

    eps_start: float = 0.1  # App. ablations: eps 0.1
    eps_anneal_samples: int = 10_000_000  # annealed to 0 over 10M samples
    poisson_lambda: float = 5.0  # k ~ Poisson(lambda = 5)
    length_offset: int = 0  # segment length k = Poisson(lambda) + offset (released code: + 1, never empty)
    max_length: int | None = None  # k capped here (released code: 64, the prior's context); None: no cap
    warmup_prior: bool = False  # released code: during SAC warm-up every idle env follows prior segments
    segment_at_reset: bool = False  # released code: a prior segment at every episode start while eps anneals

    def __post_init__(self) -> None:
        if not 0 <= self.eps_start <= 1 or self.poisson_lambda <= 0:
            raise ValueError(f"ExploreConfig needs 0 <= eps_start <= 1 and poisson_lambda > 0, got {self}")
        if self.length_offset < 0:
            raise ValueError(f"ExploreConfig.length_offset must be >= 0, got {self.length_offset}")
        if self.max_length is not None and self.max_length < 1:
            raise ValueError(f"ExploreConfig.max_length must be >= 1 or None, got {self.max_length}")


RELEASED_MAX_LENGTH = 64  # the released Explore caps segments at the prior's sample length (64 latents)
EXPLORE_VARIANTS = ("paper", "released")


def released_explore(cfg: ExploreConfig) -> ExploreConfig:
    """Explore as the authors' released code runs it (Sec. 3.1 there): prior segments throughout the SAC warm-up,
    one forced at every episode start while eps anneals, length Poisson(lambda) + 1 capped at 64; eps, lambda and
    the annealing stay those of ``cfg``."""
    return dataclasses.replace(cfg, length_offset=1, max_length=RELEASED_MAX_LENGTH, warmup_prior=True,
                               segment_at_reset=True)


def explore_variant(cfg: ExploreConfig, variant: str) -> ExploreConfig:
    """``cfg`` as the method table's Explore ``variant`` reads it: "paper" (as given) or "released"."""
    if variant not in EXPLORE_VARIANTS:
        raise ValueError(f"Explore variant {variant!r} is not one of {EXPLORE_VARIANTS}")
    return released_explore(cfg) if variant == "released" else cfg


@dataclass(frozen=True)
class RegularizeConfig:
    """z-prior Regularize (Sec. 3.2)."""

    delta_start: float = 0.01  # delta 0.01
    delta_anneal_samples: int = 1_000_000  # annealed to 0 over 1M samples

    def __post_init__(self) -> None:
        if self.delta_start < 0:
            raise ValueError(f"RegularizeConfig needs delta_start >= 0, got {self}")


@dataclass(frozen=True)
class OptionsConfig:
    """z-prior Options (Sec. 3.3): option length k in {2, 4, 6}."""

    length: int = 2
    continuation: str = "prior"  # "prior" (z-prior Options) or "repeat" (action-repeat baseline)

    def __post_init__(self) -> None:
        if self.length < 1 or self.continuation not in ("prior", "repeat"):
            raise ValueError(f"OptionsConfig needs length >= 1 and continuation in ('prior', 'repeat'), got {self}")


def check_lengths(lengths, batch: int, context_len: int) -> np.ndarray:
    """``lengths`` [B] ints in [0, c] (None: every row's c latents are real); ValueError naming the field."""
    if lengths is None:
        return np.full(batch, context_len, np.int64)
    out = np.asarray(lengths)
    if out.shape != (batch,) or not np.all(np.isfinite(out)) or not np.all(np.mod(out, 1) == 0):
        raise ValueError(f"lengths must be {batch} integers (one per context row), got shape {out.shape}")
    out = out.astype(np.int64)
    if out.size and (out.min() < 0 or out.max() > context_len):
        raise ValueError(f"lengths must lie in [0, {context_len}] (the context's time length), got {out.tolist()}")
    return out


def sample_ragged(prior, context, lengths, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
                  generator: torch.Generator | None = None) -> np.ndarray:
    """Continue each row of ``context`` [B,c,D] from its last ``lengths[b]`` latents -> [B,horizon,D] (Sec. 3).

    Rows are grouped by their number of real latents (ascending) and each group is one ``prior.sample``
    call on start token + those latents, so a row after a reset (length 0) sees the start token only.
    The groups draw from ``generator`` in that order: the same (query, seed) gives the same latents
    in-process (:class:`LocalPrior`) and in ``lsp serve prior``.
    """
    context = np.asarray(context, np.float32)
    if context.ndim != 3:
        raise ValueError(f"context must have shape [B, c, D], got {context.shape}")
    batch, width, dim = context.shape
    lengths = check_lengths(lengths, batch, width)
    out = np.empty((batch, horizon, dim), np.float32)
    for length in sorted(set(lengths.tolist())):
        rows = np.flatnonzero(lengths == length)
        ctx = torch.as_tensor(context[rows, width - length:])
        with torch.no_grad():
            out[rows] = prior.sample(ctx, horizon, temperature, mixture_temperature, generator).numpy()
    return out


class LocalPrior:
    """In-process prior source around a :class:`~lsp_core.models.prior.LatentPrior` (implements
    :class:`lsp_core.interfaces.PriorSource`): its own generator, or a fresh one seeded by a query's ``seed``."""

    def __init__(self, prior, seed: int = 0) -> None:
        self.prior = prior
        self.latent_dim = prior.latent_dim
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               lengths=None, seed: int | None = None) -> np.ndarray:
        gen = self.generator if seed is None else torch.Generator().manual_seed(int(seed))
        return sample_ragged(self.prior, context, lengths, horizon, temperature, mixture_temperature, gen)


class LatentHistory:
    """The last c executed latents per env (``latents`` [n,c,D], newest last) and how many are real
    (``lengths`` [n] in [0, c]); ``reset(rows)`` forgets an env's past (its prior sees the start token)."""

    def __init__(self, num_envs: int, context: int, latent_dim: int) -> None:
        if context < 0:
            raise ValueError(f"prior context c must be >= 0, got {context}")
        self.context = context
        self.latents = np.zeros((num_envs, context, latent_dim), np.float32)
        self.lengths = np.zeros(num_envs, np.int64)

    def push(self, z: np.ndarray) -> None:
        if self.context:
            self.latents = np.concatenate([self.latents[:, 1:], np.asarray(z, np.float32)[:, None]], axis=1)
            self.lengths = np.minimum(self.lengths + 1, self.context)

    def reset(self, rows) -> None:
        rows = np.atleast_1d(np.asarray(rows, int))
        self.latents[rows] = 0.0
        self.lengths[rows] = 0


class Explore:
    """Per-env eps-greedy switching between the policy and prior sequences (Sec. 3.1).

    ``select(policy_z [n,D], history [n,c,D], samples, lengths [n] | None, warmup=False) -> (z [n,D], from_prior [n] bool)``:
    an idle env starts a prior segment with probability eps(samples), of k = Poisson(lambda) + ``length_offset``
    latents (at most ``max_length``; k = 0 starts none), conditioned on its last c latents (its real ones only,
    ``lengths``). ``warmup`` (the high level acts without a policy, App. C.4) makes every idle env start one when
    ``warmup_prior``; with ``segment_at_reset`` an env starts one at each episode start while eps anneals.
    ``reset(rows)`` drops queued prior latents of envs whose episode ended (their next step is an episode start).
    """

    def __init__(self, cfg: ExploreConfig, prior_source, num_envs: int, latent_dim: int, seed: int = 0) -> None:
        self.cfg, self.prior, self.n, self.dim = cfg, prior_source, num_envs, latent_dim
        self.eps = LinearSchedule(cfg.eps_start, 0.0, cfg.eps_anneal_samples)
        self.rng = np.random.default_rng(seed)
        self.queue = [np.zeros((0, latent_dim), np.float32) for _ in range(num_envs)]
        self.episode_start = np.ones(num_envs, bool)
        self.counts = {"explore/prior_steps": 0, "explore/policy_steps": 0, "explore/segments": 0, "explore/prior_failures": 0}

    def reset(self, rows) -> None:
        for i in np.atleast_1d(rows):
            self.queue[int(i)] = self.queue[int(i)][:0]
            self.episode_start[int(i)] = True

    def _segment_length(self) -> int:
        k = int(self.rng.poisson(self.cfg.poisson_lambda)) + self.cfg.length_offset
        return k if self.cfg.max_length is None else min(k, self.cfg.max_length)

    def _starts(self, samples: int, warmup: bool) -> list[int]:
        """Idle envs that start a segment now: all during warm-up (``warmup_prior``), those at an episode start
        (``segment_at_reset``, while eps anneals), else each with probability eps (one draw per remaining idle env)."""
        idle = [i for i in range(self.n) if len(self.queue[i]) == 0]
        if warmup and self.cfg.warmup_prior:
            return idle
        forced = self.cfg.segment_at_reset and samples < self.cfg.eps_anneal_samples
        eps = self.eps(samples)
        return [i for i in idle if (forced and self.episode_start[i]) or self.rng.random() < eps]

    def _start_sequences(self, history: np.ndarray, samples: int, real, warmup: bool) -> None:
        starts = self._starts(samples, warmup)
        lengths = {i: self._segment_length() for i in starts}
        starts = [i for i in starts if lengths[i] > 0]
        if not starts:
            return
        horizon = max(lengths[i] for i in starts)
        real = check_lengths(real, self.n, history.shape[1])
        try:
            seqs = self.prior.sample(history[starts], horizon, lengths=real[starts])
        except PriorUnavailable:
            self.counts["explore/prior_failures"] += len(starts)
            return
        for row, i in enumerate(starts):
            self.queue[i] = np.asarray(seqs[row, :lengths[i]], np.float32)
        self.counts["explore/segments"] += len(starts)

    def select(self, policy_z: np.ndarray, history: np.ndarray, samples: int, lengths=None,
               warmup: bool = False) -> tuple[np.ndarray, np.ndarray]:
        self._start_sequences(history, samples, lengths, warmup)
        self.episode_start[:] = False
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
    """Adds ``prior_z0`` and ``reg_weight`` to a replay batch that carries ``context`` [B,c,D] (Sec. 3.2) and
    ``context_len`` [B] (its real latents; absent: all c)."""

    def __init__(self, cfg: RegularizeConfig, prior_source) -> None:
        self.cfg, self.prior = cfg, prior_source
        self.delta = LinearSchedule(cfg.delta_start, 0.0, cfg.delta_anneal_samples)

    def augment(self, batch: dict, samples: int) -> dict:
        delta = self.delta(samples)
        if delta <= 0:
            return batch
        lengths = batch["context_len"].numpy().astype(np.int64) if "context_len" in batch else None
        z0 = self.prior.sample(batch["context"].numpy(), 1, lengths=lengths)[:, 0]
        return {**batch, "prior_z0": torch.as_tensor(z0, dtype=torch.float32), "reg_weight": torch.tensor(delta)}


class OptionController:
    """Temporally extended high-level actions of length k (Sec. 3.3; action repeat baseline).

    ``begin(rows, first [m,D], history [m,c,D], lengths [m] | None)`` plans the next k latents for envs ``rows``:
    the prior continues from the last c latents counting ``first`` as the newest (the c-1 before it,
    real ones only, then ``first``);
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

    def begin(self, rows: np.ndarray, first: np.ndarray, history: np.ndarray, lengths=None) -> None:
        rows = np.asarray(rows, int)
        if len(rows) == 0:
            return
        self.plan[rows, 0] = first
        if self.cfg.length > 1:
            if self.cfg.continuation == "repeat":
                self.plan[rows, 1:] = first[:, None]
            else:
                context, lens = option_context(first, history, lengths)
                self.plan[rows, 1:] = self.prior.sample(context, self.cfg.length - 1, temperature=0.0, lengths=lens)
        self.index[rows] = 0

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        if self.needs_decision.any():
            raise RuntimeError(f"envs {np.flatnonzero(self.needs_decision).tolist()} have no option; call begin first")
        step = self.index.copy()
        z = self.plan[np.arange(self.n), step]
        self.index += 1
        return z, step


def option_context(first: np.ndarray, history: np.ndarray, lengths=None) -> tuple[np.ndarray, np.ndarray]:
    """Options' prior context (Sec. 3.3): the c-1 latents before the option (real ones only) and the first
    latent as the newest -> (context [m,max(c,1),D], lengths [m] >= 1)."""
    first = np.asarray(first, np.float32)
    width = history.shape[1]
    lengths = check_lengths(lengths, len(first), width)
    if width == 0:
        return first[:, None], np.ones(len(first), np.int64)
    context = np.concatenate([history[:, 1:], first[:, None]], axis=1)
    return context, np.minimum(lengths, width - 1) + 1
