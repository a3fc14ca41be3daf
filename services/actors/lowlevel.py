"""Actors: step ``envs_per_actor`` humanoids in lockstep with batched policy inference and publish
unrolls of 32 steps (paper App. C.3; DESIGN.md "Actors").

:func:`run_actor` is the loop and knows nothing about processes or Zenoh: it is handed a batched
env, a :class:`WeightsSource` and a :class:`TrajectorySink`. Tests pass in-memory ones;
:func:`main` (``lsp actor``) passes the Zenoh ones from services/bus/session.py.
"""
from __future__ import annotations

import abc
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from lsp_core.lowlevel.policy import POLICY_KEYS, flatten_obs, load_policy

log = logging.getLogger("lsp.actor")
VALUE_EXTRA_KEYS = ("future_root",)                           # the value also sees future root positions
# The CoMic tracking reward's terms as the tracking env reports them in ``info`` (lsp_core.envs.rewards).
REWARD_KEYS = ("appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination")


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


class WeightsSource(abc.ABC):
    """Where an actor gets parameters. ``latest()`` never blocks: the newest weights message
    (``{"version", "arch", "params"}``) or None; the same object until weights that supersede it arrive
    (:func:`services.bus.session.replaces`), so actors apply a message once."""

    @abc.abstractmethod
    def latest(self) -> dict | None: ...


class TrajectorySink(abc.ABC):
    """Where an actor puts unrolls: ``ready()`` (is a consumer alive?) then ``put(unroll)``."""

    def ready(self) -> bool:
        return True

    @abc.abstractmethod
    def put(self, unroll: dict) -> None: ...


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

    def put(self, unroll: dict) -> None:
        self.unrolls.append(unroll)


def reward_terms(reward: np.ndarray, info: dict, keys: tuple[str, ...] = REWARD_KEYS) -> tuple[list[str], np.ndarray]:
    """(names, [n, K] float32): the env's separate reward terms ``info[key]`` (they sum to the reward;
    the value head predicts each, App. C.3) when all ``keys`` are present, else the reward alone."""
    if keys and isinstance(info, dict) and all(k in info for k in keys):
        return list(keys), np.stack([np.asarray(info[k], np.float32) for k in keys], axis=1)
    return ["reward"], np.asarray(reward, np.float32)[:, None]


class EpisodeStats:
    """Running per-env episode return and length; collects finished episodes."""

    def __init__(self, n: int) -> None:
        self.ret, self.len = np.zeros(n), np.zeros(n, np.int64)
        self.lengths: list[int] = []
        self.returns: list[float] = []

    def step(self, reward: np.ndarray, done: np.ndarray) -> None:
        self.ret += reward
        self.len += 1
        ended = np.flatnonzero(done)
        self.lengths += self.len[ended].tolist()
        self.returns += self.ret[ended].tolist()
        self.ret[ended], self.len[ended] = 0.0, 0

    def drain(self) -> tuple[list[int], list[float]]:
        out = self.lengths, self.returns
        self.lengths, self.returns = [], []
        return out


def collect_unroll(cfg: ActorConfig, envs, policy, obs: dict, gen, episodes: EpisodeStats) -> tuple[dict, dict]:
    """Step ``envs`` for ``cfg.unroll_len`` steps with ``policy``; returns (unroll fields, next obs).

    For every truncated step (time limit, clip end) the unroll also carries the true final observation
    (``final_index`` (t, b), ``final_obs_policy``, ``final_obs_value_extra``; the env's ``info["final_obs"]``),
    since the next observation already belongs to the new episode and V-MPO bootstraps from V(final obs)."""
    import torch

    steps = cfg.unroll_len
    obs_p, obs_v, actions, rewards, term, trunc = [], [], [], [], [], []
    final_index, final_p, final_v = [], [], []
    names = None
    for t in range(steps):
        p = flatten_obs(obs, cfg.policy_keys)
        obs_p.append(p)
        obs_v.append(flatten_obs(obs, cfg.value_extra_keys))
        with torch.no_grad():
            mean, std = policy(torch.from_numpy(p))
            action = (mean + std * torch.randn(mean.shape, generator=gen)).numpy()
        obs, reward, terminated, truncated, info = envs.step(np.clip(action, -1.0, 1.0))
        names, terms = reward_terms(reward, info)
        actions.append(action)
        rewards.append(terms)
        term.append(np.asarray(terminated, bool))
        trunc.append(np.asarray(truncated, bool) & ~np.asarray(terminated, bool))
        rows = np.flatnonzero(trunc[-1])
        if rows.size:
            final = info["final_obs"]
            final_index += [(t, int(b)) for b in rows]
            final_p.append(flatten_obs(final, cfg.policy_keys)[rows])
            final_v.append(flatten_obs(final, cfg.value_extra_keys)[rows])
        episodes.step(np.asarray(reward, np.float64), term[-1] | trunc[-1])
    obs_p.append(flatten_obs(obs, cfg.policy_keys))
    obs_v.append(flatten_obs(obs, cfg.value_extra_keys))
    lengths, returns = episodes.drain()
    unroll = dict(obs_policy=np.stack(obs_p), obs_value_extra=np.stack(obs_v), actions=np.stack(actions).astype(np.float32),
                  rewards=np.stack(rewards), terminated=np.stack(term), truncated=np.stack(trunc), reward_names=names,
                  episode_lengths=lengths, episode_returns=returns,
                  final_index=np.array(final_index, np.int32).reshape(-1, 2),
                  final_obs_policy=_rows(final_p, obs_p[0].shape[1]), final_obs_value_extra=_rows(final_v, obs_v[0].shape[1]))
    return unroll, obs


def _rows(parts: list[np.ndarray], dim: int) -> np.ndarray:
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, dim), np.float32)


def run_actor(cfg: ActorConfig, envs, weights: WeightsSource, sink: TrajectorySink, stop: threading.Event,
              report: Callable[[dict], None] | None = None) -> int:
    """Unroll forever (until ``stop`` or ``cfg.max_unrolls``): apply newer weights between unrolls,
    wait while the sink has no consumer, put each unroll with its policy version. Returns unrolls sent."""
    import torch

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(cfg.env_seed)
    obs = envs.reset()
    episodes = EpisodeStats(cfg.envs_per_actor)
    policy, version, sent, env_steps, start, waiting, held = None, -1, 0, 0, time.monotonic(), False, None
    while not stop.is_set() and (cfg.max_unrolls is None or sent < cfg.max_unrolls):
        newest = weights.latest()
        if newest is not None and newest is not held:      # the source keeps only weights that supersede
            policy, version, held = load_policy(newest, reuse=policy), int(newest["version"]), newest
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
        if report is not None:
            elapsed = max(time.monotonic() - start, 1e-9)
            report({"unrolls": sent, "env_steps": env_steps, "env_steps_per_s": env_steps / elapsed,
                    "policy_version": version, "episodes": unroll["episode_lengths"],
                    "episode_returns": unroll["episode_returns"]})
    return sent


def make_envs(task: str, n: int, seed: int, data: str | None, **task_kwargs):
    """The batched humanoid envs of issue 4 (``lsp_core.envs.BatchEnv``) for ``task``; ``data`` is the clip store."""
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


def serve(cfg: ActorConfig, bus_cfg, env_factory: Callable[[], object], policy_name: str = "lowlevel") -> int:
    """``lsp actor`` (STYLE.md shape C): join the bus, fetch the learner's weights, unroll until stopped."""
    from services.bus.session import Bus, StopOnSignal, ZenohTrajectorySink, ZenohWeightsSource

    with StopOnSignal() as stop, Bus(bus_cfg, "actor", str(cfg.actor_id), stop) as bus:
        source = ZenohWeightsSource(bus, policy_name)
        sink = ZenohTrajectorySink(bus, cfg.actor_id)
        envs = env_factory()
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
