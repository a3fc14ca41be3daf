"""Differentiable, batched forward kinematics of the V2020 humanoid in torch.

The VAE's reconstruction loss (paper Section 2.2 and App. C.1, "forward kinematic layer")
scores global joint positions and rotations, so this module reproduces MuJoCo's
``mj_kinematics`` for the walker's kinematic tree: a free root joint, then per body a fixed
offset (``body_pos``, ``body_quat``) followed by that body's hinges, applied in model order
about their anchor (``jnt_pos``) and axis (``jnt_axis``). All hinges of a body share one anchor
(checked at construction), so a body's pose depends on its hinges only through their
composite *local rotation*; :meth:`HumanoidKinematics.forward_local` takes those rotations
directly (the VAE decodes 6D rotations), :meth:`forward` takes qpos.

Shapes: ``...`` any batch dims, B = 32 walker bodies (``body_names``), J = 28 hinged bodies.
"""
from __future__ import annotations

import numpy as np
import torch

from lsp_core.body import humanoid


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Unit quaternions wxyz [..., 4] (normalised here) -> rotation matrices [..., 3, 3]."""
    q = quat / quat.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(mat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions wxyz [..., 4] with w >= 0."""
    m = mat
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = torch.stack([
        torch.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], dim=-2)  # [..., 4 candidates, 4]; candidate k is 4*q*q_k, best conditioned for largest q_k
    diag = torch.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(candidates, -2, best.unsqueeze(-1).expand(*best.shape, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation about a unit ``axis`` [3] by ``angle`` [...] (Rodrigues) -> [..., 3, 3]."""
    kx, ky, kz = axis.unbind(-1)
    zero = torch.zeros((), dtype=axis.dtype, device=axis.device)
    k = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero]).reshape(3, 3)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * k + (1 - c) * (k @ k)


class HumanoidKinematics(torch.nn.Module):
    """Forward kinematics of the V2020 walker; matches MuJoCo's ``xpos`` / ``xmat``.

    ``positions(qpos [..., 63]) -> [..., 32, 3]`` world body positions (m);
    ``rotations(qpos) -> [..., 32, 3, 3]`` world body rotation matrices;
    ``forward(qpos) -> (positions, rotations)``. Works in the dtype of ``qpos``.
    """

    def __init__(self, model=None) -> None:
        super().__init__()
        model = model if model is not None else humanoid.floor_model()
        prefix = humanoid.WALKER_PREFIX
        body_ids = [b for b in range(model.nbody) if model.body(b).name.startswith(prefix) and model.body(b).name != prefix]
        self.body_names = tuple(model.body(b).name.removeprefix(prefix) for b in body_ids)
        local = {b: i for i, b in enumerate(body_ids)}
        free_body = model.body_parentid[body_ids[0]]  # dm_control puts the free joint on the attachment frame
        if model.body_jntnum[free_body] != 1 or model.jnt_type[model.body_jntadr[free_body]] != 0:
            raise ValueError("expected the walker's root body to hang from a free-joint frame")
        self.parents = [-1] + [local[model.body_parentid[b]] for b in body_ids[1:]]
        hinge_qadr, hinge_axes, anchors, hinged = [], [], [], []
        for b in body_ids[1:]:
            joints = [j for j in range(model.njnt) if model.jnt_bodyid[j] == b]
            if any(model.jnt_type[j] != 3 for j in joints):
                raise ValueError(f"body {model.body(b).name}: only hinge joints are supported below the root")
            if joints and np.abs(model.jnt_pos[joints] - model.jnt_pos[joints[0]]).max() > 0:
                raise ValueError(f"body {model.body(b).name}: hinges with different anchors")
            hinge_qadr.append([int(model.jnt_qposadr[j]) for j in joints])
            hinge_axes.append(np.array([model.jnt_axis[j] for j in joints]).reshape(-1, 3))
            anchors.append(model.jnt_pos[joints[0]] if joints else np.zeros(3))
            if joints:
                hinged.append(local[b])
        self.hinge_qadr = hinge_qadr  # per non-root body, qpos addresses of its hinges
        self.hinged_bodies = tuple(hinged)  # local indices of the J = 28 bodies with hinges
        self.hinged_body_names = tuple(self.body_names[i] for i in hinged)
        self._hinge_axes = hinge_axes
        self.register_buffer("body_pos", torch.tensor(model.body_pos[body_ids], dtype=torch.float64))
        self.register_buffer("body_rot", quat_to_matrix(torch.tensor(model.body_quat[body_ids], dtype=torch.float64)))
        self.register_buffer("anchor", torch.tensor(np.array([np.zeros(3)] + anchors), dtype=torch.float64))
        self.register_buffer("axes", torch.tensor(np.concatenate(hinge_axes), dtype=torch.float64))

    @property
    def num_bodies(self) -> int:
        return len(self.body_names)

    def local_rotations(self, qpos: torch.Tensor) -> torch.Tensor:
        """qpos [..., 63] -> composite hinge rotations of the J hinged bodies [..., J, 3, 3]."""
        rots = []
        axis_row = 0
        for qadr in self.hinge_qadr:
            if not qadr:
                continue
            rot = None
            for adr in qadr:
                r = axis_angle_matrix(self.axes[axis_row].to(qpos.dtype), qpos[..., adr])
                rot = r if rot is None else rot @ r
                axis_row += 1
            rots.append(rot)
        return torch.stack(rots, dim=-3)

    def forward_local(self, root_pos: torch.Tensor, root_rot: torch.Tensor, local_rots: torch.Tensor):
        """Root position [..., 3], root rotation [..., 3, 3], local rotations [..., J, 3, 3]
        -> world positions [..., B, 3] and rotations [..., B, 3, 3]."""
        dtype = root_pos.dtype
        body_pos, body_rot, anchor = self.body_pos.to(dtype), self.body_rot.to(dtype), self.anchor.to(dtype)
        positions = [root_pos + (root_rot @ body_pos[0].unsqueeze(-1)).squeeze(-1)]
        rotations = [root_rot @ body_rot[0]]
        hinged_slot = {b: k for k, b in enumerate(self.hinged_bodies)}
        for i in range(1, self.num_bodies):
            p_parent, r_parent = positions[self.parents[i]], rotations[self.parents[i]]
            frame_rot = r_parent @ body_rot[i]
            frame_pos = p_parent + (r_parent @ body_pos[i].unsqueeze(-1)).squeeze(-1)
            if i in hinged_slot:
                rot = frame_rot @ local_rots[..., hinged_slot[i], :, :]
                # rotate about the joint anchor: x = anchor_world - R * anchor_local
                local_anchor = anchor[i].unsqueeze(-1)
                pos = frame_pos + (frame_rot @ local_anchor).squeeze(-1) - (rot @ local_anchor).squeeze(-1)
            else:
                rot, pos = frame_rot, frame_pos
            positions.append(pos)
            rotations.append(rot)
        return torch.stack(positions, dim=-2), torch.stack(rotations, dim=-3)

    def forward(self, qpos: torch.Tensor):
        if qpos.shape[-1] != humanoid.NQ:
            raise ValueError(f"qpos must have last dimension {humanoid.NQ}, got shape {tuple(qpos.shape)}")
        return self.forward_local(qpos[..., :3], quat_to_matrix(qpos[..., 3:7]), self.local_rotations(qpos))

    def positions(self, qpos: torch.Tensor) -> torch.Tensor:
        return self.forward(qpos)[0]

    def rotations(self, qpos: torch.Tensor) -> torch.Tensor:
        return self.forward(qpos)[1]

    def quaternions(self, qpos: torch.Tensor) -> torch.Tensor:
        """World body orientations as unit quaternions wxyz [..., B, 4] (MuJoCo's xquat up to sign)."""
        return matrix_to_quat(self.rotations(qpos))
