"""The learner service (``lsp learner --algo vmpo``; DESIGN.md "Learner").

It wraps an algorithm object the way a worker wraps a learner: the algorithm is a plug-in with
``step(batch) -> metrics``, ``state_dict()``, ``load_state_dict()``, ``version`` and
``policy_weights() -> (arch, params)``, created by a factory in :data:`ALGORITHMS` together
with a feeder (``add(unroll)``, ``next_batch(version)``) that turns bus messages into batches.
V-MPO registers here; SAC can register with :func:`register_algorithm`.

The service drains ``traj/*`` (validated by :class:`services.bus.session.TrajectoryInbox`), enforces bounded
staleness, trains, publishes weights every ``publish_every`` updates on ``weights/<policy>``
(also a queryable for late joiners), writes atomic checkpoints and resumes from the newest
loadable one, and keeps learning while actors die or join.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

log = logging.getLogger("lsp.learner")


class Algorithm(Protocol):
    version: int

    def step(self, batch) -> dict: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...
    def policy_weights(self) -> tuple[dict, dict]: ...


@dataclass(frozen=True)
class ObsSpec:
    """Sizes the networks need: policy/value input dims, action dims, reward term names."""
    obs_policy_dim: int
    obs_value_dim: int
    act_dim: int
    reward_names: tuple[str, ...]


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

VMPO_PRESETS: dict[str, dict] = {
    "paper": {},
    "small": {"hidden": 256, "layers": 4, "batch_trajectories": 32, "lr": 3e-4, "dual_lr": 1e-3,
              "target_update_interval": 20},
    "tiny": {"hidden": 64, "layers": 4, "batch_trajectories": 16, "lr": 1e-3, "dual_lr": 1e-2,
             "target_update_interval": 10, "eps_alpha_sigma": 1e-3},
}


def make_vmpo(spec: ObsSpec, preset: str, overrides: dict, max_version_lag: int, seed: int = 0, device: str = "cpu"):
    """(V-MPO learner, TrajectoryBatcher) for ``spec`` with the preset's config values."""
    import torch

    from lsp_core.models.d2rl import GaussianPolicy, MultiHeadValue
    from lsp_core.lowlevel.vmpo import VMPOConfig, VMPOLearner

    if preset not in VMPO_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(VMPO_PRESETS)}")
    cfg = VMPOConfig.from_dict({**VMPO_PRESETS[preset], **overrides})
    torch.manual_seed(seed)
    policy = GaussianPolicy(spec.obs_policy_dim, spec.act_dim, cfg.hidden, cfg.layers)
    critic = MultiHeadValue(spec.obs_value_dim, len(spec.reward_names), cfg.hidden, cfg.layers)
    return VMPOLearner(cfg, policy, critic, device), TrajectoryBatcher(spec, cfg.batch_trajectories, max_version_lag)


def _make_sac(*args, **kwargs):
    from services.learner.sac import make_sac  # torch-heavy; imported when --algo sac is used

    return make_sac(*args, **kwargs)


ALGORITHMS: dict[str, Callable] = {"vmpo": make_vmpo, "sac": _make_sac}


def register_algorithm(name: str, factory: Callable) -> None:
    """Add ``factory(spec, preset, overrides, max_version_lag, seed, device) -> (algorithm, feeder)`` as ``--algo name``."""
    ALGORITHMS[name] = factory


@dataclass
class LearnerConfig:
    algo: str = "vmpo"
    preset: str = "paper"
    policy: str = "lowlevel"              # weights/<policy>
    publish_every: int = 1                # K: broadcast weights every K updates
    max_version_lag: int = 100            # bounded staleness, in updates (one target-policy period, App. C.3)
    train: bool = True                    # False: ingest and validate only (lsp bench pool)
    checkpoint_every_s: float = 60.0
    keep_checkpoints: int = 3
    inbox_capacity: int = 2048
    metrics_every_s: float = 1.0
    max_updates: int | None = None
    seed: int = 0
    device: str = "cpu"                   # torch device of the learner's networks (e.g. cuda)

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"LearnerConfig.algo {self.algo!r} is not registered; choose from {sorted(ALGORITHMS)}")
        if self.algo == "vmpo" and self.preset not in VMPO_PRESETS:
            raise ValueError(f"LearnerConfig.preset {self.preset!r} is not a V-MPO preset; choose from {sorted(VMPO_PRESETS)}")
        for name in ("publish_every", "keep_checkpoints", "inbox_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"LearnerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_version_lag < 0:
            raise ValueError(f"LearnerConfig.max_version_lag must be >= 0, got {self.max_version_lag}")


_CKPT = re.compile(r"^learner_(\d+)\.pt$")
BASELINE_NAME = "learner_000000000.pt"


class Checkpoints:
    """``<dir>/learner_<version>.pt`` written atomically; keeps the newest N; loads the newest loadable one."""

    def __init__(self, directory: Path, keep: int) -> None:
        self.directory, self.keep = Path(directory), keep

    def paths(self) -> list[Path]:
        found = [(int(m.group(1)), p) for p in self.directory.glob("learner_*.pt") if (m := _CKPT.match(p.name))]
        return [p for _, p in sorted(found, reverse=True)]

    def save(self, state: dict, version: int) -> Path:
        from lsp_core.runio import save_torch

        path = self.directory / f"learner_{version:09d}.pt"
        save_torch(path, state)
        for old in [p for p in self.paths() if p.name != BASELINE_NAME][self.keep:]:
            old.unlink(missing_ok=True)          # version 0 stays: the untrained baseline of learning checks
        return path

    def load_latest(self) -> tuple[dict, Path] | None:
        from lsp_core.runio import load_torch

        for path in self.paths():
            try:
                return load_torch(path), path
            except Exception as exc:  # a checkpoint damaged outside our atomic writes: fall back to an older one
                log.warning("checkpoint %s unreadable (%s); trying an older one", path, exc)
        return None


class LearnerCore:
    """The learner's state machine without Zenoh: ``ingest(unrolls)``, ``train_once()``, metrics, checkpoints."""

    def __init__(self, cfg: LearnerConfig, spec: ObsSpec, run_dir: Path, overrides: dict | None = None) -> None:
        self.cfg, self.spec, self.run_dir = cfg, spec, Path(run_dir)
        self.algo, self.feeder = ALGORITHMS[cfg.algo](spec, cfg.preset, overrides or {}, cfg.max_version_lag, cfg.seed,
                                                      cfg.device)
        self.checkpoints = Checkpoints(self.run_dir / "checkpoints", cfg.keep_checkpoints)
        self.counts = collections.Counter()
        self.last_metrics: dict = {}
        self.episode_lengths: collections.deque = collections.deque(maxlen=200)
        self.episode_returns: collections.deque = collections.deque(maxlen=200)
        self.step_rewards: collections.deque = collections.deque(maxlen=200)
        self.resumed_from: Path | None = None

    def resume(self) -> int:
        found = self.checkpoints.load_latest()
        if found is not None:
            state, self.resumed_from = found
            self.algo.load_state_dict(state)
            log.info("resumed %s at version %d from %s", self.cfg.algo, self.algo.version, self.resumed_from)
        return self.algo.version

    def ingest(self, unrolls: list[dict]) -> None:
        for msg in unrolls:
            transitions = msg.get("kind") == "transitions"      # SAC: [N] rows; V-MPO unroll: [T, B] steps
            self.counts["unrolls"] += 1
            self.counts["env_steps"] += len(msg["actions"]) if transitions else int(np.prod(msg["actions"].shape[:2]))
            self.step_rewards.append(float(msg["rewards"].mean() if transitions else msg["rewards"].sum(-1).mean()))
            self.episode_lengths.extend(msg["episode_lengths"])
            self.episode_returns.extend(msg["episode_returns"])
            if self.cfg.train:
                self.feeder.add(msg)

    def train_once(self) -> dict | None:
        if not self.cfg.train:
            return None
        batch = self.feeder.next_batch(self.algo.version)
        if batch is None:
            return None
        self.last_metrics = self.algo.step(batch)
        self.counts["updates"] += 1
        return self.last_metrics

    def save(self) -> Path:
        return self.checkpoints.save(self.algo.state_dict(), self.algo.version)

    def summary(self) -> dict:
        lags = getattr(self.feeder, "lags", [])
        out = {f"learner/{k}": v for k, v in {**self.counts, **getattr(self.feeder, "counts", {})}.items()}
        out["policy_version"] = self.algo.version
        if lags:
            out.update({"lag/min": min(lags), "lag/avg": float(np.mean(lags)), "lag/max": max(lags)})
            lags.clear()
        if self.step_rewards:
            out["rollout/reward_per_step"] = float(np.mean(self.step_rewards))
        if self.episode_lengths:
            out["rollout/episode_length"] = float(np.mean(self.episode_lengths))
        if self.episode_returns:
            out["rollout/episode_return"] = float(np.mean(self.episode_returns))
        out.update({k: v for k, v in self.last_metrics.items() if isinstance(v, (int, float))})
        return out


def config_from_args(args) -> LearnerConfig:
    names = {f.name for f in dataclasses.fields(LearnerConfig)}
    return LearnerConfig(**{k: v for k, v in vars(args).items() if k in names and v is not None})


def _health_line(summary: dict, rates: dict) -> str:
    lag = (f"{summary['lag/min']}/{summary['lag/avg']:.1f}/{summary['lag/max']}" if "lag/min" in summary else "-")
    return (f"learner v={summary['policy_version']} upd/s={rates['updates_per_s']:.2f} "
            f"env_steps/s={rates['env_steps_per_s']:.0f} lag min/avg/max={lag} "
            f"reward/step={summary.get('rollout/reward_per_step', float('nan')):.3f} "
            f"ep_len={summary.get('rollout/episode_length', float('nan')):.1f} "
            f"dropped bad/stale/overflow={summary.get('learner/dropped_bad', 0)}/"
            f"{summary.get('learner/dropped_stale', 0)}/{summary.get('learner/dropped_overflow', 0)}")


class _Rates:
    """Counter deltas per second between calls."""

    def __init__(self) -> None:
        self.t, self.prev = time.monotonic(), {}

    def __call__(self, counts: dict) -> dict:
        now = time.monotonic()
        dt = max(now - self.t, 1e-9)
        out = {f"{k}_per_s": (counts.get(k, 0) - self.prev.get(k, 0)) / dt for k in ("updates", "env_steps", "unrolls")}
        self.t, self.prev = now, dict(counts)
        return out


def serve(cfg: LearnerConfig, bus_cfg, spec: ObsSpec, run_dir: Path, overrides: dict | None = None, ident: str = "0") -> int:
    """Service main (STYLE.md shape C): resume, publish weights, then drain/train/publish/checkpoint until stopped."""
    from lsp_core.runio import MetricsWriter, write_json
    from services.bus.session import Bus, StopOnSignal, TrajectoryInbox, WeightsServer

    run_dir = Path(run_dir)
    core = LearnerCore(cfg, spec, run_dir, overrides)
    if core.resume() == 0 and cfg.train and not core.checkpoints.paths():
        core.save()                   # version 0: the untrained policy, the learning check's baseline
    algo_config = core.algo.state_dict().get("config", {})
    write_json(run_dir / "config.json", {"learner": dataclasses.asdict(cfg), "spec": dataclasses.asdict(spec),
                                         "algo_config": algo_config, "bus": dataclasses.asdict(bus_cfg)})
    writer = MetricsWriter(run_dir / "metrics.jsonl")
    rates = _Rates()
    with StopOnSignal() as stop, Bus(bus_cfg, "learner", ident, stop) as bus:
        inbox = TrajectoryInbox(bus, cfg.inbox_capacity, getattr(core.feeder, "message_kind", "unroll"))
        server = WeightsServer(bus, cfg.policy)
        server.publish(core.algo.version, *core.algo.policy_weights())
        last_metrics = last_ckpt = time.monotonic()
        trained = False
        while not stop.is_set() and (cfg.max_updates is None or core.counts["updates"] < cfg.max_updates):
            core.ingest(inbox.pop_all(timeout_s=0.0 if trained else 0.1))
            trained = core.train_once() is not None
            if (trained and core.algo.version - server.version >= cfg.publish_every) or \
                    (not trained and core.algo.version > server.version):   # idle: actors get the newest weights
                server.publish(core.algo.version, *core.algo.policy_weights())
            now = time.monotonic()
            if now - last_metrics >= cfg.metrics_every_s:
                summary = {**core.summary(), **{f"learner/{k}": v for k, v in inbox.counts.items()}}
                summary.update(rates(core.counts))
                bus.publish_metrics(summary)
                writer.write(summary)
                log.info(_health_line(summary, summary))
                last_metrics = now
            if cfg.train and now - last_ckpt >= cfg.checkpoint_every_s:
                core.save()
                last_ckpt = now
        if cfg.train:
            path = core.save()
            log.info("final checkpoint %s (version %d)", path, core.algo.version)
    writer.close()
    return 0
