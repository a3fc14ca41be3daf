"""Gymnasium single-env wrapper around ``BatchEnv`` (n = 1); registered as ``lsp/<Task>-v0``."""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from lsp_core.envs.batch import NUM_ACTIONS, BatchEnv

GYM_IDS = {
    "lsp/Tracking-v0": "tracking",
    "lsp/GoToTargets-v0": "gototargets",
    "lsp/Gaps-v0": "gaps",
    "lsp/Butterflies-v0": "butterflies",
    "lsp/Stairs-v0": "stairs",
    "lsp/GoToSphere-v0": "gotosphere",
}


class HumanoidTaskEnv(gym.Env):
    """One humanoid task as a ``gymnasium.Env``: Dict observation of float32 Boxes, Box(-1, 1, (56,)) actions.

    ``reset(seed=s)`` re-seeds (same seed, same episode); ``step`` returns the episode's last
    observation when it ends (call ``reset`` next, as Gymnasium expects). Task config fields go in
    as keyword arguments, e.g. ``gym.make("lsp/Tracking-v0", store="runs/x/data")``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 33}

    def __init__(self, task: str, render_mode: str | None = None, **task_kwargs) -> None:
        self._task, self._kwargs = task, task_kwargs
        self._env = BatchEnv(task, 1, seed=0, **task_kwargs)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Dict({
            k: gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32) for k, shape in self._env.obs_layout.items()})
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(NUM_ACTIONS,), dtype=np.float32)
        self._renderer = None

    @property
    def batch_env(self) -> BatchEnv:
        return self._env

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env = BatchEnv(self._task, 1, seed=seed, clip_store=getattr(self._env.task, "store", None), **self._kwargs)
        obs = self._env.reset_env(0)
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        obs, reward, terminated, truncated, info = self._env.step(np.asarray(action, np.float64)[None])
        if terminated[0] or truncated[0]:
            obs = info["final_obs"]
        out_info = {k: float(v[0]) for k, v in info.items() if k != "final_obs"}
        return {k: v[0] for k, v in obs.items()}, float(reward[0]), bool(terminated[0]), bool(truncated[0]), out_info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from lsp_core.envs.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self._env)
        return self._renderer.frame(0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def register() -> None:
    """Register the ``lsp/...-v0`` ids (idempotent)."""
    for gym_id, task in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point="lsp_core.envs.gym_env:HumanoidTaskEnv", kwargs={"task": task})
