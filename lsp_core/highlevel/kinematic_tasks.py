"""Transfer tasks on the kinematic low level (App. B task rules; docs/CONTRACTS.md).

The rules are those of :mod:`lsp_core.envs.tasks` (same configs): GoToTargets (goals uniform in an
``area_m`` square, reward 1 within ``reach_m``, the next goal at once; the agent sees the current and
next goal relative to the torso, in the heading frame) and GoToSphere (goal on a ``radius_m`` circle,
reward -distance, success within ``reach_m`` ends the episode). The character is a
:class:`~lsp_core.highlevel.kinematic_lowlevel.KinematicLowLevel`, so a step costs one batched VAE decode.

High-level observation per env: task observation, the character's heading-frame velocity (2) and the
decoder's latent window (W x D, oldest first; W = ``KinematicLowLevel.window``, 9 for the App. C.1 decoder),
as one float32 vector of ``obs_dim`` = task + 2 + W D values. The window is the character's state: the
decoder reads all W latents, so the motion the next latent produces depends on every one of them, and a
policy or critic that saw only the newest could not tell two states apart that move differently (docs/envs.md,
"Transfer tasks on the kinematic stand-in"). ``reset(seeds)`` starts every env from its own seed (the
evaluation protocol's fixed per-instance seeds); episodes that end restart from the env's generator.
"""
from __future__ import annotations

import abc

import numpy as np

from lsp_core.envs import config as task_config
from lsp_core.highlevel.kinematic_lowlevel import KinematicLowLevel


def to_heading_frame(vec_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World X/Y vectors [n,...,2] into the heading frame (x forward, y left) of yaw [n]."""
    c, s = np.cos(yaw), np.sin(yaw)
    shape = (-1,) + (1,) * (vec_xy.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    return np.stack([c * vec_xy[..., 0] + s * vec_xy[..., 1], -s * vec_xy[..., 0] + c * vec_xy[..., 1]], axis=-1)


class KinematicTask(abc.ABC):
    """Batched episodes of a task on the kinematic character; subclasses set goals and rewards."""

    task_obs_dim = 0

    def __init__(self, low: KinematicLowLevel, cfg: task_config.TaskConfig) -> None:
        self.low, self.cfg, self.n = low, cfg, low.n
        self.latent_dim = low.latent_dim
        self.obs_dim = self.task_obs_dim + 2 + low.window * self.latent_dim
        self.steps = np.zeros(self.n, int)
        self.rngs = [np.random.default_rng(i) for i in range(self.n)]
        self.goals = np.zeros((self.n, 2, 2))

    def reset(self, seeds) -> np.ndarray:
        seeds = list(seeds)
        if len(seeds) != self.n:
            raise ValueError(f"reset needs {self.n} seeds, got {len(seeds)}")
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]
        for i in range(self.n):
            self._reset_one(i)
        return self.observe()

    def _reset_one(self, i: int) -> None:
        self.low.reset(i)
        self.steps[i] = 0
        self._new_goals(i)

    @abc.abstractmethod
    def _new_goals(self, i: int) -> None:
        """Draw new goals for env ``i``."""

    @abc.abstractmethod
    def _task_obs(self) -> np.ndarray:
        """Task observation [n, D]."""

    @abc.abstractmethod
    def _evaluate(self) -> tuple[np.ndarray, np.ndarray, dict]:
        """-> reward [n], terminated [n] bool, info."""

    @property
    def xy(self) -> np.ndarray:
        """Root X/Y [n, 2] of the characters (the same view as PhysicsTask.xy)."""
        return self.low.xy

    @property
    def yaw(self) -> np.ndarray:
        """Heading [n] of the characters (rad from +X)."""
        return self.low.yaw

    def observe(self) -> np.ndarray:
        """[n, obs_dim]: task observation, heading-frame velocity, the decoder's window [W, D] flattened."""
        window = self.low.history.reshape(self.n, -1).numpy()
        return np.concatenate([self._task_obs(), self.low.velocity, window], axis=1).astype(np.float32)

    def step(self, z: np.ndarray):
        """-> (obs [n,O] after auto-reset, reward [n], terminated [n], truncated [n], info {key: [n]}).

        ``info["final_obs"]`` holds the observation at the episode end for envs that ended this step.
        """
        self.low.step(z)
        self.steps += 1
        reward, terminated, info = self._evaluate()
        truncated = (self.steps >= self.cfg.max_steps) & ~terminated
        obs = self.observe()
        ended = np.flatnonzero(terminated | truncated)
        info["final_obs"] = obs.copy()
        for i in ended:
            self._reset_one(i)
        if len(ended):
            obs = self.observe()
        return obs, reward, terminated, truncated, info


class KinematicGoToTargets(KinematicTask):
    """App. B GoToTargets on the kinematic character: +1 per goal reached, a new goal at once."""

    task_obs_dim = 4

    def _sample(self, i: int) -> np.ndarray:
        half = self.cfg.area_m / 2
        return self.rngs[i].uniform(-half, half, size=2)

    def _new_goals(self, i: int) -> None:
        self.goals[i] = [self._sample(i), self._sample(i)]

    def _task_obs(self) -> np.ndarray:
        rel = self.goals - self.low.xy[:, None, :]
        return to_heading_frame(rel, self.low.yaw).reshape(self.n, 4)

    def _evaluate(self):
        reached = np.linalg.norm(self.low.xy - self.goals[:, 0], axis=1) < self.cfg.reach_m
        for i in np.flatnonzero(reached):
            self.goals[i] = [self.goals[i, 1], self._sample(i)]
        return reached.astype(np.float64), np.zeros(self.n, bool), {"target_reached": reached.astype(np.float64)}


class KinematicGoToSphere(KinematicTask):
    """App. "Planning" GoToSphere: reward -distance (m); within reach_m ends the episode (success)."""

    task_obs_dim = 2

    def _new_goals(self, i: int) -> None:
        angle = self.rngs[i].uniform(-np.pi, np.pi)
        goal = self.cfg.radius_m * np.array([np.cos(angle), np.sin(angle)])
        self.goals[i] = [goal, goal]

    def _task_obs(self) -> np.ndarray:
        return to_heading_frame(self.goals[:, 0] - self.low.xy, self.low.yaw)

    def _evaluate(self):
        dist = np.linalg.norm(self.low.xy - self.goals[:, 0], axis=1)
        success = dist < self.cfg.reach_m
        return -dist, success, {"success": success.astype(np.float64), "distance_m": dist}


KINEMATIC_TASKS = {"gototargets": KinematicGoToTargets, "gotosphere": KinematicGoToSphere}


def make_kinematic_task(name: str, vae, num_envs: int, **cfg_overrides) -> KinematicTask:
    """A kinematic task by name with the task config's (paper) defaults, overridable per field."""
    key = name.lower()
    if key not in KINEMATIC_TASKS:
        raise ValueError(f"no kinematic version of task {name!r}; choose one of {sorted(KINEMATIC_TASKS)}")
    cfg = task_config.make_config(key, **cfg_overrides)
    return KINEMATIC_TASKS[key](KinematicLowLevel(vae, num_envs), cfg)
