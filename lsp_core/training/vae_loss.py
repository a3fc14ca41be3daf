"""The VAE's kinematic reconstruction loss (paper Section 2.2, App. C.1).

Decoded and reference features are mapped through the differentiable forward kinematics
(:func:`lsp_core.body.features.features_to_pose_torch`, root X/Y integrated from the window start) and
scored CoMic-style without velocities::

    L = -1/2 (1 - (d_jpos + d_jrot) / 0.6 + 0.1 r_root + 0.15 r_app + 0.65 r_bq)
    r_root = exp(-10 |P_ref_root - P_root|^2)
    r_app  = exp(-40 sum_app |P_ref_app - P_app|^2)         (head, wrists, toes)

with two forms of the distances (``RECON_FORMS``; docs/CONTRACTS.md writes both out):

``element_mean`` (default; the CoMic termination error e = 0.5 mean|d_body| + 0.5 mean|d_joints| that
:func:`lsp_core.envs.rewards.termination_error` computes, and how the authors' released VAE compares poses)::

    d_jpos = mean over the N x 3 entries of |P_ref - P|
    d_jrot = mean over the 29 x 6 rotation entries of the features |S_ref - S|  (root 6D and local 6D)
    r_bq   = exp(-2 sum_{non-root} dq(Q_ref, Q)^2),  dq = half the rotation angle (the reward's bounded_quat_dist)

``body_sum`` (what lsp trained before; kept for ablation)::

    d_jpos = |P_ref - P|_1 per body (summed over xyz), averaged over the 32 bodies
    d_jrot = |R_ref - R|_1 of the world rotations' 6D per body, averaged over the 32 bodies
    r_bq   = exp(-2 sum_{non-root} angle(Q_ref^-1 Q)^2)   (the full angle)

Per unit of mean element error the first weighs positions and rotations 0.83 each, the second 2.5 and 5.
P world body positions (m), R world rotations, S the features' 6D rotation columns, Q body orientations
(their difference angle is computed from the rotation matrices, which equals the quaternion-difference
angle). Shapes: B batch, T frames, N = 32 bodies.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from lsp_core.body import features as feats

APPENDAGES = ("head", "lwrist", "rwrist", "ltoes", "rtoes")  # App. C.1: head, wrists, toes
RECON_FORMS = ("element_mean", "body_sum")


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


def bounded_rotation_distance(rot_a: torch.Tensor, rot_b: torch.Tensor) -> torch.Tensor:
    """Half the rotation angle between rotation matrices [..., 3, 3] -> [...], in [0, pi/2]: the torch form of
    :func:`lsp_core.envs.rewards.bounded_quat_dist` (0.5 arccos(2 <q1, q2>^2 - 1)), computed by the atan2 form so
    that its gradient stays finite at 0."""
    return 0.5 * rotation_angle(rot_a, rot_b)


def rotation_columns(features: torch.Tensor) -> torch.Tensor:
    """The 6D rotation columns of features [..., F] -> [..., 29 x 6] (root 6D, then the 28 local 6D)."""
    return torch.cat([features[..., feats.ROOT_ROT], features[..., feats.LOCAL_ROT]], dim=-1)


def pose_from_features(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Un-normalised features [B,T,F] -> world positions [B,T,N,3] and rotations [B,T,N,3,3] (root X/Y from 0)."""
    return feats.features_to_pose_torch(features)


def reconstruction_terms(pos: torch.Tensor, rot: torch.Tensor, ref_pos: torch.Tensor, ref_rot: torch.Tensor,
                         w: ReconsWeights = ReconsWeights(), *, form: str = "element_mean",
                         six: torch.Tensor | None = None, ref_six: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per-frame App. C.1 terms [B,T] and the loss [B,T] from reconstructed and reference poses, in ``form`` (see
    the module docstring). ``six`` / ``ref_six`` [B,T,K] are the rotation columns the element-mean d_jrot compares
    (:func:`rotation_columns` of decoded and reference features); without them it compares the world rotations'
    6D (poses that come without features)."""
    if form not in RECON_FORMS:
        raise ValueError(f"reconstruction form must be one of {RECON_FORMS}, got {form!r}")
    if form == "element_mean":
        d_jpos = (ref_pos - pos).abs().flatten(-2).mean(-1)
        if six is None or ref_six is None:
            six, ref_six = feats.rot_to_6d(rot).flatten(-2), feats.rot_to_6d(ref_rot).flatten(-2)
        d_jrot = (ref_six - six).abs().mean(-1)
        angles = bounded_rotation_distance(ref_rot[..., 1:, :, :], rot[..., 1:, :, :])
    else:
        d_jpos = (ref_pos - pos).abs().sum(-1).mean(-1)
        d_jrot = (feats.rot_to_6d(ref_rot) - feats.rot_to_6d(rot)).abs().sum(-1).mean(-1)
        angles = rotation_angle(ref_rot[..., 1:, :, :], rot[..., 1:, :, :])
    r_root = torch.exp(-w.k_root * (ref_pos[..., 0, :] - pos[..., 0, :]).square().sum(-1))
    app = appendage_indices()
    r_app = torch.exp(-w.k_app * (ref_pos[..., app, :] - pos[..., app, :]).square().sum((-1, -2)))
    r_bq = torch.exp(-w.k_bq * angles.square().sum(-1))
    loss = -0.5 * (1.0 - (d_jpos + d_jrot) / w.dist_scale + w.w_root * r_root + w.w_app * r_app + w.w_bq * r_bq)
    return {"loss": loss, "d_jpos": d_jpos, "d_jrot": d_jrot, "r_root": r_root, "r_app": r_app, "r_bq": r_bq}


def joint_position_error(pos: torch.Tensor, ref_pos: torch.Tensor) -> torch.Tensor:
    """Mean per-joint Euclidean position error (m) per frame: [B,T,N,3] -> [B,T]."""
    return (pos - ref_pos).norm(dim=-1).mean(-1)
