"""``BatchEnv`` as a ``gymnasium.vector.VectorEnv`` (paper Sec. 4, App. B; docs/envs.md).

``gym.make_vec("lsp/GoToTargets-v0", num_envs=16, vectorization_mode="vector_entry_point")`` steps 16
humanoids in this process (no sub-processes, no per-env Python wrappers). It behaves like Gymnasium's
``SyncVectorEnv`` over the single env with ``autoreset_mode=SAME_STEP``, which the tests check step by
step:

- ``single_observation_space`` / ``single_action_space`` are one env's spaces; ``observation_space`` /
  ``action_space`` are them batched (``gymnasium.vector.utils.batch_space``).
- ``reset(seed=s)`` seeds env i with ``s + i`` (a list seeds each env), as if each were a single env reset
  with that seed.
- A finished env is reset inside the same ``step``: the returned obs row is the new episode's first;
  ``info["final_obs"]`` (object array of per-env obs dicts, None elsewhere) and ``info["final_info"]`` hold
  the finished episode's last obs and info, with the masks ``info["_final_obs"]``, ``info["_final_info"]``;
  the other info keys are masked (``info["_<key>"]``) to the envs that did not finish.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from lsp_core.envs.batch import BatchEnv
from lsp_core.envs.gym_env import action_space, observation_space, task_kwargs_with_data


class HumanoidVectorEnv(gym.vector.VectorEnv):
    """n instances of one humanoid task in one process; see the module docstring for the API."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 33}

    def __init__(self, task: str, num_envs: int = 1, max_episode_steps: int | None = None, render_mode: str | None = None,
                 **task_kwargs) -> None:
        if max_episode_steps is not None:
            task_kwargs["max_steps"] = int(max_episode_steps)
        self._env = BatchEnv(task, num_envs, seed=0, **task_kwargs_with_data(task, task_kwargs))
        self.num_envs = self._env.n
        self.render_mode = render_mode
        self.single_observation_space = observation_space(self._env)
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._renderer = None

    @property
    def batch_env(self) -> BatchEnv:
        return self._env

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"reset(seed=[...]) needs {self.num_envs} seeds, got {len(seed)}")
            seeds = list(seed)
        else:
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        super().reset(seed=seeds[0])
        for i, s in enumerate(seeds):
            if s is not None:
                self._env.seed_env(i, s)
        return self._env.reset(), {}

    def step(self, actions):
        obs, reward, terminated, truncated, info = self._env.step(actions)
        final_obs = info.pop("final_obs", None)
        done = terminated | truncated
        if not done.any():
            infos = {**info, **{f"_{k}": np.ones(self.num_envs, bool) for k in info}}
            return obs, reward, terminated, truncated, infos
        running = ~done
        infos: dict = {}
        if running.any():                          # step info of envs that go on (as SyncVectorEnv masks it)
            for key, value in info.items():
                infos[key], infos[f"_{key}"] = np.where(running, value, 0.0), running.copy()
        rows = np.flatnonzero(done)
        infos["final_obs"] = np.full(self.num_envs, None, dtype=object)
        for i in rows:
            infos["final_obs"][i] = {k: v[i] for k, v in final_obs.items()}
        infos["_final_obs"] = done.copy()
        infos["final_info"] = {}
        for key, value in info.items():
            infos["final_info"][key], infos["final_info"][f"_{key}"] = np.where(done, value, 0.0), done.copy()
        infos["_final_info"] = done.copy()
        return obs, reward, terminated, truncated, infos

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from lsp_core.envs.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self._env)
        return tuple(self._renderer.frame(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
