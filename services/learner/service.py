"""The learner service (``lsp learner --algo vmpo``; docs/DESIGN.md "Learner").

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
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from lsp_core.interfaces import ObsSpec
from lsp_core.runio import learner_checkpoint_name, learner_checkpoints
from lsp_core.lowlevel.batcher import TrajectoryBatcher
from lsp_core.lowlevel.presets import VMPO_PRESETS, vmpo_overrides

log = logging.getLogger("lsp.learner")
__all__ = ["ObsSpec", "TrajectoryBatcher", "VMPO_PRESETS", "LearnerConfig", "LearnerCore", "serve"]


class Algorithm(Protocol):
    version: int

    def step(self, batch) -> dict: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...
    def policy_weights(self) -> tuple[dict, dict]: ...


def make_vmpo(spec: ObsSpec, preset: str, overrides: dict, max_version_lag: int, seed: int = 0, device: str = "cpu"):
    """(V-MPO learner, TrajectoryBatcher) for ``spec`` with the preset's config values."""
    import torch

    from lsp_core.models.d2rl import GaussianPolicy, MultiHeadValue
    from lsp_core.lowlevel.vmpo import VMPOConfig, VMPOLearner

    cfg = VMPOConfig.from_dict({**vmpo_overrides(preset), **overrides})
    torch.manual_seed(seed)
    policy = GaussianPolicy(spec.obs_policy_dim, spec.act_dim, cfg.hidden, cfg.layers)
    critic = MultiHeadValue(spec.obs_value_dim, len(spec.reward_names), cfg.hidden, cfg.layers)
    return VMPOLearner(cfg, policy, critic, device), TrajectoryBatcher(spec, cfg.batch_trajectories, max_version_lag)


def _make_sac(*args, **kwargs):
    from services.learner.sac import make_sac  # torch-heavy; imported when --algo sac is used

    return make_sac(*args, **kwargs)


ALGORITHMS: dict[str, Callable] = {"vmpo": make_vmpo, "sac": _make_sac}


def algorithm_schedule(algo) -> dict:
    """The schedule state an algorithm broadcasts with its weights (``schedule()``; V-MPO has none)."""
    schedule = getattr(algo, "schedule", None)
    return schedule() if schedule is not None else {}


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
    reuse: int = 1                        # gradient updates per batch (1: the paper's on-policy V-MPO; the cpu
    #                                       preset uses 3 because its actor, not the learner, is the bottleneck)

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"LearnerConfig.algo {self.algo!r} is not registered; choose from {sorted(ALGORITHMS)}")
        if self.algo == "vmpo" and self.preset not in VMPO_PRESETS:
            raise ValueError(f"LearnerConfig.preset {self.preset!r} is not a V-MPO preset; choose from {sorted(VMPO_PRESETS)}")
        for name in ("publish_every", "keep_checkpoints", "inbox_capacity", "reuse"):
            if getattr(self, name) < 1:
                raise ValueError(f"LearnerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_version_lag < 0:
            raise ValueError(f"LearnerConfig.max_version_lag must be >= 0, got {self.max_version_lag}")
        for name in ("checkpoint_every_s", "metrics_every_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"LearnerConfig.{name} must be a finite number > 0, got {value!r}")
        if self.max_updates is not None and self.max_updates < 0:
            raise ValueError(f"LearnerConfig.max_updates must be >= 0, got {self.max_updates}")


BASELINE_NAME = learner_checkpoint_name(0)
SAVE_RETRY_S = 10.0        # after a failed save (full disk, I/O error), the next try comes this soon


class Checkpoints:
    """``<dir>/learner_<version>.pt``, each one file with its SHA-256 inside and one commit point
    (:func:`lsp_core.checkpoint_io.save_checked`); keeps the newest N; loads the newest sound one.

    Loading verifies the digest and that every tensor is finite (:func:`lsp_core.runio.load_checked`); a corrupt
    file is moved aside to ``<name>.corrupt`` with a warning (so it is neither resumed nor counted by the
    rotation) and the next older one is tried. The rotation never deletes the file it just wrote, so the last
    sound checkpoint always stays. :meth:`remove_leftovers` deletes the temp files of writes that a kill cut
    short; the learner, the directory's one writer, calls it when it starts.
    """

    def __init__(self, directory: Path, keep: int) -> None:
        self.directory, self.keep = Path(directory), keep
        self.moved_aside: list[Path] = []

    def paths(self) -> list[Path]:
        return [p for _, p in learner_checkpoints(self.directory)]

    def remove_leftovers(self) -> int:
        from lsp_core.runio import remove_temp_files

        removed = remove_temp_files(self.directory)
        if removed:
            log.info("removed %d temp file(s) of interrupted checkpoint writes in %s", len(removed), self.directory)
        return len(removed)

    def save(self, state: dict, version: int) -> Path:
        """Write ``learner_<version>.pt``; ValueError for non-finite state, OSError (full disk, I/O error) with the
        previous checkpoints untouched."""
        from lsp_core.checkpoint_io import checksum_path, save_checked

        path = self.directory / learner_checkpoint_name(version)
        save_checked(path, state)              # refuses non-finite state (ValueError)
        for old in [p for p in self.paths() if p.name not in (BASELINE_NAME, path.name)][self.keep - 1:]:
            old.unlink(missing_ok=True)          # version 0 stays: the untrained baseline of learning checks
            checksum_path(old).unlink(missing_ok=True)
        return path

    def _move_aside(self, path: Path, why: Exception) -> None:
        from lsp_core.checkpoint_io import checksum_path

        target = path.with_name(f"{path.name}.corrupt")
        log.warning("checkpoint %s is not sound (%s); moved aside to %s, trying an older one", path, why, target.name)
        path.replace(target)
        if checksum_path(path).exists():
            checksum_path(path).replace(checksum_path(target))
        self.moved_aside.append(target)

    def load_latest(self) -> tuple[dict, Path] | None:
        from lsp_core.runio import load_checked

        for path in self.paths():
            try:
                return load_checked(path), path
            except Exception as exc:  # a checkpoint damaged outside our atomic writes: fall back to an older one
                self._move_aside(path, exc)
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
        self.save_failing = False
        self.checkpoint_time: float | None = None      # wall clock of the newest sound checkpoint (for its age)

    def resume(self) -> int:
        self.checkpoints.remove_leftovers()
        found = self.checkpoints.load_latest()
        if found is not None:
            state, self.resumed_from = found
            self.checkpoint_time = self.resumed_from.stat().st_mtime
            self.algo.load_state_dict(state)
            log.info("resumed %s at version %d from %s", self.cfg.algo, self.algo.version, self.resumed_from)
        return self.algo.version

    def ingest(self, unrolls: list[dict]) -> None:
        from lsp_core import wire

        for msg in unrolls:
            try:
                wire.check_bounds(msg)          # the wire bounds again: messages may come from anywhere in-process
            except wire.WireError as exc:
                self.counts["dropped_bounds"] += 1
                log.warning("dropped %s from actor %s: %s", msg.get("kind"), msg.get("actor_id"), exc)
                continue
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
        for _ in range(self.cfg.reuse):
            metrics = self.algo.step(batch)
            if metrics.get("train/skipped_nonfinite"):     # the algorithm refused a batch with non-finite loss/gradients
                self.counts["skipped_nonfinite"] += 1
                return metrics
            self.last_metrics = metrics
            self.counts["updates"] += 1
        return self.last_metrics

    def weights_sound(self) -> bool:
        """Whether the policy's parameters are all finite (checked before every broadcast)."""
        _, params = self.algo.policy_weights()
        return all(np.isfinite(np.asarray(v)).all() for v in params.values())

    def rollback(self) -> bool:
        """Non-finite weights: count, and go back to the newest sound checkpoint (True when one loaded)."""
        self.counts["rollbacks_nonfinite"] += 1
        found = self.checkpoints.load_latest()
        if found is None:
            log.error("policy weights are not finite and no sound checkpoint exists; not publishing them")
            return False
        self.algo.load_state_dict(found[0])
        log.error("policy weights are not finite; rolled back to %s (version %d)", found[1], self.algo.version)
        return True

    def save(self) -> Path | None:
        """Checkpoint the current state; returns None when it was not written: non-finite state is never written
        (rolled back instead), and a full disk or an I/O error is logged once per run of failures with the free
        space and counted (``learner/checkpoint_failures``) while training goes on (:attr:`save_failing`: the
        service retries sooner)."""
        from lsp_core.runio import format_bytes, free_bytes

        try:
            path = self.checkpoints.save(self.algo.state_dict(), self.algo.version)
        except ValueError as exc:
            log.error("%s", exc)
            self.rollback()
            return None
        except OSError as exc:
            self.counts["checkpoint_failures"] += 1
            if not self.save_failing:
                log.error("checkpoint of version %d not written to %s (%s; %s free); training goes on and the save is "
                          "retried", self.algo.version, self.checkpoints.directory, exc,
                          format_bytes(free_bytes(self.checkpoints.directory)))
            self.save_failing = True
            return None
        if self.save_failing:
            log.info("checkpoint %s written after %d failed attempt(s)", path.name, self.counts["checkpoint_failures"])
        self.save_failing = False
        self.checkpoint_time = time.time()
        return path

    def summary(self) -> dict:
        lags = getattr(self.feeder, "lags", [])
        out = {f"learner/{k}": v for k, v in {**self.counts, **getattr(self.feeder, "counts", {})}.items()}
        out["policy_version"] = self.algo.version
        if self.checkpoint_time is not None:
            out["learner/checkpoint_age_s"] = max(0.0, time.time() - self.checkpoint_time)
        if lags:
            out.update({"lag/min": min(lags), "lag/avg": float(np.mean(lags)), "lag/max": max(lags)})
            lags.clear()
        if self.step_rewards:
            out["rollout/reward_per_step"] = float(np.mean(self.step_rewards))
        if self.episode_lengths:
            out["rollout/episode_length"] = float(np.mean(self.episode_lengths))
        if self.episode_returns:
            out["rollout/episode_return"] = float(np.mean(self.episode_returns))
        from lsp_core.hardware import floats

        out.update({k: v for k, v in floats(self.last_metrics).items() if isinstance(v, (int, float))})
        return out


def parse_set_flags(items: list[str]) -> dict:
    """``--set KEY=VALUE`` flags (JSON values) as an algorithm-config override dict; ValueError names a bad one."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: write KEY=VALUE (e.g. lr=0.001)")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--set {item!r}: the value must be JSON (e.g. lr=0.001, name=\"x\")") from None
    return overrides


def check_vmpo_overrides(preset: str, overrides: dict) -> None:
    """ValueError naming an unknown VMPOConfig field or a bad value of preset + ``overrides``."""
    from lsp_core.lowlevel.vmpo import VMPOConfig

    VMPOConfig.from_dict({**VMPO_PRESETS[preset], **overrides})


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
    """Service main: resume, publish weights, then drain/train/publish/checkpoint until stopped."""
    from lsp_core.runio import MetricsWriter, run_identity, write_json
    from services.bus.session import Bus, StopOnSignal, TrajectoryInbox, WeightsServer

    run_dir = Path(run_dir)
    core = LearnerCore(cfg, spec, run_dir, overrides)
    if core.resume() == 0 and cfg.train and not core.checkpoints.paths():
        core.save()                   # version 0: the untrained policy, the learning check's baseline
    algo_config = core.algo.state_dict().get("config", {})
    try:
        write_json(run_dir / "config.json", {"learner": dataclasses.asdict(cfg), "spec": dataclasses.asdict(spec),
                                             "algo_config": algo_config, "bus": dataclasses.asdict(bus_cfg)})
    except OSError as exc:                         # a full disk must not stop a restart; the old config.json stays
        log.error("could not write %s: %s", run_dir / "config.json", exc)
    writer = MetricsWriter(run_dir / "metrics.jsonl")
    rates = _Rates()
    with StopOnSignal() as stop, Bus(bus_cfg, "learner", ident, stop) as bus:
        inbox = TrajectoryInbox(bus, cfg.inbox_capacity, getattr(core.feeder, "message_kind", "unroll"))
        server = WeightsServer(bus, cfg.policy, run_identity(run_dir))    # actors follow this learner across restarts
        server.publish(core.algo.version, *core.algo.policy_weights(), schedule=algorithm_schedule(core.algo))
        last_metrics = last_ckpt = time.monotonic()
        trained = False
        while not stop.is_set() and (cfg.max_updates is None or core.counts["updates"] < cfg.max_updates):
            core.ingest(inbox.pop_all(timeout_s=0.0 if trained else 0.1))
            trained = core.train_once() is not None
            if (trained and core.algo.version - server.version >= cfg.publish_every) or \
                    (not trained and core.algo.version > server.version):   # idle: actors get the newest weights
                if core.weights_sound():                 # never broadcast non-finite weights
                    server.publish(core.algo.version, *core.algo.policy_weights(), schedule=algorithm_schedule(core.algo))
                else:
                    core.rollback()
            now = time.monotonic()
            if now - last_metrics >= cfg.metrics_every_s:
                summary = {**core.summary(), **{f"learner/{k}": v for k, v in inbox.counts.items()},
                           "learner/receive_gap_max_s": inbox.take_receive_gap()}
                summary.update(rates(core.counts))
                bus.publish_metrics(summary)
                writer.write(summary)
                log.info(_health_line(summary, summary))
                last_metrics = now
            every_s = min(cfg.checkpoint_every_s, SAVE_RETRY_S) if core.save_failing else cfg.checkpoint_every_s
            if cfg.train and now - last_ckpt >= every_s:
                core.save()
                last_ckpt = now
        if cfg.train:
            path = core.save()
            if path is not None:
                log.info("final checkpoint %s (version %d)", path, core.algo.version)
    writer.close()
    return 0
