"""The VAE's kinematic reconstruction loss (paper Section 2.2, App. C.1).

Decoded and reference features are mapped through the differentiable forward kinematics
(:func:`lsp_core.body.features.features_to_pose_torch`, root X/Y integrated from the window start) and
scored CoMic-style without velocities::

    L = -1/2 (1 - (d_jpos + d_jrot) / 0.6 + 0.1 r_root + 0.15 r_app + 0.65 r_bq)
    d_jpos = |P_ref - P|_1,  d_jrot = |R_ref - R|_1          (per body, averaged over the 32 bodies)
    r_root = exp(-10 |P_ref_root - P_root|^2)
    r_app  = exp(-40 sum_app |P_ref_app - P_app|^2)         (head, wrists, toes)
    r_bq   = exp(-2 sum_{non-root} angle(Q_ref^-1 Q)^2)

P world body positions (m), R world rotations as 6D, Q body orientations (their difference angle is
computed from the rotation matrices, which equals the quaternion-difference angle). Shapes: B batch,
T frames, N = 32 bodies.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from lsp_core.body import features as feats

APPENDAGES = ("head", "lwrist", "rwrist", "ltoes", "rtoes")  # App. C.1: head, wrists, toes


@dataclass(frozen=True)
class ReconsWeights:
    """Coefficients of the App. C.1 reconstruction loss."""

    dist_scale: float = 0.6  # App. C.1: 1/0.6 (d_jpos + d_jrot)
    w_root: float = 0.1  # App. C.1
    w_app: float = 0.15  # App. C.1
    w_bq: float = 0.65  # App. C.1
    k_root: float = 10.0  # App. C.1: exp(-10 ...)
    k_app: float = 40.0  # App. C.1: exp(-40 ...)
    k_bq: float = 2.0  # App. C.1: exp(-2 ...)


def appendage_indices() -> list[int]:
    names = feats.kinematics().body_names
    return [names.index(n) for n in APPENDAGES]


def rotation_angle(rot_a: torch.Tensor, rot_b: torch.Tensor) -> torch.Tensor:
    """Angle (rad) of the rotation between rotation matrices [..., 3, 3] -> [...] (atan2 form, stable at 0)."""
    rel = rot_a.transpose(-1, -2) @ rot_b
    cos = 0.5 * (rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1.0)
    axis = torch.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], -1)
    sin = 0.5 * torch.sqrt(axis.square().sum(-1) + 1e-12)
    return torch.atan2(sin, cos)


def pose_from_features(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Un-normalised features [B,T,F] -> world positions [B,T,N,3] and rotations [B,T,N,3,3] (root X/Y from 0)."""
    return feats.features_to_pose_torch(features)


def reconstruction_terms(pos: torch.Tensor, rot: torch.Tensor, ref_pos: torch.Tensor, ref_rot: torch.Tensor,
                         w: ReconsWeights = ReconsWeights()) -> dict[str, torch.Tensor]:
    """Per-frame App. C.1 terms [B,T] and the loss [B,T] from reconstructed and reference poses."""
    d_jpos = (ref_pos - pos).abs().sum(-1).mean(-1)
    d_jrot = (feats.rot_to_6d(ref_rot) - feats.rot_to_6d(rot)).abs().sum(-1).mean(-1)
    r_root = torch.exp(-w.k_root * (ref_pos[..., 0, :] - pos[..., 0, :]).square().sum(-1))
    app = appendage_indices()
    r_app = torch.exp(-w.k_app * (ref_pos[..., app, :] - pos[..., app, :]).square().sum((-1, -2)))
    angles = rotation_angle(ref_rot[..., 1:, :, :], rot[..., 1:, :, :])
    r_bq = torch.exp(-w.k_bq * angles.square().sum(-1))
    loss = -0.5 * (1.0 - (d_jpos + d_jrot) / w.dist_scale + w.w_root * r_root + w.w_app * r_app + w.w_bq * r_bq)
    return {"loss": loss, "d_jpos": d_jpos, "d_jrot": d_jrot, "r_root": r_root, "r_app": r_app, "r_bq": r_bq}


def joint_position_error(pos: torch.Tensor, ref_pos: torch.Tensor) -> torch.Tensor:
    """Mean per-joint Euclidean position error (m) per frame: [B,T,N,3] -> [B,T]."""
    return (pos - ref_pos).norm(dim=-1).mean(-1)
