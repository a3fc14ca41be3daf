"""The simulated robot: dm_control's CMU humanoid "V2020" (paper App. A).

The MJCF comes from dm_control (``CMUHumanoidPositionControlledV2020``); everything that
steps or differentiates the robot afterwards uses plain ``mujoco`` / torch on the compiled
model. This module is the one place that knows how the walker is built, so the clip store,
the kinematics and the environments agree on joint order and names.

qpos layout of the compiled walker (nq = 63): root position xyz (m), root quaternion wxyz,
then the 56 hinge angles in MuJoCo's joint order (``HINGE_NAMES``).
"""
from __future__ import annotations

import functools
import os
import warnings

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl" if os.environ.get("DISPLAY") is None else "glfw")
warnings.filterwarnings("ignore", message=".*DISPLAY environment variable.*")

WALKER_PREFIX = "walker/"
NUM_HINGES = 56
NQ = 7 + NUM_HINGES  # root pos (3) + root quat (4) + hinges


def make_walker():
    """A fresh dm_control V2020 walker (composer entity; 56 position actuators)."""
    from dm_control.locomotion.walkers import cmu_humanoid

    return cmu_humanoid.CMUHumanoidPositionControlledV2020()


def make_floor_mjcf(walker=None):
    """MJCF root of a flat floor with the walker attached on a free joint.

    Returns (mjcf_model, walker). Environments with other terrain build their own arena
    and call ``walker.create_root_joints(arena.attach(walker))`` the same way.
    """
    from dm_control.locomotion.arenas import floors

    walker = walker or make_walker()
    arena = floors.Floor()
    walker.create_root_joints(arena.attach(walker))
    return arena.mjcf_model, walker


def compile_mjcf(mjcf_model):
    """Compile an MJCF root element to a plain ``mujoco.MjModel`` (assets included)."""
    from dm_control import mjcf

    return mjcf.Physics.from_mjcf_model(mjcf_model).model.ptr


@functools.lru_cache(maxsize=1)
def floor_model():
    """The compiled walker-on-a-floor model, built once per process (cached)."""
    mjcf_model, _ = make_floor_mjcf()
    return compile_mjcf(mjcf_model)


@functools.lru_cache(maxsize=1)
def hinge_names() -> tuple[str, ...]:
    """The 56 hinge joint names (no prefix) in MuJoCo qpos order."""
    model = floor_model()
    names = []
    for j in range(model.njnt):
        if model.jnt_type[j] == 3:  # mjJNT_HINGE
            names.append(model.joint(j).name.removeprefix(WALKER_PREFIX))
    assert len(names) == NUM_HINGES, names
    return tuple(names)


@functools.lru_cache(maxsize=1)
def walker_body_names() -> tuple[str, ...]:
    """Walker body names (no prefix) in model order, from ``root`` on (32 bodies)."""
    model = floor_model()
    names = []
    for b in range(model.nbody):
        name = model.body(b).name
        if name.startswith(WALKER_PREFIX) and name != WALKER_PREFIX:
            names.append(name.removeprefix(WALKER_PREFIX))
    return tuple(names)


def standing_qpos() -> np.ndarray:
    """A neutral upright pose: zero hinges, root at 1.1 m, facing -Y.

    The walker's root frame is Y-up (CMU convention), so upright is a +90 degree rotation
    about world X: quaternion (cos 45, sin 45, 0, 0). The identity quaternion lies it flat.
    """
    qpos = np.zeros(NQ)
    qpos[2] = 1.1
    qpos[3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
    return qpos
