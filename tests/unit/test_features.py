"""Features (paper App. A) -> qpos round trip, documented layout, windowed dataset."""
import numpy as np
import torch

from lsp_core.body import features as F
from lsp_core.mocap.windows import WindowDataset, make_loader


def wrapped(a):
    return np.abs(np.angle(np.exp(1j * a)))


def test_layout_is_documented():
    names = F.feature_names()
    assert len(names) == F.NUM_FEATURES == 177
    assert names[:3] == ["root_vx", "root_vy", "root_z"]
    assert names[F.LOCAL_ROT.start].startswith(F.hinged_body_names()[0])


def test_features_round_trip_on_real_clips(small_store):
    worst_hinge, worst_pos = 0.0, 0.0
    kin = F.kinematics()
    for clip_id in small_store.ids():
        qpos = small_store.qpos(clip_id)
        back = F.features_to_qpos(F.qpos_to_features(qpos), start_xy=qpos[0, :2])
        assert np.abs(back[:, :3] - qpos[:, :3]).max() < 1e-9
        assert np.abs(np.abs((back[:, 3:7] * qpos[:, 3:7]).sum(1)) - 1).max() < 1e-9
        worst_hinge = max(worst_hinge, wrapped(back[:, 7:] - qpos[:, 7:]).max())
        pos = kin.positions(torch.tensor(qpos))
        worst_pos = max(worst_pos, (kin.positions(torch.tensor(back)) - pos).abs().max().item())
    print(f"round trip: max hinge error {worst_hinge:.2e} rad, max body position error {worst_pos:.2e} m")
    assert worst_hinge < 1e-6 and worst_pos < 1e-9


def test_root_velocity_feature_is_per_second_displacement(small_store):
    qpos = small_store.qpos("16_35")  # a run
    f = F.qpos_to_features(qpos)
    expected = (qpos[1:, :2] - qpos[:-1, :2]) / 0.03
    assert np.allclose(f[:-1, :2], expected)
    speed = np.linalg.norm(f[:, :2], axis=1).mean()
    assert 2.0 < speed < 6.0  # running speed in m/s


def test_pose_path_matches_fk_of_qpos(small_store):
    qpos = torch.tensor(small_store.qpos("16_17"))
    pos, rot = F.features_to_pose_torch(F.qpos_to_features_torch(qpos), qpos[0, :2])
    ref_pos, ref_rot = F.kinematics().forward(qpos)
    assert (pos - ref_pos).abs().max() < 1e-9 and (rot - ref_rot).abs().max() < 1e-9


def test_inverse_is_differentiable():
    feats = torch.randn(2, 5, F.NUM_FEATURES, dtype=torch.float64, requires_grad=True)
    pos, _ = F.features_to_pose_torch(feats)
    pos.sum().backward()
    assert torch.isfinite(feats.grad).all() and feats.grad.abs().sum() > 0


def test_store_keeps_features_and_stats(small_store):
    qpos = small_store.qpos("02_01")
    assert np.allclose(small_store.features("02_01"), F.qpos_to_features(qpos), atol=1e-5)
    mean, std = small_store.feature_stats
    assert mean.shape == std.shape == (F.NUM_FEATURES,) and (std > 0).all()
    train = np.concatenate([small_store.features(i) for i in small_store.ids(split="train")])
    assert np.allclose(mean, train.mean(0), atol=1e-4)


def test_window_dataset_pads_short_clips_with_mask(small_store):
    ds = WindowDataset(small_store, split=None, window=64, stride=32)
    lengths = {i: small_store.info(i)["frames"] for i in ds.ids}
    feats, mask = ds[0]
    assert feats.shape == (64, F.NUM_FEATURES) and mask.shape == (64,)
    short = [i for i, n in lengths.items() if n < 64]
    expected = sum(1 if n <= 64 else len(range(0, n - 64 + 1, 32)) + ((n - 64) % 32 != 0) for n in lengths.values())
    assert len(ds) == expected
    if short:
        idx = next(k for k, (c, _) in enumerate(ds._items) if ds.ids[c] == short[0])
        _, m = ds[idx]
        assert m.sum() == lengths[short[0]]
    batch, masks = next(iter(make_loader(ds, batch_size=4, seed=1)))
    assert batch.shape == (4, 64, F.NUM_FEATURES)
    raw = ds.denormalise(ds[0][0])
    clip = small_store.features(ds.ids[0])[:64]
    assert torch.allclose(raw, torch.tensor(clip), atol=1e-4)
