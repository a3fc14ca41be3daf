"""Actors: step ``envs_per_actor`` humanoids in lockstep with batched policy inference and publish
unrolls of 32 steps (paper App. C.3; docs/DESIGN.md "Actors").

:func:`run_actor` is the loop and knows nothing about processes or Zenoh: it is handed a batched
env, a :class:`~lsp_core.interfaces.WeightsSource` and a :class:`~lsp_core.interfaces.TrajectorySink`.
Tests pass the in-memory ones here;
:func:`main` (``lsp actor``) passes the Zenoh ones from services/bus/session.py.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from lsp_core.envs.rewards import REWARD_TERMS as REWARD_KEYS
from lsp_core.interfaces import TrajectorySink, WeightsSource
from lsp_core.lowlevel.policy import POLICY_KEYS, flatten_obs, load_policy
from lsp_core.lowlevel.rollout import VALUE_EXTRA_KEYS, EpisodeStats, collect_unroll, reward_terms
from services.actors.rates import RATE_WINDOW_S, WindowedRate

log = logging.getLogger("lsp.actor")
__all__ = ["REWARD_KEYS", "VALUE_EXTRA_KEYS", "EpisodeStats", "collect_unroll", "reward_terms", "run_actor", "serve"]


@dataclass
class ActorConfig:
    actor_id: int = 0
    envs_per_actor: int = 16          # the paper's 320 actors = actor processes x envs_per_actor
    unroll_len: int = 32              # App. C.3: trajectories of length 32
    seed: int = 0                     # env and sampling seeds derive from (seed, actor_id)
    max_unrolls: int | None = None    # stop after this many (None: until stopped)
    policy_keys: tuple[str, ...] = POLICY_KEYS
    value_extra_keys: tuple[str, ...] = VALUE_EXTRA_KEYS

    def __post_init__(self) -> None:
        if self.actor_id < 0 or self.envs_per_actor < 1 or self.unroll_len < 1:
            raise ValueError(f"ActorConfig needs actor_id >= 0, envs_per_actor >= 1, unroll_len >= 1; got {self}")

    @property
    def env_seed(self) -> int:
        return self.seed * 100_003 + self.actor_id * 1_009


class InMemoryWeights(WeightsSource):
    def __init__(self) -> None:
        self._latest: dict | None = None

    def set(self, version: int, arch: dict, params: dict) -> None:
        self._latest = {"version": version, "arch": arch, "params": params}

    def latest(self) -> dict | None:
        return self._latest


class InMemorySink(TrajectorySink):
    def __init__(self) -> None:
        self.unrolls: list[dict] = []

    def ready(self) -> bool:
        return True

    def put(self, unroll: dict) -> None:
        self.unrolls.append(unroll)


def run_actor(cfg: ActorConfig, envs, weights: WeightsSource, sink: TrajectorySink, stop: threading.Event,
              report: Callable[[dict], None] | None = None) -> int:
    """Unroll forever (until ``stop`` or ``cfg.max_unrolls``): apply newer weights between unrolls,
    wait while the sink has no consumer, put each unroll with its policy version. Returns unrolls sent."""
    import torch

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(cfg.env_seed)
    obs = envs.reset()
    episodes = EpisodeStats(cfg.envs_per_actor)
    policy, version, sent, env_steps, waiting, held = None, -1, 0, 0, False, None
    refused, steps_rate = 0, WindowedRate(RATE_WINDOW_S)
    while not stop.is_set() and (cfg.max_unrolls is None or sent < cfg.max_unrolls):
        newest = weights.latest()
        if newest is not None and newest is not held:      # the source keeps only weights that supersede
            held = newest
            try:
                policy, version = load_policy(newest, reuse=policy), int(newest["version"])
            except (ValueError, RuntimeError, KeyError) as exc:   # keep acting with the current weights
                refused += 1
                log.warning("actor %d: weights version %s refused, keeping version %d: %s", cfg.actor_id,
                            newest.get("version"), version, exc)
        if policy is None or not sink.ready():
            if policy is not None and not waiting:
                log.info("actor %d: no learner alive; waiting (unrolls paused)", cfg.actor_id)
            waiting = policy is not None
            stop.wait(0.05)
            continue
        waiting = False
        unroll, obs = collect_unroll(cfg, envs, policy, obs, gen, episodes)
        sink.put({**unroll, "actor_id": cfg.actor_id, "policy_version": version, "seq": sent})
        sent += 1
        env_steps += cfg.unroll_len * cfg.envs_per_actor
        now = time.monotonic()
        steps_rate.add(now, env_steps)
        if report is not None:
            report({"unrolls": sent, "env_steps": env_steps, **steps_rate.metrics(now, "env_steps_per_s"),
                    "policy_version": version, "weights_refused": refused + getattr(weights, "refused", 0),
                    "episodes": unroll["episode_lengths"],
                    "episode_returns": unroll["episode_returns"]})
    return sent


def make_envs(task: str, n: int, seed: int, data: str | None, **task_kwargs):
    """The batched humanoid envs (``lsp_core.envs.BatchEnv``, docs/envs.md) for ``task``; ``data`` is the clip store."""
    from lsp_core.envs import BatchEnv, make_config

    if data is not None:
        task_kwargs["store"] = str(data)
    return BatchEnv(make_config(task, **task_kwargs), n, seed)


def obs_spec_from_env(envs, policy_keys: tuple[str, ...] = POLICY_KEYS, value_extra_keys: tuple[str, ...] = VALUE_EXTRA_KEYS):
    """The learner's :class:`services.learner.service.ObsSpec` read off a real env (one reset and one step)."""
    from services.learner.service import ObsSpec

    obs = envs.reset()
    act_dim = len(envs.actuator_names)
    _, _, _, _, info = envs.step(np.zeros((flatten_obs(obs, policy_keys).shape[0], act_dim), np.float32))
    names, _ = reward_terms(np.zeros(1), info)
    policy_dim = flatten_obs(obs, policy_keys).shape[1]
    return ObsSpec(policy_dim, policy_dim + flatten_obs(obs, value_extra_keys).shape[1], act_dim, tuple(names))


class _ThrottledReport:
    """Publishes the actor's counters on ``metrics/actor/<id>`` at most every ``every_s`` seconds."""

    def __init__(self, bus, every_s: float = 1.0, log_every_s: float = 30.0) -> None:
        self.bus, self.every_s, self.log_every_s = bus, every_s, log_every_s
        self.last = self.last_log = time.monotonic()

    def __call__(self, stats: dict) -> None:
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            self.bus.publish_metrics({k: v for k, v in stats.items() if not isinstance(v, list)})
        if now - self.last_log >= self.log_every_s:
            self.last_log = now
            log.info("actor %s: %d unrolls, %d env steps (%.0f/s), policy version %d", self.bus.ident, stats["unrolls"],
                     stats["env_steps"], stats["env_steps_per_s"], stats["policy_version"])


def weights_validator(envs, policy_keys: tuple[str, ...] = POLICY_KEYS) -> Callable[[dict], None]:
    """``validate(msg)`` for :class:`~services.bus.session.ZenohWeightsSource`: the weights must describe a
    D2RL Gaussian policy for this env's policy input and actuators (:func:`services.actors.weights_check.check_weights`)."""
    from lsp_core.models.d2rl import policy_from_arch
    from services.actors.weights_check import check_weights

    expect = {"net": "gaussian_d2rl", "in_dim": int(flatten_obs(envs.reset(), policy_keys).shape[1]),
              "act_dim": len(envs.actuator_names)}
    return lambda msg: check_weights(msg, expect, policy_from_arch)


def serve(cfg: ActorConfig, bus_cfg, env_factory: Callable[[], object], policy_name: str = "lowlevel") -> int:
    """``lsp actor``: join the bus, fetch the learner's weights, unroll until stopped."""
    from services.bus.session import Bus, StopOnSignal, ZenohTrajectorySink, ZenohWeightsSource

    with StopOnSignal() as stop, Bus(bus_cfg, "actor", str(cfg.actor_id), stop) as bus:
        envs = env_factory()
        source = ZenohWeightsSource(bus, policy_name, weights_validator(envs, cfg.policy_keys))
        sink = ZenohTrajectorySink(bus, cfg.actor_id)
        while not stop.is_set() and source.latest() is None:
            if not source.fetch(timeout_s=2.0):
                log.info("actor %d: waiting for weights on weights/%s", cfg.actor_id, policy_name)
                stop.wait(0.5)
        if stop.is_set():
            return 0
        log.info("actor %d: starting at policy version %d", cfg.actor_id, source.latest()["version"])
        sent = run_actor(cfg, envs, source, sink, stop, report=_ThrottledReport(bus))
        log.info("actor %d: stopped after %d unrolls (%d bytes)", cfg.actor_id, sent, sink.bytes_sent)
    return 0
