"""Long-horizon tracking references (lsp_core.lowlevel.continuations): clips continued by the prior, decoded by the
VAE, moved to start where the clip ends."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core.lowlevel.continuations import (ContinuationConfig, _seam_aligned, generate_continuations,
                                             load_continuations, save_continuations)

torch.set_num_threads(1)


def test_seam_alignment_by_hand():
    """The decoded frames after the seam are shifted by the real - decoded gap at the clip's last frame: X/Y fully,
    height and hinges faded out over blend_steps; a hinge gap of 2 pi - 0.1 counts as -0.1."""
    decoded = np.zeros((6, 63))
    decoded[:, 0] = np.arange(6)                   # root x walks 1 m per frame
    decoded[:, 2] = 0.8
    decoded[:, 7] = 0.0
    real_last = np.zeros(63)
    real_last[0], real_last[2], real_last[7] = 10.0, 0.9, 2 * np.pi - 0.1
    cont = _seam_aligned(decoded, real_last, seam=3, blend_steps=2)
    np.testing.assert_allclose(cont[:, 0], [11.0, 12.0, 13.0])            # decoded frame 2 (x = 2) lands on x = 10
    np.testing.assert_allclose(cont[:, 2], [0.9, 0.85, 0.8])
    np.testing.assert_allclose(cont[:, 7], [-0.1, -0.05, 0.0], atol=1e-12)


def test_config_refuses_bad_values():
    for bad in ({"per_clip": 0}, {"horizon_steps": 1.5}, {"temperature": float("nan")}, {"split": "test"}):
        with pytest.raises(ValueError, match="ContinuationConfig"):
            ContinuationConfig(**bad)


def test_generated_continuations_start_where_the_clip_ends_and_round_trip(tiny_models, small_store, tmp_path):
    run, vae, prior = tiny_models
    store = small_store.with_latents(run)
    cfg = ContinuationConfig(per_clip=2, horizon_steps=40, seed=3)
    cont = generate_continuations(vae, prior, store, cfg, log=lambda m: None)
    ids = store.ids()
    assert cont.sources == [c for c in ids for _ in range(2)]
    for source, qpos, z in zip(cont.sources, cont.qpos, cont.z):
        assert qpos.shape == (40, 63) and z.shape == (40, 32) and np.abs(z).max() < 1.0
        last = store.qpos(source)[-1]
        step = np.linalg.norm(qpos[0, :2] - last[:2])
        assert step < 0.15, (source, step)          # one frame's root travel (at most ~4.5 m/s x 0.03 s) plus slack
        assert abs(qpos[0, 2] - last[2]) < 0.05
    assert not np.allclose(cont.z[0], cont.z[1])   # two samples of one clip differ
    path = save_continuations(tmp_path / "c.npz", cont)
    back = load_continuations(path)
    assert back.sources == cont.sources and back.config["horizon_steps"] == 40
    for a, b in zip(back.qpos, cont.qpos):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_prior_latent_horizon_starts_at_each_clips_end_and_zero_action_falls(tiny_models, small_store, tmp_path):
    """From each clip's end under prior latents: with every actuator at 0 the walker falls within 2 s (measured: all 8
    fall, 19 steps on average; the open-loop reference controller 20.4)."""
    from lsp_core.lowlevel import evaluate
    from lsp_core.lowlevel.horizon import HorizonConfig, PriorLatentHorizon

    run, vae, prior = tiny_models
    cont = generate_continuations(vae, prior, small_store.with_latents(run),
                                  ContinuationConfig(horizon_steps=90, seed=1), log=lambda m: None)
    path = save_continuations(tmp_path / "c.npz", cont)
    horizon = PriorLatentHorizon(HorizonConfig(episodes=8, horizon_steps=90, upright_at=30, split="all"),
                                 str(small_store.path), str(path), use_latents=True, vae_run=str(run))
    assert all(frame == horizon.env.task.seams[horizon.env.task.clip_ids.index(c)] - 1 for c, frame in horizon.starts)
    zero = horizon.run(evaluate.zero_action)
    assert zero["episodes"] == 8 and zero["horizon_steps"] == 90
    assert zero["fall_fraction"] >= 0.75 and zero["mean_steps_before_fall"] < 66
    assert zero["upright_fraction_at_30"] >= 1.0 - zero["fall_fraction"]      # still up at the cap: up at 30
