"""Humanoid environments on raw MuJoCo: mocap tracking and the transfer tasks (paper Sec. 2.3, 4, App. B).

``BatchEnv(task, n, seed, **task_kwargs)`` steps n instances at once (see its docstring);
importing this package registers the Gymnasium ids ``lsp/Tracking-v0``, ``lsp/GoToTargets-v0``,
``lsp/Gaps-v0``, ``lsp/Butterflies-v0``, ``lsp/Stairs-v0`` and ``lsp/GoToSphere-v0``.
Observation layouts: docs/envs.md.
"""
from lsp_core.body import humanoid  # noqa: F401,I001  (first: picks MUJOCO_GL before mujoco is imported)
from lsp_core.envs.batch import NUM_ACTIONS, BatchEnv, make_task
from lsp_core.envs.config import (CONFIGS, ButterfliesConfig, GapsConfig, GoToSphereConfig, GoToTargetsConfig, StairsConfig,
                                  TaskConfig, TrackingConfig, make_config)
from lsp_core.envs.gym_env import GYM_IDS, HumanoidTaskEnv, register
from lsp_core.envs.robot import PROPRIO_LAYOUT, PROPRIO_SIZE
from lsp_core.envs.tracking import MissingLatentsForTracking

register()

__all__ = [
    "BatchEnv", "make_task", "NUM_ACTIONS", "CONFIGS", "TaskConfig", "TrackingConfig", "GoToTargetsConfig", "GapsConfig",
    "ButterfliesConfig", "StairsConfig", "GoToSphereConfig", "make_config", "GYM_IDS", "HumanoidTaskEnv", "register",
    "PROPRIO_LAYOUT", "PROPRIO_SIZE", "MissingLatentsForTracking",
]
