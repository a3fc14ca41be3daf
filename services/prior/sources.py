"""Prior sources for the distributed high level that survive a prior service going away (docs/CONTRACTS.md).

A prior source (:class:`lsp_core.interfaces.PriorSource`) answers ``sample(context [B,c,D], horizon, temperature,
mixture_temperature, lengths, seed) -> [B,h,D]``. :class:`ResilientPrior` wraps the bus client
(:class:`~services.bus.prior_client.PriorClient`): it opens the client lazily, turns any failure into
:class:`~lsp_core.highlevel.integrations.PriorUnavailable` (callers fall back to their policy and count it)
and, after a failure, refuses at once for ``retry_s`` so an actor does not stall a query timeout per
step while the service is down; the next query after that window tries the service again, so the
prior is used again as soon as the service is back. :class:`RepeatOnFailure` is the Options fallback
(Sec. 3.3): without an answer the option repeats its first latent (the action-repeat baseline).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from services.bus.prior_client import PriorClient, PriorQueryError
from lsp_core.highlevel.integrations import PriorUnavailable

log = logging.getLogger("lsp.prior_source")


@dataclass(frozen=True)
class PriorSourceConfig:
    """Where and how patiently to query the prior service (``--prior-connect``, ``--prior-timeout-s``)."""

    connect: tuple[str, ...] = ()   # empty: query through the caller's own bus session (same router and run)
    run: str = "default"
    timeout_s: float = 1.0       # an explore query answers in milliseconds (docs/results.md)
    retry_s: float = 1.0         # after a failure, fall back without asking for this long
    zenoh_config: str | None = None   # the Zenoh json5 file (TLS, identity) of the client's own session

    def __post_init__(self) -> None:
        if self.timeout_s <= 0 or self.retry_s < 0:
            raise ValueError(f"PriorSourceConfig needs timeout_s > 0 and retry_s >= 0, got {self.timeout_s}, {self.retry_s}")


class ResilientPrior:
    """A :class:`PriorClient` that is opened on first use and backs off after failures.

    With ``cfg.connect`` empty it queries through ``session`` (the caller's bus session, already in the
    run's namespace); otherwise the client opens its own session to ``cfg.connect`` in ``cfg.run``. ``counts`` holds
    ``prior/queries``, ``prior/failures`` (the service did not answer), ``prior/refused`` (it replied
    with an error: logged, also a fallback) and ``prior/skipped`` (not asked during the back-off window).
    """

    def __init__(self, cfg: PriorSourceConfig, session=None, clock=time.monotonic) -> None:
        if not cfg.connect and session is None:
            raise ValueError("ResilientPrior needs prior endpoints (PriorSourceConfig.connect) or an open bus session")
        self.cfg, self.clock = cfg, clock
        self.session = None if cfg.connect else session
        self.client = None
        self.retry_at = 0.0
        self.counts = {"prior/queries": 0, "prior/failures": 0, "prior/skipped": 0, "prior/refused": 0}

    def _client(self):
        if self.client is None:
            self.client = PriorClient(connect=list(self.cfg.connect), run=self.cfg.run, timeout_s=self.cfg.timeout_s,
                                      session=self.session, open_timeout_s=self.cfg.timeout_s,
                                      zenoh_config=self.cfg.zenoh_config)
        return self.client

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               lengths=None, seed: int | None = None) -> np.ndarray:
        if self.clock() < self.retry_at:
            self.counts["prior/skipped"] += 1
            raise PriorUnavailable(f"prior service failed recently; retrying after {self.cfg.retry_s}s")
        self.counts["prior/queries"] += 1
        try:
            return self._client().sample(context, horizon, temperature, mixture_temperature, lengths, seed)
        except PriorUnavailable:
            self.counts["prior/failures"] += 1
            self.retry_at = self.clock() + self.cfg.retry_s
            raise
        except PriorQueryError as exc:
            self.counts["prior/refused"] += 1
            log.warning("prior service refused a query: %s", exc)
            raise PriorUnavailable(str(exc)) from None

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None


class RepeatOnFailure:
    """Options' continuation source: the prior's answer, or the first latent repeated when it has none."""

    def __init__(self, prior_source) -> None:
        self.prior = prior_source
        self.failures = 0

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               lengths=None, seed: int | None = None) -> np.ndarray:
        try:
            return self.prior.sample(context, horizon, temperature, mixture_temperature, lengths, seed)
        except PriorUnavailable:
            self.failures += len(context)
            last = np.asarray(context, np.float32)[:, -1:]
            return np.repeat(last, horizon, axis=1)
