"""The CoMic tracking reward (Hasenclever et al. 2020; paper Sec. 2.3 and App. C), batched.

r = 0.5 * (1 - e / 0.3)
  + 0.5 * (0.1 exp(-10 |d_com|^2) + 1.0 exp(-0.1 |d_qvel|^2) + 0.15 exp(-40 |d_app|^2) + 0.65 exp(-2 sum bq^2))

with e = 0.5 mean|d_body_positions| + 0.5 mean|d_joints| (the termination error) and bq the
bounded per-body quaternion distance. A perfect match scores 0.5 + 0.5 * 1.9 = 1.45. The
returned terms carry the 0.5 factor so that they sum to the reward, as in dm_control's
``comic`` reward (dm_control/locomotion/tasks/reference_pose/rewards.py), against which
``tests/test_envs_tracking.py`` checks them.

Shapes: n batch, B bodies (31), J joints (56), A appendages (5).
"""
from __future__ import annotations

import numpy as np

REWARD_TERMS = ("appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination")
PERFECT_REWARD = 1.45


def bounded_quat_dist(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Angle-like quaternion distance in [0, pi/2]: 0.5 arccos(2 <q1, q2>^2 - 1). [..., 4] -> [...]."""
    source = source / np.linalg.norm(source, axis=-1, keepdims=True)
    target = target / np.linalg.norm(target, axis=-1, keepdims=True)
    dot = np.einsum("...i,...i", source, target)
    return 0.5 * np.arccos(np.clip(2.0 * dot * dot - 1.0, -1.0, 1.0))


def termination_error(body_pos: np.ndarray, ref_body_pos: np.ndarray, joints: np.ndarray,
                      ref_joints: np.ndarray) -> np.ndarray:
    """e = 0.5 mean|d body positions| + 0.5 mean|d joints|. [n,B,3], [n,B,3], [n,J], [n,J] -> [n]."""
    # np.add.reduce(x, axis=1) / count is what ndarray.mean does, without its Python-level wrapper
    d_bodies = np.abs(ref_body_pos - body_pos).reshape(len(body_pos), -1)
    d_joints = np.abs(ref_joints - joints)
    error_bodies = np.add.reduce(d_bodies, axis=1) / d_bodies.shape[1]
    error_joints = np.add.reduce(d_joints, axis=1) / d_joints.shape[1]
    return 0.5 * error_bodies + 0.5 * error_joints


def _squared_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of squared differences over all but the batch axis. [n, ...] -> [n]."""
    d = (a - b).reshape(len(a), -1)
    return np.einsum("ni,ni->n", d, d)


def comic_terms(walker: dict, reference: dict, error: np.ndarray, threshold: float) -> dict[str, np.ndarray]:
    """Per-term CoMic reward (each already scaled by 0.5) for a batch; their sum is the reward.

    walker / reference: ``center_of_mass`` [n,3], ``joints_velocity`` [n,J], ``appendages`` [n,A,3],
    ``body_quaternions`` [n,B,4] (unit quaternions, as MuJoCo's xquat; :func:`bounded_quat_dist`
    normalises general ones); error [n] from :func:`termination_error`.
    """
    dot = np.einsum("nbi,nbi->nb", walker["body_quaternions"], reference["body_quaternions"])
    bq = 0.5 * np.arccos(np.clip(2.0 * dot * dot - 1.0, -1.0, 1.0))
    d_app = _squared_distance(walker["appendages"], reference["appendages"])
    d_com = _squared_distance(walker["center_of_mass"], reference["center_of_mass"])
    d_qvel = _squared_distance(walker["joints_velocity"], reference["joints_velocity"])
    return {
        "appendages": 0.5 * 0.15 * np.exp(-40.0 * d_app),
        "body_quaternions": 0.5 * 0.65 * np.exp(-2.0 * np.einsum("nb,nb->n", bq, bq)),
        "center_of_mass": 0.5 * 0.1 * np.exp(-10.0 * d_com),
        "joints_velocity": 0.5 * 1.0 * np.exp(-0.1 * d_qvel),
        "termination": 0.5 * (1.0 - error / threshold),
    }
