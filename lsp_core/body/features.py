"""Demonstration features for the VAE (paper App. A and App. C.1) and their inverse.

Per frame t the feature vector (F = 177, float) is, in this order:

==========  =====  ==========================================================================
slice       size   content
==========  =====  ==========================================================================
0:2         2      root X/Y velocity (m/s): (xy[t+1] - xy[t]) / dt; the last frame repeats
2:3         1      root Z position (m)
3:9         6      root orientation, 6D: first two columns of the world rotation matrix
9:177       28x6   local rotation of each hinged body (``HINGED_BODY_NAMES`` order) as 6D:
                   first two columns of the composite rotation of that body's hinges
==========  =====  ==========================================================================

The 6D representation is the "forward and up vector" parameterisation the paper cites
(two axes of the rotation; the third follows by a cross product). The inverse rebuilds
rotation matrices by Gram-Schmidt and decomposes each body's rotation into its hinge
angles (the V2020 hinges of one body are z, y, x in that order, or a subset), so
``features_to_qpos(qpos_to_features(q))`` reproduces ``q`` (hinges modulo 2 pi, and up to
the Euler ambiguity for middle angles beyond +-90 degrees, which leaves the pose unchanged).
The torch functions are differentiable and are what the VAE loss uses.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from lsp_core.body import humanoid
from lsp_core.body.kinematics import HumanoidKinematics, matrix_to_quat, quat_to_matrix

DT_S = 0.03
NUM_HINGED_BODIES = 28
ROOT_VEL = slice(0, 2)
ROOT_Z = slice(2, 3)
ROOT_ROT = slice(3, 9)
LOCAL_ROT = slice(9, 9 + 6 * NUM_HINGED_BODIES)
NUM_FEATURES = 9 + 6 * NUM_HINGED_BODIES


@functools.lru_cache(maxsize=1)
def kinematics() -> HumanoidKinematics:
    """The shared (float64) kinematics instance used by the feature maps."""
    return HumanoidKinematics()


def hinged_body_names() -> tuple[str, ...]:
    return kinematics().hinged_body_names


def rot_to_6d(rot: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> 6D [..., 6] (first column, then second column)."""
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def rot_from_6d(six: torch.Tensor) -> torch.Tensor:
    """6D [..., 6] -> rotation matrices [..., 3, 3] by Gram-Schmidt (differentiable)."""
    a, b = six[..., :3], six[..., 3:6]
    x = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def qpos_to_features_torch(qpos: torch.Tensor, dt_s: float = DT_S) -> torch.Tensor:
    """qpos [..., T, 63] -> features [..., T, F]."""
    kin = kinematics()
    xy = qpos[..., :, :2]
    vel = (xy[..., 1:, :] - xy[..., :-1, :]) / dt_s
    vel = torch.cat([vel, vel[..., -1:, :]], dim=-2) if qpos.shape[-2] > 1 else torch.zeros_like(xy)
    root_rot = quat_to_matrix(qpos[..., 3:7])
    local = kin.local_rotations(qpos)  # [..., T, J, 3, 3]
    local6 = rot_to_6d(local).flatten(-2)
    return torch.cat([vel, qpos[..., 2:3], rot_to_6d(root_rot), local6], dim=-1)


def _angle(sin, cos):
    return torch.atan2(sin, cos)


def hinge_angles_from_rotation(rot: torch.Tensor, axes: str) -> torch.Tensor:
    """Decompose R = R_a1(t1) R_a2(t2) ... for axis letters ``axes`` (subset of "zyx" in that
    order) into the angles [..., len(axes)] (least-squares-like for non-representable R)."""
    r = rot
    if axes == "zyx":
        return torch.stack([_angle(r[..., 1, 0], r[..., 0, 0]),
                            _angle(-r[..., 2, 0], torch.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2 + 1e-12)),
                            _angle(r[..., 2, 1], r[..., 2, 2])], dim=-1)
    if axes == "zx":
        return torch.stack([_angle(r[..., 1, 0], r[..., 0, 0]), _angle(r[..., 2, 1], r[..., 2, 2])], dim=-1)
    if axes == "zy":
        return torch.stack([_angle(-r[..., 0, 1], r[..., 1, 1]), _angle(-r[..., 2, 0], r[..., 2, 2])], dim=-1)
    if axes == "x":
        return _angle(r[..., 2, 1], r[..., 2, 2])[..., None]
    if axes == "y":
        return _angle(r[..., 0, 2], r[..., 0, 0])[..., None]
    if axes == "z":
        return _angle(r[..., 1, 0], r[..., 0, 0])[..., None]
    raise ValueError(f"unsupported hinge axis sequence {axes!r}")


@functools.lru_cache(maxsize=1)
def _body_axis_letters() -> tuple[tuple[str, list[int]], ...]:
    """Per hinged body: (axis letters in order, qpos addresses)."""
    kin = kinematics()
    letters = {(1.0, 0.0, 0.0): "x", (0.0, 1.0, 0.0): "y", (0.0, 0.0, 1.0): "z"}
    out, row = [], 0
    for qadr in kin.hinge_qadr:
        if not qadr:
            continue
        seq = ""
        for _ in qadr:
            seq += letters[tuple(float(v) for v in kin.axes[row].tolist())]
            row += 1
        out.append((seq, qadr))
    return tuple(out)


def features_to_qpos_torch(features: torch.Tensor, start_xy: torch.Tensor | None = None, dt_s: float = DT_S) -> torch.Tensor:
    """features [..., T, F] -> qpos [..., T, 63]; root X/Y integrated from ``start_xy`` [..., 2]."""
    if features.shape[-1] != NUM_FEATURES:
        raise ValueError(f"features must have last dimension {NUM_FEATURES}, got {tuple(features.shape)}")
    vel = features[..., :, ROOT_VEL]
    xy = torch.cumsum(vel * dt_s, dim=-2) - vel * dt_s  # xy[t] = sum_{s<t} vel[s] dt
    if start_xy is not None:
        xy = xy + start_xy.unsqueeze(-2)
    quat = matrix_to_quat(rot_from_6d(features[..., :, ROOT_ROT]))
    local = rot_from_6d(features[..., :, LOCAL_ROT].unflatten(-1, (NUM_HINGED_BODIES, 6)))
    hinges = torch.zeros(*features.shape[:-1], humanoid.NUM_HINGES, dtype=features.dtype, device=features.device)
    for j, (axes, qadr) in enumerate(_body_axis_letters()):
        hinges[..., [a - 7 for a in qadr]] = hinge_angles_from_rotation(local[..., j, :, :], axes)
    return torch.cat([xy, features[..., :, ROOT_Z], quat, hinges], dim=-1)


def features_to_pose_torch(features: torch.Tensor, start_xy: torch.Tensor | None = None, dt_s: float = DT_S):
    """features [..., T, F] -> world body positions [..., T, 32, 3] and rotations [..., T, 32, 3, 3]
    directly through the decoded 6D rotations (no Euler decomposition; the VAE loss path)."""
    vel = features[..., :, ROOT_VEL]
    xy = torch.cumsum(vel * dt_s, dim=-2) - vel * dt_s
    if start_xy is not None:
        xy = xy + start_xy.unsqueeze(-2)
    root_pos = torch.cat([xy, features[..., :, ROOT_Z]], dim=-1)
    root_rot = rot_from_6d(features[..., :, ROOT_ROT])
    local = rot_from_6d(features[..., :, LOCAL_ROT].unflatten(-1, (NUM_HINGED_BODIES, 6)))
    return kinematics().forward_local(root_pos, root_rot, local)


def qpos_to_features(qpos: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    """numpy: qpos [T, 63] -> features [T, F] float64."""
    with torch.no_grad():
        return qpos_to_features_torch(torch.as_tensor(np.asarray(qpos, dtype=np.float64)), dt_s).numpy()


def features_to_qpos(features: np.ndarray, start_xy=(0.0, 0.0), dt_s: float = DT_S) -> np.ndarray:
    """numpy: features [T, F] -> qpos [T, 63] float64, root X/Y starting at ``start_xy``."""
    with torch.no_grad():
        feats = torch.as_tensor(np.asarray(features, dtype=np.float64))
        start = torch.as_tensor(np.asarray(start_xy, dtype=np.float64)).expand(*feats.shape[:-2], 2)
        return features_to_qpos_torch(feats, start, dt_s).numpy()


def feature_names() -> list[str]:
    """Human-readable name of every feature column (documented order)."""
    names = ["root_vx", "root_vy", "root_z"] + [f"root_rot6d_{i}" for i in range(6)]
    for body in hinged_body_names():
        names += [f"{body}_rot6d_{i}" for i in range(6)]
    return names
