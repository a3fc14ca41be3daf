"""Transfer tasks on the physics low level: a frozen pi_lo(a | s_proprio, z) steps the MuJoCo humanoid
(paper Sec. 2.3 and 3, App. B, App. C.4).

:class:`PhysicsTask` wraps a :class:`~lsp_core.envs.BatchEnv` transfer task (gototargets, gaps, butterflies,
stairs, gotosphere) with the interface of :class:`~lsp_core.highlevel.kinematic_tasks.KinematicTask`:
``n``, ``latent_dim``, ``obs_dim``, ``reset(seeds) -> obs``, ``step(z) -> (obs, reward, terminated,
truncated, info)`` with ``info["final_obs"]`` and auto-reset, and ``goals`` on the goal tasks.

- **Action.** The high-level action z [n,D] is a tanh-bounded latent (SAC's squashed Gaussian, App. C.4);
  the humanoid executes pi_lo's *mean* action for (proprio, z, ref_offset_xy = 0), the input layout the
  low level was trained on (:data:`lsp_core.lowlevel.policy.POLICY_KEYS`; App. C: the offset is zero on
  transfer tasks). With ``policy=None`` (the "SAC on raw actions" baseline, App. "SAC and Action Repeat")
  z is the 56-d actuator command itself.
- **Observation.** The task's own observation (App. B: e.g. the relative current and next goal) followed
  by the 218-d proprioception (the high-level policy acts on the full state s, Sec. 2.1 / App. C.4; pi_lo
  alone is restricted to proprioceptive s^p). Float32 [n, task_obs_dim + 218].
- **Seeds.** ``reset(seeds)`` gives env i its own generator ``default_rng(seeds[i])`` (App. C.4: fixed
  per-instance seeds); episodes that end restart from that env's generator.
- **Planning state.** The last ``history_frames`` qpos of every env (the current episode's; its first
  frame repeated before the start) for encoding recent states with the VAE (Alg. 1), and the root
  ``xy`` / heading ``yaw`` of the character.
"""
from __future__ import annotations

import numpy as np
import torch

from lsp_core.envs import NUM_ACTIONS, PROPRIO_SIZE, BatchEnv, make_config
from lsp_core.lowlevel.policy import POLICY_KEYS, flatten_obs

PHYSICS_TASKS = ("gototargets", "gaps", "butterflies", "stairs", "gotosphere")
OFFSET_DIM = 2  # ref_offset_xy, zero on transfer tasks


class PhysicsTask:
    """n instances of a physics transfer task driven by latents through a frozen pi_lo (or raw actions)."""

    def __init__(self, env: BatchEnv, policy=None, history_frames: int = 32) -> None:
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        self.env, self.policy, self.n, self.cfg = env, policy, env.n, env.cfg
        self.raw_actions = policy is None
        if policy is None:
            self.latent_dim = NUM_ACTIONS
        else:
            self.latent_dim = int(policy.trunk.in_dim) - PROPRIO_SIZE - OFFSET_DIM
            if self.latent_dim < 1 or int(policy.act_dim) != NUM_ACTIONS:
                raise ValueError(f"pi_lo takes {policy.trunk.in_dim} inputs and gives {policy.act_dim} actions; a transfer "
                                 f"low level takes proprio ({PROPRIO_SIZE}) + latent + offset ({OFFSET_DIM}) and gives "
                                 f"{NUM_ACTIONS} actions")
        self.task_keys = tuple(k for k in env.obs_layout if k not in ("proprio", "ref_offset_xy"))
        self.task_obs_dim = int(sum(np.prod(env.obs_layout[k]) for k in self.task_keys))
        self.obs_dim = self.task_obs_dim + PROPRIO_SIZE
        self.history_frames = history_frames
        self.qpos_history = np.zeros((self.n, history_frames, env.models[0].nq))
        self.last_actions = np.zeros((self.n, NUM_ACTIONS), np.float32)
        self._env_obs = env.observe()

    @property
    def goals(self) -> np.ndarray:
        """[n, 2, 2] current and next goal X/Y (the env's own array) on gototargets / gotosphere."""
        goals = getattr(self.env.task, "goals", None)
        if goals is None:
            raise AttributeError(f"task {self.env.name!r} has no goals")
        return goals

    @property
    def xy(self) -> np.ndarray:
        return self.env.root_pos[:, :2]

    @property
    def yaw(self) -> np.ndarray:
        return self.env.heading

    def observe(self, env_obs: dict | None = None) -> np.ndarray:
        """High-level observation [n, O]: task observation keys, then proprioception."""
        env_obs = self._env_obs if env_obs is None else env_obs
        parts = [np.asarray(env_obs[k], np.float32).reshape(self.n, -1) for k in self.task_keys]
        return np.concatenate(parts + [env_obs["proprio"]], axis=1).astype(np.float32)

    def reset(self, seeds) -> np.ndarray:
        seeds = list(seeds)
        if len(seeds) != self.n:
            raise ValueError(f"reset needs {self.n} seeds, got {len(seeds)}")
        for i, seed in enumerate(seeds):
            self.env.rngs[i] = np.random.default_rng(int(seed))  # the task holds the same list
        self._env_obs = self.env.reset()
        self.qpos_history[:] = self.env.qpos[:, None]
        return self.observe()

    @torch.no_grad()
    def lowlevel_actions(self, z: np.ndarray) -> np.ndarray:
        """pi_lo's mean action [n, 56] in [-1, 1] for latents z [n, D] at the current state (raw: z itself)."""
        if self.raw_actions:
            return np.asarray(z, np.float32)
        inputs = flatten_obs({**self._env_obs, "latent": z}, POLICY_KEYS)
        mean, _ = self.policy(torch.from_numpy(inputs))
        return mean.clamp(-1.0, 1.0).numpy()

    def step(self, z):
        """-> (obs [n,O] after auto-reset, reward [n], terminated [n], truncated [n], info {key: [n]}).

        ``info["final_obs"]`` holds the high-level observation at the episode end for envs that ended.
        """
        z = np.asarray(z, np.float32)
        if z.shape != (self.n, self.latent_dim):
            what = "raw actions" if self.raw_actions else "latents"
            raise ValueError(f"{self.env.name}: {what} must have shape ({self.n}, {self.latent_dim}), got {z.shape}")
        if not np.isfinite(z).all():
            raise ValueError(f"{self.env.name}: high-level actions contain NaN or infinite values")
        self.last_actions = self.lowlevel_actions(np.clip(z, -1.0, 1.0))
        env_obs, reward, terminated, truncated, info = self.env.step(self.last_actions)
        ended = terminated | truncated
        obs = self.observe(env_obs)
        info = dict(info)
        info["final_obs"] = self.observe(info["final_obs"]) if "final_obs" in info else obs.copy()
        qpos = self.env.qpos
        self.qpos_history = np.concatenate([self.qpos_history[:, 1:], qpos[:, None]], axis=1)
        self.qpos_history[ended] = qpos[ended, None]   # a new episode's history starts at its first frame
        self._env_obs = env_obs
        return obs, reward, terminated, truncated, info

    def recent_qpos(self, frames: int) -> np.ndarray:
        """The last ``frames`` qpos of every env [n, frames, 63] (oldest first)."""
        if not 1 <= frames <= self.history_frames:
            raise ValueError(f"recent_qpos: frames must be in [1, {self.history_frames}], got {frames}")
        return self.qpos_history[:, -frames:].copy()


def make_physics_task(name: str, num_envs: int, policy=None, history_frames: int = 32, seed: int = 0,
                      **cfg_overrides) -> PhysicsTask:
    """A physics transfer task by name with the task config's (paper) defaults, overridable per field;
    ``policy`` is the frozen pi_lo (:func:`lsp_core.lowlevel.policy.load_frozen_lowlevel`) or None for raw actions."""
    key = name.lower()
    if key not in PHYSICS_TASKS:
        raise ValueError(f"no physics transfer task {name!r}; choose one of {list(PHYSICS_TASKS)}")
    env = BatchEnv(make_config(key, **cfg_overrides), num_envs, seed)
    return PhysicsTask(env, policy, history_frames)
