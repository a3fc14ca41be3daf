"""Kinematic low level (docs/CONTRACTS.md): hand-computed heading-frame motion, replaying a real clip's
latents reproduces the clip's own displacement, batched path rollouts agree with stepping, task rules."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lsp_core.body import features as feats
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.pretrained import encode_clips
from lsp_core.highlevel.kinematic_lowlevel import KinematicLowLevel, heading_relative_motion, rollout_root_paths

torch.set_num_threads(1)


def _features_with(yaw: float, vel_xy) -> torch.Tensor:
    """One frame's features: root rotated by yaw about Z (forward axis = body z-axis pointing along +X at yaw 0)."""
    f = torch.zeros(feats.NUM_FEATURES)
    # walker forward axis is the root's z column; at yaw 0 it points along world +X: R = [[0,0,1],[0,1,0],[-1,0,0]] ...
    c, s = math.cos(yaw), math.sin(yaw)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    base = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    rot = rz @ base
    f[feats.ROOT_ROT] = feats.rot_to_6d(rot)
    f[feats.ROOT_VEL] = torch.tensor(vel_xy, dtype=torch.float32)
    return f


def test_heading_relative_motion_hand_computed():
    """Decoded heading 90 deg, world velocity (0, 1): 1 m/s straight ahead; previous heading 60 deg: +30 deg turn."""
    window = torch.stack([_features_with(math.radians(60), [0.0, 0.0]), _features_with(math.radians(90), [0.0, 1.0])])
    local, dyaw = heading_relative_motion(window[None])
    assert torch.allclose(local[0], torch.tensor([1.0, 0.0]), atol=1e-5)
    assert math.isclose(float(dyaw[0]), math.radians(30), abs_tol=1e-5)
    window = torch.stack([_features_with(0.0, [0.0, 0.0]), _features_with(0.0, [0.0, 2.0])])  # sideways to the left
    local, _ = heading_relative_motion(window[None])
    assert torch.allclose(local[0], torch.tensor([0.0, 2.0]), atol=1e-5)


def test_replaying_a_clips_latents_moves_like_the_clip(tiny_models, small_store):
    """The character driven by a real clip's encoded latents travels about as far as the mocap root did."""
    _, vae, _ = tiny_models
    clip_ids = small_store.ids(split="train")
    latents = encode_clips(vae, small_store)
    for clip_id, z in zip(clip_ids, latents):
        qpos = small_store.qpos(clip_id)
        low = KinematicLowLevel(vae, 1)
        for t in range(len(z)):
            low.step(z[t][None])
        clip_dist = float(np.linalg.norm(qpos[-1, :2] - qpos[0, :2]))
        if clip_dist < 1.0:
            continue
        kin_dist = float(np.linalg.norm(low.xy[0]))
        assert abs(kin_dist - clip_dist) < 0.35 * clip_dist + 0.3, (clip_id, clip_dist, kin_dist)


def _integrate(motion, xy, yaw) -> np.ndarray:
    """The documented step rule, written out: per frame (heading-frame velocity [n,2], yaw change [n]), move by
    R(yaw) v dt, then turn; -> positions [n, h, 2]."""
    xy, yaw, out = np.array(xy, dtype=float), np.array(yaw, dtype=float), []
    for local, dyaw in motion:
        local, dyaw = local.double().numpy(), dyaw.double().numpy()
        c, s = np.cos(yaw), np.sin(yaw)
        xy = xy + feats.DT_S * np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=-1)
        yaw = yaw + dyaw
        out.append(xy)
    return np.stack(out, axis=1)


def test_rollout_paths_agree_with_stepping(tiny_models):
    """Both integrate the decoded motion by the same rule; they differ only in what frame t is decoded from: the
    one-shot decode of [history, z] sees the latents after t (the decoder's look-ahead), step() a sliding window
    ending at z_t, which decodes exactly like the whole past up to t. Each is checked against the rule written out
    (``_integrate``) on its own decoded frames, so the check does not depend on how far the prior's samples make
    the two decodes diverge."""
    _, vae, prior = tiny_models
    z = prior.sample(torch.zeros(4, 1, 32), 20, generator=torch.Generator().manual_seed(0))
    low = KinematicLowLevel(vae, 4)
    start_xy, start_yaw = np.array([[1.0, 2.0]] * 4), np.array([0.3, -1.0, 2.0, 0.0])
    low.reset(np.arange(4), start_xy, start_yaw)
    history = low.history.clone()
    w = history.shape[1]
    paths = rollout_root_paths(vae, history, z, low.xy.copy(), low.yaw.copy()).numpy()
    seq = torch.cat([history, z], dim=1)
    with torch.no_grad():
        whole = vae.decode(seq)
        seen_by_rollout = [heading_relative_motion(whole[:, w + t - 1:w + t + 1]) for t in range(20)]
        seen_by_step, stepped = [], []
        for t in range(20):
            window = vae.decode(seq[:, t + 1:w + t + 1])          # the window step() decodes after z_t
            past = vae.decode(seq[:, :w + t + 1])                  # everything up to z_t, nothing after it
            assert torch.allclose(window[:, -2:], past[:, -2:], atol=1e-5), t
            seen_by_step.append(heading_relative_motion(window))
            low.step(z[:, t].numpy())
            stepped.append(low.xy.copy())
    stepped = np.stack(stepped, axis=1)
    assert np.allclose(paths, _integrate(seen_by_rollout, start_xy, start_yaw), atol=1e-4)
    assert np.allclose(stepped, _integrate(seen_by_step, start_xy, start_yaw), atol=1e-6)
    # the two decodes agree where the one-shot decode has no future latents, and only there
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(seen_by_rollout[-1], seen_by_step[-1]))
    assert not torch.allclose(seen_by_rollout[0][0], seen_by_step[0][0], atol=1e-3)
    travelled = np.linalg.norm(np.diff(np.concatenate([start_xy[:, None], stepped], axis=1), axis=1), axis=-1).sum(1)
    # the comparison is not between characters standing still (the element-mean fixture VAE: 0.23-0.34 m)
    assert travelled.min() > 0.15


def test_kinematic_step_rejects_bad_latents(tiny_models):
    _, vae, _ = tiny_models
    low = KinematicLowLevel(vae, 2)
    with pytest.raises(ValueError, match="shape \\(2, 32\\)"):
        low.step(np.zeros((2, 16)))
    bad = np.zeros((2, 32))
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        low.step(bad)


def test_kinematic_gototargets_reward_and_heading_frame_observation(tiny_models):
    _, vae, _ = tiny_models
    task = make_kinematic_task("gototargets", vae, 2)
    task.reset([0, 1])
    task.goals[0] = [[2.0, 0.0], [0.0, 3.0]]
    task.low.yaw[0] = math.pi / 2  # facing +Y: a goal at +X is to the right (y = -2)
    obs = task.observe()
    assert np.allclose(obs[0, :4], [0.0, -2.0, 3.0, 0.0], atol=1e-6)
    task.low.xy[1] = task.goals[1, 0] + [0.1, 0.0]  # within 0.5 m before the step; the step moves < 0.1 m
    old_next = task.goals[1, 1].copy()
    _, reward, term, trunc, info = task.step(np.zeros((2, 32), np.float32))
    assert reward[1] == 1.0 and reward[0] == 0.0 and np.allclose(task.goals[1, 0], old_next)
    assert not term.any() and not trunc.any()


def test_kinematic_observation_holds_the_decoders_window(tiny_models):
    """The observation ends with the W latents the decoder reads (docs/envs.md): two characters with the same newest
    latent but different older ones move differently under the same next latent, and their observations differ."""
    _, vae, _ = tiny_models
    task = make_kinematic_task("gototargets", vae, 2)
    w, d = task.low.window, task.latent_dim
    assert task.obs_dim == 4 + 2 + w * d
    obs = task.reset([0, 0])                       # same seed: same goals, same rest window
    assert obs.shape == (2, task.obs_dim) and np.array_equal(obs[0], obs[1])
    rng = np.random.default_rng(0)
    older = torch.as_tensor(rng.uniform(-0.9, 0.9, size=(w - 1, d)), dtype=torch.float32)
    task.low.history[0, :-1] = older               # env 0: another past, env 1 keeps the rest latents
    obs = task.observe()
    assert np.allclose(obs[:, 6:].reshape(2, w, d), task.low.history.numpy())
    assert not np.allclose(obs[0], obs[1])         # the last latent alone would not tell them apart
    task.low.history[0, :-1] = task.low.history[1, :-1]
    task.low.history[0, 0] = older[0]              # only the oldest latent of the window differs
    assert not np.allclose(task.observe()[0], task.observe()[1])
    task.low.history[0, :-1] = older
    task.step(np.repeat(rng.uniform(-0.9, 0.9, size=(1, d)).astype(np.float32), 2, axis=0))
    assert not np.allclose(task.low.velocity[0], task.low.velocity[1])   # the older latents drive the motion
