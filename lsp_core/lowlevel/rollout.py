"""Collecting one V-MPO unroll from a batch of envs (paper App. C.3), with no bus and no processes.

:func:`collect_unroll` steps ``envs`` for ``unroll_len`` steps with the current policy and returns the
fields of an ``unroll`` wire message (:mod:`lsp_core.wire`): ``obs_policy`` / ``obs_value_extra`` [T+1,B,.],
``actions`` [T,B,A], ``rewards`` [T,B,K] (one column per reward term, :func:`reward_terms`), ``terminated``
/ ``truncated`` [T,B]. :class:`EpisodeStats` keeps per-env returns and lengths of finished episodes (the
high-level actor uses it too). The actor process (``services/actors/lowlevel.py``) wraps these.
"""
from __future__ import annotations

import numpy as np

from lsp_core.envs.rewards import REWARD_TERMS
from lsp_core.lowlevel.policy import flatten_obs

VALUE_EXTRA_KEYS = ("future_root",)                           # the value also sees future root positions


def reward_terms(reward: np.ndarray, info: dict, keys: tuple[str, ...] = REWARD_TERMS) -> tuple[list[str], np.ndarray]:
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


def collect_unroll(cfg, envs, policy, obs: dict, gen, episodes: EpisodeStats) -> tuple[dict, dict]:
    """Step ``envs`` for ``cfg.unroll_len`` steps with ``policy``; returns (unroll fields, next obs).

    ``cfg`` has ``unroll_len``, ``policy_keys`` and ``value_extra_keys`` (``services.actors.lowlevel.ActorConfig``).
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


def _rows(parts: list, dim: int) -> np.ndarray:
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, dim), np.float32)
