"""The V-MPO learner's feeder: unroll messages -> batches of trajectories (paper App. C.3).

Bus-free learning logic the learner service (``services/learner/service.py``) holds as its feeder:
``add(unroll)`` then ``next_batch(version) -> Unroll | None``. Bounded staleness (App. C.3: V-MPO is
on-policy) and a memory bound on buffered unrolls; fields as the ``unroll`` wire kind (:mod:`lsp_core.wire`).
"""
from __future__ import annotations

import collections
import logging

from lsp_core.interfaces import ObsSpec

log = logging.getLogger("lsp.learner")


class TrajectoryBatcher:
    """V-MPO feeder: buffers unroll columns and hands out batches of ``batch_trajectories``.

    Unrolls whose policy version lags the learner by more than ``max_version_lag`` updates are
    dropped and counted (bounded staleness); lags of used data are kept for min/avg/max metrics.
    At most ``max_buffered_batches`` batches are held; beyond that the oldest unrolls are dropped
    and counted (memory stays bounded when actors outpace training).
    """

    def __init__(self, spec: ObsSpec, batch_trajectories: int, max_version_lag: int, max_buffered_batches: int = 4) -> None:
        self.spec, self.batch_trajectories, self.max_version_lag = spec, batch_trajectories, max_version_lag
        self.max_buffered = max_buffered_batches * batch_trajectories     # memory bound when training lags behind
        self.buffer: collections.deque = collections.deque()
        self.buffered = 0
        self.counts = collections.Counter()
        self.lags: list[int] = []

    def add(self, msg: dict) -> None:
        value_dim = msg["obs_policy"].shape[2] + msg["obs_value_extra"].shape[2]
        dims = (msg["obs_policy"].shape[2], value_dim, msg["actions"].shape[2], tuple(msg["reward_names"]))
        want = (self.spec.obs_policy_dim, self.spec.obs_value_dim, self.spec.act_dim, self.spec.reward_names)
        if dims != want:
            self.counts["dropped_shape"] += 1
            log.warning("dropped unroll from actor %s: dims %s, learner expects %s", msg["actor_id"], dims, want)
            return
        self.buffer.append(msg)
        self.buffered += msg["obs_policy"].shape[1]
        while self.buffered - self.buffer[0]["obs_policy"].shape[1] >= self.max_buffered:
            self.buffered -= self.buffer.popleft()["obs_policy"].shape[1]      # on-policy: keep the freshest data
            self.counts["dropped_buffer_full"] += 1

    def next_batch(self, version: int):
        from lsp_core.lowlevel.vmpo import Unroll, split_unroll_columns

        while self.buffer and version - self.buffer[0]["policy_version"] > self.max_version_lag:
            self.counts["dropped_stale"] += 1
            self.buffered -= self.buffer.popleft()["obs_policy"].shape[1]
        if self.buffered < self.batch_trajectories:
            return None
        self.buffered -= self.batch_trajectories
        parts, need = [], self.batch_trajectories
        while need > 0:
            msg = self.buffer.popleft()
            width = msg["obs_policy"].shape[1]
            if width > need:      # split: the rest of this unroll's columns stay for the next batch
                msg, rest = split_unroll_columns(msg, need, _COLUMN_KEYS)  # final-obs rows go with their env
                self.buffer.appendleft(rest)
                width = need
            parts.append(msg)
            self.lags.append(version - msg["policy_version"])
            need -= width
        return Unroll.from_arrays(parts)


_COLUMN_KEYS = ("obs_policy", "obs_value_extra", "actions", "rewards", "terminated", "truncated")
