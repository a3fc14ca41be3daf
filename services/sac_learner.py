"""High-level SAC as a learner plug-in (``lsp learner --algo sac``; paper Section 3, App. C.4).

Actors (:mod:`services.highlevel_actor`) run a transfer task with the frozen low level and publish
``transitions`` messages on ``traj/<actor>``; :class:`ReplayFeeder` puts them into a uniform replay
and hands the learner one minibatch per gradient step on the App. C.4 schedule: no updates during
the first ``warmup_samples`` samples (actors act with uniform random latents while they hold
version 0), then ``grad_steps`` gradient steps per ``samples_per_update`` samples received.
SAC is off-policy, so there is no staleness bound; the version lag of ingested data is recorded.
"""
from __future__ import annotations

import collections
import dataclasses
import logging

import numpy as np

log = logging.getLogger("lsp.learner")

SAC_PRESETS = ("paper", "tiny")


def sac_config(preset: str, overrides: dict):
    """SACConfig of ``preset`` (paper: App. C.4 values; tiny: the transfer harness's CPU preset) with overrides."""
    from lsp_core.highlevel.harness import preset as harness_preset
    from lsp_core.rl.sac import SACConfig

    if preset not in SAC_PRESETS:
        raise ValueError(f"unknown SAC preset {preset!r}; choose from {list(SAC_PRESETS)}")
    base = SACConfig() if preset == "paper" else harness_preset("tiny").sac
    names = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown SAC config fields {unknown}; known: {sorted(names)}")
    return dataclasses.replace(base, **overrides)


class ReplayFeeder:
    """Transitions messages -> replay buffer -> one SAC minibatch per allowed gradient step (App. C.4)."""

    message_kind = "transitions"

    def __init__(self, cfg, obs_dim: int, act_dim: int, seed: int = 0) -> None:
        from lsp_core.rl.replay import ReplayBuffer

        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.replay = ReplayBuffer(cfg.replay_size, {"obs": (obs_dim,), "action": (act_dim,), "reward": (),
                                                     "next_obs": (obs_dim,), "done": ()})
        self.rng = np.random.default_rng(seed)
        self.counts = collections.Counter()
        self.lags: list[int] = []
        self.latest_version = 0
        self.given = 0                   # minibatches handed out (gradient steps since this process started)

    def add(self, msg: dict) -> None:
        dims = (msg["obs"].shape[1], msg["actions"].shape[1] if msg["actions"].ndim == 2 else None)
        if dims != (self.obs_dim, self.act_dim):
            self.counts["dropped_shape"] += 1
            log.warning("dropped transitions from actor %s: obs/act dims %s, learner expects %s", msg["actor_id"], dims,
                        (self.obs_dim, self.act_dim))
            return
        self.replay.add(obs=msg["obs"], action=msg["actions"], reward=msg["rewards"], next_obs=msg["next_obs"],
                        done=msg["terminated"].astype(np.float32))
        self.counts[f"from_actor_{msg['actor_id']}"] += len(msg["obs"])
        self.lags.append(self.latest_version - msg["policy_version"])

    def allowed_steps(self) -> int:
        """Gradient steps the samples so far allow: grad_steps per samples_per_update after warm-up."""
        after = self.replay.num_added - self.cfg.warmup_samples
        return 0 if after < 0 else (after // self.cfg.samples_per_update) * self.cfg.grad_steps

    def next_batch(self, version: int):
        self.latest_version = version
        if self.given >= self.allowed_steps() or len(self.replay) < self.cfg.batch_size:
            return None
        self.given += 1
        return self.replay.sample(self.cfg.batch_size, self.rng)


def make_sac(spec, preset: str, overrides: dict, max_version_lag: int, seed: int = 0, device: str = "cpu"):
    """(SACLearner, ReplayFeeder) for ``spec``: obs_policy_dim is the task observation, act_dim the latent size."""
    from lsp_core.rl.sac import SACLearner

    if device != "cpu":
        raise ValueError(f"the SAC learner runs on cpu only, got device {device!r}")
    cfg = sac_config(preset, overrides)
    return SACLearner(cfg, spec.obs_policy_dim, spec.act_dim, seed), ReplayFeeder(cfg, spec.obs_policy_dim, spec.act_dim,
                                                                                   seed)
