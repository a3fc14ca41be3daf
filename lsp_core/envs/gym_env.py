"""Gymnasium API of the humanoid tasks (paper Sec. 4, App. B; docs/envs.md).

- :class:`HumanoidTaskEnv`: one task as a ``gymnasium.Env`` (``BatchEnv`` with n = 1), ``gym.make("lsp/<Task>-v0")``.
- :class:`lsp_core.envs.gym_vector.HumanoidVectorEnv`: n of them as a ``gymnasium.vector.VectorEnv`` stepped in
  one process, ``gym.make_vec("lsp/<Task>-v0", num_envs=16, vectorization_mode="vector_entry_point")``.

Each id's spec carries ``max_episode_steps`` (the task config's ``max_steps``: 1000 steps = 30 s on the
transfer tasks, App. B). The tracking task reads its clip store from ``store=`` or, like every ``lsp``
command, from ``$LSP_DATA`` (a store, or raw clips imported once into ``runs/data/<name>``).
"""
from __future__ import annotations

import os

import gymnasium as gym
import numpy as np

from lsp_core.envs import config
from lsp_core.envs.batch import NUM_ACTIONS, BatchEnv

GYM_IDS = {
    "lsp/Tracking-v0": "tracking",
    "lsp/GoToTargets-v0": "gototargets",
    "lsp/Gaps-v0": "gaps",
    "lsp/Butterflies-v0": "butterflies",
    "lsp/Stairs-v0": "stairs",
    "lsp/GoToSphere-v0": "gotosphere",
}
DATA_ENV = "LSP_DATA"


def task_kwargs_with_data(task: str, kwargs: dict) -> dict:
    """``kwargs`` plus ``store=`` from ``$LSP_DATA`` for the tracking task when none was given."""
    if task != "tracking" or kwargs.get("store") or not os.environ.get(DATA_ENV):
        return kwargs
    from lsp_core.mocap.importer import store_dir_for

    return {**kwargs, "store": str(store_dir_for(os.environ[DATA_ENV]))}


def observation_space(env: BatchEnv) -> gym.spaces.Dict:
    """One env's observation space: a Dict of unbounded float32 Boxes in ``env.obs_layout`` (docs/envs.md)."""
    return gym.spaces.Dict({k: gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
                            for k, shape in env.obs_layout.items()})


def action_space() -> gym.spaces.Box:
    """One env's actions: 56 actuators in [-1, 1] (sorted by actuator name; docs/envs.md)."""
    return gym.spaces.Box(-1.0, 1.0, shape=(NUM_ACTIONS,), dtype=np.float32)


class HumanoidTaskEnv(gym.Env):
    """One humanoid task as a ``gymnasium.Env``: Dict observation of float32 Boxes, Box(-1, 1, (56,)) actions.

    ``reset(seed=s)`` re-seeds (same seed, same episode); ``step`` returns the episode's last
    observation when it ends (call ``reset`` next, as Gymnasium expects). Task config fields go in
    as keyword arguments, e.g. ``gym.make("lsp/Tracking-v0", store="runs/data/mocap", vae_run="runs/demo/models")``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 33}

    def __init__(self, task: str, render_mode: str | None = None, **task_kwargs) -> None:
        self._env = BatchEnv(task, 1, seed=0, **task_kwargs_with_data(task, task_kwargs))
        self.render_mode = render_mode
        self.observation_space = observation_space(self._env)
        self.action_space = action_space()
        self._renderer = None
        self._action = np.zeros((1, NUM_ACTIONS))
        self._info_keys = None

    @property
    def batch_env(self) -> BatchEnv:
        return self._env

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed_env(0, seed)
        obs = self._env.reset_env(0)
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        action = np.asarray(action)
        if action.shape != (NUM_ACTIONS,):
            raise ValueError(f"{self._env.name}: action must have shape ({NUM_ACTIONS},), got {action.shape}")
        self._action[0] = action                      # one copy into a reused [1, 56] float64 buffer
        obs, reward, terminated, truncated, info = self._env.step(self._action)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            obs = info["final_obs"]
        if self._info_keys is None:
            self._info_keys = [k for k in info if k != "final_obs"]
        out_info = {k: info[k].item() for k in self._info_keys}      # [1] float64 -> Python float
        return {k: v[0] for k, v in obs.items()}, reward.item(), term, trunc, out_info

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
    """Register the ``lsp/...-v0`` ids with their vector entry point and episode limit (idempotent)."""
    for gym_id, task in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point="lsp_core.envs.gym_env:HumanoidTaskEnv",
                         vector_entry_point="lsp_core.envs.gym_vector:HumanoidVectorEnv", kwargs={"task": task},
                         max_episode_steps=config.CONFIGS[task].max_steps)
