"""A high-level SAC actor on the bus (``lsp highlevel actor``; paper Section 3, App. C.4).

It runs ``envs`` instances of a transfer task on the frozen kinematic low level (the VAE decodes each
latent; nothing of the low level trains), acts with the newest ``weights/<policy>`` it holds, and
publishes every ``batch_steps`` env steps one ``transitions`` message on ``traj/<actor>``. While it
holds version 0 (the learner has not updated yet: SAC warm-up, App. C.4) it acts with uniform random
latents in [-1, 1]^D. Newer weights are applied between batches; their version goes with the data.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from services.actor import EpisodeStats

log = logging.getLogger("lsp.highlevel_actor")
SAC_ARCH = "sac_tanh_gaussian_d2rl"


@dataclass(frozen=True)
class HighLevelActorConfig:
    actor_id: int = 0
    task: str = "gototargets"           # App. B transfer task, kinematic version
    envs: int = 2                        # App. C.4: 5 actors in total; each may step several instances
    batch_steps: int = 16                # env steps per transitions message
    seed: int = 0
    max_batches: int | None = None

    def __post_init__(self) -> None:
        for name in ("envs", "batch_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"HighLevelActorConfig.{name} must be >= 1, got {getattr(self, name)}")


def policy_from_weights(msg: dict, reuse=None):
    """The TanhGaussianPolicy a SAC weights message describes (``reuse`` when its shape matches)."""
    import torch

    from lsp_core.rl.sac import TanhGaussianPolicy

    arch = dict(msg["arch"])
    if arch.get("net") != SAC_ARCH:
        raise ValueError(f"weights arch net {arch.get('net')!r} is not {SAC_ARCH!r} (is the learner running --algo sac?)")
    shape = (arch["obs_dim"], arch["act_dim"], arch["hidden"], arch["layers"])
    policy = reuse if reuse is not None and reuse.shape == shape else TanhGaussianPolicy(*shape)
    policy.shape = shape
    policy.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in msg["params"].items()})
    return policy.eval()


def collect(cfg: HighLevelActorConfig, task, policy, obs, rng, gen, episodes: EpisodeStats) -> tuple[dict, np.ndarray]:
    """``batch_steps`` steps of every env -> the fields of one transitions message, and the next obs."""
    import torch

    rows = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "terminated")}
    for _ in range(cfg.batch_steps):
        if policy is None:
            z = rng.uniform(-1.0, 1.0, (task.n, task.latent_dim)).astype(np.float32)
        else:
            z = policy.act(torch.as_tensor(obs), deterministic=False, generator=gen).numpy()
        nxt, reward, term, trunc, info = task.step(z)
        ended = term | trunc
        final = np.where(ended[:, None], info["final_obs"], nxt)     # bootstrap from the true last state
        for key, value in zip(rows, (obs, z, reward, final, term)):
            rows[key].append(np.asarray(value))
        episodes.step(reward, ended)
        obs = nxt
    out = {k: np.concatenate(v) for k, v in rows.items()}
    out = {k: v.astype(bool) if k == "terminated" else v.astype(np.float32) for k, v in out.items()}
    out["episode_lengths"], out["episode_returns"] = episodes.drain()
    return out, obs


def run_highlevel_actor(cfg: HighLevelActorConfig, task, weights, sink, stop: threading.Event, report=None) -> int:
    """Act and publish until ``stop`` or ``cfg.max_batches``; apply newer weights between batches. Returns batches sent."""
    import torch

    torch.set_num_threads(1)
    rng, gen = np.random.default_rng(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    obs = task.reset([cfg.seed * 100_003 + i for i in range(task.n)])
    episodes = EpisodeStats(task.n)
    policy, version, sent, applied, start = None, -1, 0, 0, time.monotonic()
    while not stop.is_set() and (cfg.max_batches is None or sent < cfg.max_batches):
        newest = weights.latest()
        if newest is not None and newest["version"] > version:
            version = int(newest["version"])
            policy = policy_from_weights(newest, reuse=policy) if version > 0 else None   # version 0: warm-up
            applied += 1
        if version < 0 or not sink.ready():
            stop.wait(0.05)
            continue
        fields, obs = collect(cfg, task, policy, obs, rng, gen, episodes)
        sink.put({**fields, "actor_id": cfg.actor_id, "policy_version": version, "seq": sent})
        sent += 1
        if report is not None:
            steps = sent * cfg.batch_steps * task.n
            report({"batches": sent, "env_steps": steps, "env_steps_per_s": steps / max(time.monotonic() - start, 1e-9),
                    "policy_version": version, "weights_applied": applied})
    return sent


def serve(cfg: HighLevelActorConfig, bus_cfg, vae_run: str, policy_name: str = "highlevel", task_overrides=None) -> int:
    """``lsp highlevel actor`` (STYLE.md shape C): join the bus, load the frozen VAE, act until stopped."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.models.vae import load_vae
    from services.bus import Bus, StopOnSignal, ZenohTrajectorySink, ZenohWeightsSource

    vae = load_vae(vae_run).requires_grad_(False).eval()
    task = make_kinematic_task(cfg.task, vae, cfg.envs, **(task_overrides or {}))
    with StopOnSignal() as stop, Bus(bus_cfg, "actor", str(cfg.actor_id), stop) as bus:
        source = ZenohWeightsSource(bus, policy_name)
        sink = ZenohTrajectorySink(bus, cfg.actor_id, kind="transitions")
        while not stop.is_set() and source.latest() is None:
            if not source.fetch(timeout_s=2.0):
                log.info("actor %d: waiting for weights on weights/%s", cfg.actor_id, policy_name)
                stop.wait(0.5)
        last = [0.0]

        def report(stats: dict) -> None:
            if time.monotonic() - last[0] >= 0.5:
                last[0] = time.monotonic()
                bus.publish_metrics(stats)
        sent = run_highlevel_actor(cfg, task, source, sink, stop, report)
        log.info("actor %d: stopped after %d transition batches (%d bytes)", cfg.actor_id, sent, sink.bytes_sent)
    return 0


def obs_spec(vae_run: str, task: str = "gototargets", task_overrides=None):
    """The learner's ObsSpec for ``task`` on this VAE: policy input = task obs, action = latent."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.models.vae import load_vae
    from services.learner import ObsSpec

    env = make_kinematic_task(task, load_vae(vae_run).requires_grad_(False).eval(), 1, **(task_overrides or {}))
    return ObsSpec(env.obs_dim, env.obs_dim, env.latent_dim, ("task",))
