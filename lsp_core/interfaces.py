"""The few contracts the processes meet (docs/DESIGN.md), as ``typing.Protocol``s.

Learning code (``lsp_core``) is written against these; ``services/`` supplies the bus-backed
implementations, tests and the in-process paths the in-memory ones. Each contract states its call
sequence. Implementations:

================  ==========================================  =============================================
contract          over the bus (services/)                    in-process (lsp_core / services in-memory)
================  ==========================================  =============================================
WeightsSource     bus.session.ZenohWeightsSource              actors.lowlevel.InMemoryWeights
TrajectorySink    bus.session.ZenohTrajectorySink             actors.lowlevel.InMemorySink
Feeder            --                                          lowlevel.batcher.TrajectoryBatcher,
                                                              highlevel.feeder.ReplayFeeder
LearnerAlgorithm  (held by learner.service.LearnerCore)       lowlevel.vmpo.VMPOLearner,
                                                              learner.sac.SACAlgorithm
PriorSource       prior.sources.ResilientPrior,               highlevel.integrations.LocalPrior
                  bus.prior_client.PriorClient
================  ==========================================  =============================================

:class:`ObsSpec` is the observation spec itself (a value, not a protocol): the sizes an actor's
environment produces and a learner's networks take.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable


class PriorUnavailable(RuntimeError):
    """The prior could not answer (service down or timed out); callers fall back to the policy.

    Defined here (no torch) so that :class:`services.bus.prior_client.PriorClient` imports without torch;
    :mod:`lsp_core.highlevel.integrations` re-exports it."""


@dataclass(frozen=True)
class ObsSpec:
    """Sizes the networks need: policy/value input dims, action dims, reward term names.

    Written by the side that owns the environment (``lsp highlevel spec``, the low-level actor's
    ``obs_spec_from_env``) and read by the learner, which builds its networks from it."""

    obs_policy_dim: int
    obs_value_dim: int
    act_dim: int
    reward_names: tuple[str, ...]

    def __post_init__(self) -> None:
        for name in ("obs_policy_dim", "obs_value_dim", "act_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1 << 20:
                raise ValueError(f"ObsSpec.{name} must be an integer in [1, 2**20], got {value!r}")
        if self.obs_value_dim < self.obs_policy_dim:
            raise ValueError(f"ObsSpec.obs_value_dim ({self.obs_value_dim}) must be >= obs_policy_dim "
                             f"({self.obs_policy_dim}): the value sees the policy's inputs and more")
        if not self.reward_names or not all(isinstance(n, str) and n for n in self.reward_names):
            raise ValueError(f"ObsSpec.reward_names must be non-empty strings, got {self.reward_names!r}")


@runtime_checkable
class WeightsSource(Protocol):
    """Where an actor gets policy parameters.

    Call sequence: ``latest()`` any number of times, never blocking; it returns None until a first
    weights message (``{"version", "arch", "params", [...]}``, :mod:`lsp_core.wire` kind ``weights``)
    is held, then the same object until weights that supersede it arrive, so an actor applies each
    message once (compare with ``is``)."""

    def latest(self) -> dict | None: ...


@runtime_checkable
class TrajectorySink(Protocol):
    """Where an actor puts its experience.

    Call sequence: ``ready()`` (is a consumer alive? False: wait, do not put), then ``put(msg)`` with the
    fields of one ``unroll`` or ``transitions`` wire message, which carries the policy version that acted."""

    def ready(self) -> bool: ...

    def put(self, msg: dict) -> None: ...


@runtime_checkable
class Feeder(Protocol):
    """Turns experience messages into training batches for a learner algorithm.

    Call sequence: ``add(msg)`` for every arriving message (unusable ones are dropped and counted in
    ``counts``), then ``next_batch(version)`` -> a batch or None (not enough data, or the schedule allows
    no step yet), with ``version`` the learner's current policy version (staleness is measured from it)."""

    counts: dict

    def add(self, msg: dict) -> None: ...

    def next_batch(self, version: int): ...


@runtime_checkable
class LearnerAlgorithm(Protocol):
    """A learning algorithm with no bus, files or printing.

    Call sequence: optionally ``load_state_dict(state)`` (resume); then repeatedly ``step(batch) ->
    metrics`` (a flat dict of floats with namespaced keys; ``version`` grows by one per step) and
    ``policy_weights() -> (arch, params)`` to publish; ``state_dict()`` whenever a checkpoint is due."""

    version: int

    def step(self, batch) -> dict: ...

    def policy_weights(self) -> tuple[dict, dict]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@runtime_checkable
class PriorSource(Protocol):
    """Latent sequences from a latent space prior for Explore, Regularize and Options (paper Sec. 3).

    Call sequence: ``sample(context [B,c,D], horizon, temperature, mixture_temperature, lengths, seed)``
    any number of times -> [B,horizon,D] float32. ``lengths`` [B] says how many of each row's last latents
    are real (0: only the prior's start token, right after a reset; None: all c); temperature 0 is the
    deterministic mode (Options). A query with a ``seed`` has one answer, in-process and over the bus.
    May raise :class:`PriorUnavailable` (callers fall back)."""

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               lengths=None, seed: int | None = None): ...
