"""A kinematic low level: the VAE decodes the high-level latent and the character follows it (docs/CONTRACTS.md).

Instead of a physics policy pi_lo(a | s, z) (Section 2.3) tracking the decoded motion, the character
*is* the decoded motion. Per control step (dt = 0.03 s, App. A) and environment:

1. append the high-level latent z_t to a window of the last ``window`` latents;
2. decode the window with the VAE decoder (Section 2.2) and read the newest two frames' features:
   root X/Y velocity v_t (in the demonstration's world frame) and root orientation (6D);
3. express v_t in the decoded heading frame (yaw_dec from the decoded root orientation's forward
   axis) and rotate it into the character's own heading frame: the character moves by
   R(yaw) R(-yaw_dec) v_t dt, and turns by the decoded yaw change yaw_dec(t) - yaw_dec(t-1).

So root motion comes only from the decoded motion (nothing is teleported towards goals): latents
that decode to walking move the character, latents that decode to standing keep it in place.
Shapes: n environments, W window, D latent dims, F features.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from lsp_core.body import features as feats

FORWARD_AXIS = 2  # the V2020 walker's forward axis in its root frame (lsp_core.envs.robot.FORWARD_AXIS)


def decoder_half_width(vae) -> int:
    """How many latents on either side one decoded frame depends on (kernel 3 convs, App. C.1)."""
    cfg = vae.cfg
    return (cfg.kernel_size // 2) * (cfg.num_res_blocks + 3)


def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def decoded_yaw(features: torch.Tensor) -> torch.Tensor:
    """Heading (rad from +X) of the decoded root orientation: features [..., F] -> [...]."""
    rot = feats.rot_from_6d(features[..., feats.ROOT_ROT])
    return torch.atan2(rot[..., 1, FORWARD_AXIS], rot[..., 0, FORWARD_AXIS])


def heading_relative_motion(window_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Decoded window features [n, W, F] -> (velocity of the newest frame in its own heading frame [n, 2]
    (x forward, y left, m/s), yaw change from the previous frame [n] (rad))."""
    last, prev = window_features[:, -1], window_features[:, -2]
    yaw_last = decoded_yaw(last)
    vel = last[:, feats.ROOT_VEL]
    c, s = torch.cos(yaw_last), torch.sin(yaw_last)
    local = torch.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]], dim=-1)
    return local, wrap_angle(yaw_last - decoded_yaw(prev))


@torch.no_grad()
def rollout_root_paths(vae, history: torch.Tensor, z: torch.Tensor, xy=None, yaw=None) -> torch.Tensor:
    """Root X/Y paths [N,h,2] the kinematic character would take under latents z [N,h,D] after ``history``
    [N,W,D] (W >= 1), from ``xy`` [N,2] / ``yaw`` [N] (default origin, facing +X).

    Decodes [history, z] once (one batched decode; the step-by-step character decodes a sliding window,
    which sees no future latents, so paths agree up to the decoder's look-ahead) and integrates the
    heading-relative motion of each new frame as :class:`KinematicLowLevel` does.
    """
    seq = torch.cat([history, z], dim=1)
    frames = vae.decode(seq)
    w = history.shape[1]
    yaw_dec = decoded_yaw(frames)
    vel = frames[..., feats.ROOT_VEL]
    c, s = torch.cos(yaw_dec), torch.sin(yaw_dec)
    local = torch.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], dim=-1)[:, w:]
    dyaw = wrap_angle(yaw_dec[:, w:] - yaw_dec[:, w - 1:-1])
    start_yaw = torch.zeros(z.shape[0]) if yaw is None else torch.as_tensor(yaw, dtype=torch.float32)
    heading = start_yaw[:, None] + torch.cumsum(dyaw, dim=1) - dyaw  # as step(): move, then turn
    ch, sh = torch.cos(heading), torch.sin(heading)
    world = torch.stack([ch * local[..., 0] - sh * local[..., 1], sh * local[..., 0] + ch * local[..., 1]], dim=-1)
    path = torch.cumsum(world * feats.DT_S, dim=1)
    return path if xy is None else path + torch.as_tensor(xy, dtype=torch.float32)[:, None]


class KinematicLowLevel:
    """n characters driven by latents through the VAE decoder; ``step(z [n,D])`` moves them one control step.

    ``xy`` [n,2] (m) and ``yaw`` [n] (rad) are the characters' root positions and headings; ``history``
    [n,W,D] the latents that drive the decoder. ``reset(rows, xy, yaw)`` re-initialises some of them.
    """

    def __init__(self, vae, num_envs: int, window: int | None = None, dt_s: float = feats.DT_S,
                 rest_latent: np.ndarray | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.vae, self.n, self.dt_s = vae, num_envs, dt_s
        self.latent_dim = vae.latent_dim
        self.window = window or decoder_half_width(vae) + 2
        if self.window < 2:
            raise ValueError(f"window must be >= 2 latents, got {self.window}")
        rest = np.zeros(self.latent_dim, np.float32) if rest_latent is None else np.asarray(rest_latent, np.float32)
        if rest.shape != (self.latent_dim,):
            raise ValueError(f"rest_latent must have shape ({self.latent_dim},), got {rest.shape}")
        self.rest_latent = torch.as_tensor(rest)
        self.history = self.rest_latent.expand(num_envs, self.window, -1).clone()
        self.xy = np.zeros((num_envs, 2))
        self.yaw = np.zeros(num_envs)
        self.velocity = np.zeros((num_envs, 2))  # last step's heading-frame velocity (m/s)

    def reset(self, rows, xy=None, yaw=None) -> None:
        rows = np.atleast_1d(np.asarray(rows, dtype=int))
        self.history[rows] = self.rest_latent
        self.xy[rows] = 0.0 if xy is None else xy
        self.yaw[rows] = 0.0 if yaw is None else yaw
        self.velocity[rows] = 0.0

    @torch.no_grad()
    def step(self, z) -> None:
        """Advance every character by one control step under latents z [n, D] (values in (-1, 1))."""
        z = torch.as_tensor(np.asarray(z), dtype=torch.float32)
        if z.shape != (self.n, self.latent_dim):
            raise ValueError(f"latents must have shape ({self.n}, {self.latent_dim}), got {tuple(z.shape)}")
        if not torch.isfinite(z).all():
            raise ValueError("latents contain NaN or infinite values")
        self.history = torch.cat([self.history[:, 1:], z.clamp(-1, 1)[:, None]], dim=1)
        local, dyaw = heading_relative_motion(self.vae.decode(self.history))
        local, dyaw = local.double().numpy(), dyaw.double().numpy()
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        world = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=-1)
        self.xy += world * self.dt_s
        self.yaw = wrap_angle(self.yaw + dyaw)
        self.velocity = local

    @torch.no_grad()
    def pose_qpos(self) -> np.ndarray:
        """The characters' current poses as qpos [n, 63] (decoded pose, placed at xy / yaw) for animation."""
        window = self.vae.decode(self.history)
        qpos = feats.features_to_qpos_torch(window[:, -1:].double())[:, 0].numpy()
        dyaw = self.yaw - decoded_yaw(window[:, -1]).double().numpy()
        half = dyaw / 2
        turn = np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1)
        qpos[:, 3:7] = _quat_mul(turn, qpos[:, 3:7])
        qpos[:, :2] = self.xy
        return qpos


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions [n,4]."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)
