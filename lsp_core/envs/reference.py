"""Reference features of a mocap clip on the simulated walker (paper Sec. 2.3, App. A).

For each frame of a clip's qpos (33.3 Hz, ``lsp_core.mocap.ClipStore``) MuJoCo's own forward
kinematics give the features the CoMic reward compares (body positions and quaternions, centre
of mass, egocentric appendages), computed once per clip and cached. Velocities are finite
differences (Merel et al. 2019, paper App. A) after unwrapping hinge angles: ``qvel[t]`` is the
central difference of qpos[t-1] and qpos[t+1] (one-sided at the ends), through
``mujoco.mj_differentiatePos`` so that the root's angular velocity is in MuJoCo's free-joint
convention (local frame).

Joint range choice (mocap README pitfalls): reference hinge angles are clipped to the V2020
joint ranges (``lsp_core.mocap.amc.clip_to_joint_range``) before anything is derived, so the
initial state equals the reference and a perfect match is physically reachable; the reward
compares against these clipped references.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from lsp_core.envs import robot


@dataclasses.dataclass(frozen=True)
class ClipReference:
    """Per-frame reference features of one clip. T frames."""

    clip_id: str
    qpos: np.ndarray  # [T,63]
    qvel: np.ndarray  # [T,62]
    body_positions: np.ndarray  # [T,31,3] world
    body_quaternions: np.ndarray  # [T,31,4]
    center_of_mass: np.ndarray  # [T,3] subtree COM of the root body
    appendages: np.ndarray  # [T,5,3] egocentric (root frame)
    activation: np.ndarray  # [T,56] actuator activations whose targets are the pose
    mu: np.ndarray | None = None  # [T,32] latent means (lsp encode)

    @property
    def frames(self) -> int:
        return len(self.qpos)

    @property
    def joints(self) -> np.ndarray:
        return self.qpos[:, 7:]

    @property
    def joints_velocity(self) -> np.ndarray:
        return self.qvel[:, 6:]


def finite_difference_qvel(model: mujoco.MjModel, qpos: np.ndarray, dt_s: float) -> np.ndarray:
    """Central-difference velocities of a qpos sequence. [T,nq] -> [T,nv] (T >= 2)."""
    T = len(qpos)
    prev = np.concatenate([[0], np.arange(T - 1)])
    nxt = np.concatenate([np.arange(1, T), [T - 1]])
    qvel = np.zeros((T, model.nv))
    for t in range(T):
        span = (nxt[t] - prev[t]) * dt_s
        mujoco.mj_differentiatePos(model, qvel[t], span, qpos[prev[t]], qpos[nxt[t]])
    return qvel


def prepare_qpos(qpos: np.ndarray) -> np.ndarray:
    """Normalise root quaternions, unwrap hinges, clip hinges to the V2020 ranges. [T,63]."""
    from lsp_core.mocap.amc import clip_to_joint_range

    qpos = np.array(qpos, dtype=np.float64, copy=True)
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    qpos[:, 7:] = np.unwrap(qpos[:, 7:], axis=0)
    return clip_to_joint_range(qpos)


def build_reference(model: mujoco.MjModel, idx: robot.RobotIndex, clip_id: str, qpos: np.ndarray,
                    dt_s: float, mu: np.ndarray | None = None) -> ClipReference:
    """Features of every frame via mj_kinematics + mj_comPos on a scratch mjData."""
    qpos = prepare_qpos(qpos)
    if len(qpos) < 2:
        raise ValueError(f"clip {clip_id!r}: needs at least 2 frames, has {len(qpos)}")
    if mu is not None and len(mu) != len(qpos):
        raise ValueError(f"clip {clip_id!r}: latents have {len(mu)} frames, qpos {len(qpos)}")
    data = mujoco.MjData(model)
    T = len(qpos)
    xpos = np.zeros((T, model.nbody, 3))
    xmat = np.zeros((T, model.nbody, 9))
    xquat = np.zeros((T, model.nbody, 4))
    com = np.zeros((T, 3))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        xpos[t], xmat[t], xquat[t] = data.xpos, data.xmat, data.xquat
        com[t] = data.subtree_com[idx.root]
    appendages = robot.appendages_egocentric(xpos, xmat[:, idx.root].reshape(T, 3, 3), idx)
    return ClipReference(
        clip_id=clip_id, qpos=qpos, qvel=finite_difference_qvel(model, qpos, dt_s),
        body_positions=xpos[:, idx.tracking_bodies], body_quaternions=xquat[:, idx.tracking_bodies],
        center_of_mass=com, appendages=appendages, activation=idx.pose_to_activation(qpos),
        mu=None if mu is None else np.asarray(mu, np.float32))
