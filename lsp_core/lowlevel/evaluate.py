"""How well a low-level controller tracks held-out mocap on the physical humanoid (paper Sec. 2.3, Sec. 4, App. C.3).

Every controller is scored on the same fixed, seeded starts: for each tag (walk, run, jump, turn) of
the held-out clips, ``starts_per_tag`` (clip, frame) pairs drawn uniformly over the frames the
tracking env itself starts from (``Tracking.reset``), state set from the reference. An episode runs
until early termination (termination error > 0.3, CoMic), the clip's end, or ``max_steps``. Per tag
(and ``all``: the pooled episodes of every tag) the report gives

- ``mean_steps`` / ``median_steps``: control steps (0.03 s) before the episode ended;
- ``reward_per_step``: the CoMic reward (max 1.45) summed over all episodes' steps / their steps;
- ``clip_end_fraction``: episodes that reached the clip's last frame without terminating;
- ``ceiling_steps``: the mean number of steps left in the clip from the starts (no controller can
  track longer than its clip lasts, so this is the best ``mean_steps`` possible).

Controllers: zero action; the open-loop reference controller (action = the actuator activations whose
position targets are the reference pose at t + 1, ``Tracking.reference_action``: needs no learning and
ignores the state); the same with joint feedback (:func:`feedback_reference`, also no learning); a pi_lo
policy acting with its mean (deterministic evaluation).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from lsp_core.lowlevel.policy import POLICY_KEYS, flatten_obs

TAGS = ("walk", "run", "jump", "turn")
Controller = Callable[[object, dict], np.ndarray]          # (BatchEnv, obs) -> actions [n, 56]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Fixed evaluation starts (not from the paper: the paper reports reward on its own held-out set, Sec. 4)."""

    split: str = "valid"                      # held-out clips (ClipStore split)
    starts_per_tag: int = 64
    seed: int = 12345
    max_steps: int = 1000                     # App. B episode cap; held-out clips are shorter
    tags: tuple[str, ...] = TAGS
    termination_error_threshold: float = 0.3  # CoMic early termination

    def __post_init__(self) -> None:
        if self.starts_per_tag < 1 or self.max_steps < 1:
            raise ValueError(f"EvalConfig needs starts_per_tag >= 1 and max_steps >= 1, got {self}")
        unknown = sorted(set(self.tags) - set(TAGS))
        if unknown or not self.tags:
            raise ValueError(f"EvalConfig.tags: unknown tag(s) {unknown}; choose from {TAGS}")


def zero_action(env, obs: dict) -> np.ndarray:
    """All actuator activations 0 (the actuators pull towards the middle of each joint's range)."""
    return np.zeros((env.n, len(env.actuator_names)))


def reference_controller(env, obs: dict) -> np.ndarray:
    """Open loop: the activation of the reference pose at t + 1 (what ``start_at`` presets, one frame on)."""
    return env.task.reference_action(offset=1)


def feedback_reference(gain: float = 1.0, offset: int = 2) -> Controller:
    """The reference controller with joint feedback (needs no learning): a = a_ref(t + offset) + gain *
    (a_ref(t + offset) - a(q)), with a(q) the activation whose targets are the walker's current pose; it
    overshoots the target by the joint error to beat the actuators' lag. The cpu preset's warm-start teacher."""
    def act(env, obs: dict) -> np.ndarray:
        target = env.task.reference_action(offset=offset)
        idx = env.idx
        current = idx.pose_to_activation(env.buf.qpos[:, idx.walker_qpos_slice()])
        return target + gain * (target - current)
    return act


def policy_controller(policy, keys: tuple[str, ...] = POLICY_KEYS) -> Controller:
    """pi_lo's mean action for the env's observation (``keys`` in the policy's input order)."""
    import torch

    def act(env, obs: dict) -> np.ndarray:
        with torch.no_grad():
            mean, _ = policy(torch.from_numpy(flatten_obs(obs, keys)))
        return mean.numpy().astype(np.float64)
    return act


def fixed_starts(task, tag: str, count: int, seed: int) -> list[tuple[str, int]]:
    """``count`` (clip id, frame) pairs on ``task``'s clips with ``tag``, uniform over start frames; seeded."""
    clips = [k for k, c in enumerate(task.clip_ids) if task.store.info(c).get("tag") == tag]
    if not clips:
        return []
    weights = task.num_starts[clips].astype(float)
    rng = np.random.default_rng([seed, TAGS.index(tag)])
    picks = rng.choice(len(clips), size=count, p=weights / weights.sum())
    return [(task.clip_ids[clips[p]], int(rng.integers(task.num_starts[clips[p]]))) for p in picks]


def first_frame_starts(task, tag: str) -> list[tuple[str, int]]:
    """(clip id, 0) for every clip of ``task`` with ``tag``: one start per clip at its first frame (the ceiling
    is then the whole clip, frames - 1 steps)."""
    return [(c, 0) for c in task.clip_ids if task.store.info(c).get("tag") == tag]


def rollout(env, controller: Controller, starts: list[tuple[str, int]], max_steps: int, limits=None) -> dict:
    """Each env's first episode from its start, for at most ``max_steps`` steps (and at most ``limits[i]`` for
    env i when given); returns per-episode arrays ``steps``, ``reward``, ``clip_end``."""
    n = env.n
    if len(starts) != n:
        raise ValueError(f"rollout: {len(starts)} starts for {n} envs")
    limits = np.full(n, max_steps) if limits is None else np.minimum(np.asarray(limits, int), max_steps)
    for i, (clip, frame) in enumerate(starts):
        env.start_episode(i, clip, frame)
    obs = env.observe()
    running = np.ones(n, bool)
    steps, total, clip_end = np.zeros(n, int), np.zeros(n), np.zeros(n, bool)
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(np.clip(controller(env, obs), -1.0, 1.0))
        steps += running
        total += np.where(running, reward, 0.0)
        done = running & (terminated | truncated | (steps >= limits))
        clip_end |= done & (info["clip_end"] > 0) & ~terminated & (info["physics_unstable"] == 0)
        running &= ~done
        if not running.any():
            break
    return {"steps": steps, "reward": total, "clip_end": clip_end}


def summarise(episodes: dict, ceiling: np.ndarray) -> dict:
    """The per-tag report of a set of episodes (see the module docstring)."""
    steps = episodes["steps"]
    return {"episodes": int(steps.size), "mean_steps": float(steps.mean()), "median_steps": float(np.median(steps)),
            "reward_per_step": float(episodes["reward"].sum() / max(int(steps.sum()), 1)),
            "clip_end_fraction": float(episodes["clip_end"].mean()), "ceiling_steps": float(ceiling.mean())}


class TrackingEvaluation:
    """The fixed starts of :class:`EvalConfig` on one tracking env; ``run(controller)`` scores a controller.

    ``env_kwargs`` go to the tracking config (e.g. ``use_latents``, ``latent_offset``); ``clip_store`` is
    an open ``ClipStore`` (or None: ``store`` is opened).
    """

    def __init__(self, cfg: EvalConfig, store: str, clip_store=None, first_frames: bool = False, **env_kwargs) -> None:
        from lsp_core.envs import BatchEnv, make_config

        self.cfg = cfg
        probe = BatchEnv(make_config("tracking", store=str(store), split=cfg.split,
                                     termination_error_threshold=cfg.termination_error_threshold, **env_kwargs),
                         1, cfg.seed, clip_store=clip_store)
        task = probe.task
        if first_frames:
            self.starts = {tag: first_frame_starts(task, tag) for tag in cfg.tags}
        else:
            self.starts = {tag: fixed_starts(task, tag, cfg.starts_per_tag, cfg.seed) for tag in cfg.tags}
        self.starts = {tag: s for tag, s in self.starts.items() if s}
        if not self.starts:
            raise ValueError(f"clip store {store}: no {cfg.split!r} clips tagged {list(cfg.tags)}")
        flat = [s for tag in self.starts for s in self.starts[tag]]
        frames = {c: int(task.frames[task.clip_ids.index(c)]) for c in {c for c, _ in flat}}
        self._ceiling = np.array([min(frames[c] - 1 - f, cfg.max_steps) for c, f in flat])
        self.env = BatchEnv(probe.cfg, len(flat), cfg.seed, clip_store=task.store)

    def run(self, controller: Controller) -> dict:
        """{tag: report} for each tag with clips, and ``all`` (pooled)."""
        flat = [s for tag in self.starts for s in self.starts[tag]]
        episodes = rollout(self.env, controller, flat, self.cfg.max_steps)
        out, start = {}, 0
        for tag, starts in self.starts.items():
            rows = slice(start, start + len(starts))
            out[tag] = summarise({k: v[rows] for k, v in episodes.items()}, self._ceiling[rows])
            start += len(starts)
        out["all"] = summarise(episodes, self._ceiling)
        return out


def _checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(version, path) of every ``learner_<version>.pt`` under ``run_dir/checkpoints``, oldest first."""
    found = [(int(p.stem.split("_")[1]), p) for p in (run_dir / "checkpoints").glob("learner_*.pt")
             if p.stem.split("_")[1].isdigit()]
    return sorted(found)


def _policy(path: Path):
    from lsp_core.lowlevel.policy import load_policy, weights_from_checkpoint

    weights = weights_from_checkpoint(path)
    return load_policy(weights).requires_grad_(False), weights["version"]


def ratios(report: dict, baseline: str = "reference_controller", controller: str = "policy") -> dict:
    """{tag: {steps_ratio, reward_per_step_ratio}} of ``controller`` over ``baseline`` (same run, same starts)."""
    out = {}
    for tag, base in report[baseline].items():
        mine = report[controller][tag]
        out[tag] = {"steps_ratio": mine["mean_steps"] / max(base["mean_steps"], 1e-9),
                    "reward_per_step_ratio": mine["reward_per_step"] / max(base["reward_per_step"], 1e-9)}
    return out


def evaluate_run(run_dir: str | Path, store: str | Path, cfg: EvalConfig = EvalConfig(), env_kwargs: dict | None = None,
                 teacher_gain: float = 1.0, teacher_offset: int = 2, first_frames: bool = True) -> dict:
    """The report of ``lsp eval lowlevel``: zero action, the reference controller, its feedback variant (the
    warm start's teacher), the untrained pi_lo (version 0) and the newest pi_lo of ``run_dir`` (plus
    ``warm_start`` when the run kept one) on the same starts. With ``first_frames``, ``first_frame`` holds the
    same controllers started once at the first frame of every held-out clip (:func:`first_frame_starts`)."""
    import torch

    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    found = _checkpoints(run_dir)
    if not found:
        raise FileNotFoundError(f"no low-level checkpoint learner_<version>.pt under {run_dir / 'checkpoints'} "
                                f"(train one with `lsp train lowlevel --run-dir {run_dir}`)")
    if found[0][0] != 0:
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} has no version-0 checkpoint (the untrained baseline)")
    env_kwargs = dict(env_kwargs or {})
    evaluation = TrackingEvaluation(cfg, str(store), **env_kwargs)
    untrained, _ = _policy(found[0][1])
    trained, version = _policy(found[-1][1])
    controllers = {"zero_action": zero_action, "reference_controller": reference_controller,
                   "feedback_reference": feedback_reference(teacher_gain, teacher_offset),
                   "untrained": policy_controller(untrained), "policy": policy_controller(trained)}
    if (run_dir / "warmstart.pt").exists():
        controllers["warm_start"] = policy_controller(_policy(run_dir / "warmstart.pt")[0])
    report = {name: evaluation.run(controller) for name, controller in controllers.items()}
    report["policy_vs_reference"] = ratios(report)
    if first_frames:      # an extra block: one start per held-out clip at its first frame (ceiling: the whole clip)
        first = TrackingEvaluation(cfg, str(store), first_frames=True, **env_kwargs)
        report["first_frame"] = {name: first.run(controller) for name, controller in controllers.items()}
        report["first_frame"]["policy_vs_reference"] = ratios(report["first_frame"])
    report["eval"] = {**dataclasses.asdict(cfg), "policy_version": version, "policy_checkpoint": str(found[-1][1]),
                      "run_dir": str(run_dir), "store": str(store), **env_kwargs}
    return report


def checkpoint_curve(run_dir: str | Path, store: str | Path, cfg: EvalConfig, env_kwargs: dict | None = None) -> list[dict]:
    """Every kept checkpoint of ``run_dir`` on the fixed starts: [{version, minutes, <tag>: report}], oldest first;
    ``minutes`` is the checkpoint's file time after the version-0 checkpoint's (the run's start)."""
    run_dir = Path(run_dir)
    found = _checkpoints(run_dir)
    if not found:
        return []
    evaluation = TrackingEvaluation(cfg, str(store), **(env_kwargs or {}))
    t0 = found[0][1].stat().st_mtime
    rows = []
    for version, path in found:
        minutes = (path.stat().st_mtime - t0) / 60.0
        report = evaluation.run(policy_controller(_policy(path)[0]))
        rows.append({"version": version, "minutes": minutes, "time": path.stat().st_mtime, **report})
    return rows


def plot_curves(report: dict, curve: list[dict], metrics_path: Path, out_png: Path, tag: str = "walk",
                label: str = "host not stated") -> Path:
    """PNG: held-out mean steps and reward per step of each checkpoint against training minutes (``curve``),
    the actors' own episode lengths (``metrics.jsonl``), and the levels of the newest pi_lo (drawn with or without a
    curve) and of the zero-action / reference controllers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lsp_core.runio import read_metrics, save_png

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, key, title in ((axes[0], "mean_steps", "mean steps before termination"),
                           (axes[1], "reward_per_step", "CoMic reward per step (max 1.45)")):
        rows = [r for r in curve if tag in r]
        if rows:
            ax.plot([r["minutes"] for r in rows], [r[tag][key] for r in rows], "o-", label=f"pi_lo, held-out {tag}")
        for name, style, color in (("policy", "-", "tab:blue"), ("reference_controller", "--", "gray"),
                                   ("zero_action", ":", "gray")):
            if name in report and tag in report[name]:
                version = report.get("eval", {}).get("policy_version")
                text = f"pi_lo v{version} (newest)" if name == "policy" else name.replace("_", " ")
                ax.axhline(report[name][tag][key], ls=style, color=color, label=text)
        if key == "mean_steps" and tag in report.get("reference_controller", {}):
            ax.axhline(report["reference_controller"][tag]["ceiling_steps"], ls="-.", color="k", lw=0.8,
                       label="clip-length ceiling")
        ax.set(xlabel="training minutes", ylabel=key.replace("_", " "), title=title)
    metrics = [r for r in read_metrics(metrics_path) if "rollout/episode_length" in r and "time" in r]
    if metrics and curve:
        t0 = curve[0]["time"] - 60.0 * curve[0]["minutes"]
        axes[0].plot([(r["time"] - t0) / 60.0 for r in metrics], [r["rollout/episode_length"] for r in metrics],
                     lw=0.6, alpha=0.6, label="actors (train clips, sampling)")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"pi_lo on the physical humanoid, held-out {tag} clips ({label})", fontsize=9)
    fig.tight_layout()
    return save_png(fig, out_png)
