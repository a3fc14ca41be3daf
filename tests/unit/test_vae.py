"""The convolutional VAE, its App. C.1 loss and its trainer (paper Section 2.2, App. C.1)."""
import math
import shutil

import numpy as np
import pytest
import torch

from lsp_core.body import features as feats
from lsp_core.mocap import ClipStore
from lsp_core.mocap.importer import import_clips
from lsp_core.models.vae import VAE, VAEConfig, kl_to_standard_normal, load_vae
from lsp_core.runio import load_torch, save_torch
from lsp_core.training import vae_loss
from lsp_core.training.data import WindowSampler
from lsp_core.training.vae_trainer import (TrainingDiverged, VAETrainConfig, evaluate_vae_windows, feature_clips,
                                           train_vae)

torch.set_num_threads(1)
CLIPS = [f"07_{i:02d}" for i in range(1, 12)] + [f"08_{i:02d}" for i in range(1, 12)]  # walks: 19 train, 3 valid


@pytest.fixture(scope="module")
def store(tmp_path_factory, amc_dir):
    root = tmp_path_factory.mktemp("store")
    import_clips([amc_dir / f"{c}.amc" for c in CLIPS], root, log=lambda m: None, progress=False)
    s = ClipStore(root)
    assert s.ids(split="train") and s.ids(split="valid"), "fixture needs clips in both splits"
    return s


def test_vae_shapes_and_encoder_window():
    """One latent per frame; the latent of frame t depends on frames t-6..t+6 only (kernel 3, 4 blocks)."""
    torch.manual_seed(0)
    vae = VAE(VAEConfig()).eval()
    x = torch.randn(2, 40, feats.NUM_FEATURES)
    mu, std = vae.encode(x)
    assert mu.shape == std.shape == (2, 40, 32) and (std > 0).all()
    assert vae.decode(torch.tanh(mu)).shape == x.shape
    changed = x.clone()
    changed[:, 20] += 1.0
    moved = (vae.encode(changed)[0] - mu).abs().amax(dim=(0, 2)) > 0
    k = vae.cfg.encoder_half_width
    assert k == 6 and moved[20 - k:21 + k].all() and not moved[: 20 - k].any() and not moved[21 + k:].any()


def test_vae_rejects_wrong_feature_size():
    with pytest.raises(ValueError, match=r"features must have shape \[B, T, 177\]"):
        VAE(VAEConfig()).encode(torch.zeros(1, 5, 170))


def test_kl_matches_torch_distributions():
    mu, std = torch.tensor([0.3, -1.2]), torch.tensor([0.5, 2.0])
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu, std), torch.distributions.Normal(0.0, 1.0))
    assert torch.allclose(kl_to_standard_normal(mu, std), ref)


def test_rotation_angle_of_known_rotations():
    theta = torch.tensor([0.0, 0.3, 1.2, 3.0])
    c, s = torch.cos(theta), torch.sin(theta)
    rz = torch.zeros(4, 3, 3)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    angle = vae_loss.rotation_angle(torch.eye(3).expand(4, 3, 3), rz)
    assert torch.allclose(angle, theta, atol=1e-5)


def _pose(store):
    x = torch.as_tensor(store.features(store.ids()[0])[:10], dtype=torch.float64)[None]
    return feats.features_to_pose_torch(x)


def test_reconstruction_loss_perfect_is_minus_095(store):
    pos, rot = _pose(store)
    terms = vae_loss.reconstruction_terms(pos, rot, pos, rot)
    assert torch.allclose(terms["loss"], torch.full_like(terms["loss"], -0.5 * (1 + 0.1 + 0.15 + 0.65)))


@pytest.mark.parametrize("form,d_jpos_of", [("element_mean", lambda d: d / 3), ("body_sum", lambda d: d)])
def test_reconstruction_loss_translation_hand_computed(store, form, d_jpos_of):
    """Every body moved 2 cm along x: d_jpos = 0.02 / 3 as a mean over xyz entries (0.02 summed per body),
    d_jrot = 0, r_bq = 1, r_root and r_app by hand."""
    pos, rot = _pose(store)
    d = 0.02
    shifted = pos + torch.tensor([d, 0.0, 0.0], dtype=pos.dtype)
    terms = vae_loss.reconstruction_terms(shifted, rot, pos, rot, form=form)
    expected = -0.5 * (1 - d_jpos_of(d) / 0.6 + 0.1 * math.exp(-10 * d * d) + 0.15 * math.exp(-40 * 5 * d * d) + 0.65)
    assert torch.allclose(terms["loss"], torch.full_like(terms["loss"], expected), atol=1e-9)


def test_element_mean_d_jrot_is_the_mean_over_the_features_rotation_entries(store):
    """One 6D entry of one body off by 0.29 in the decoded features: d_jrot = 0.29 / (29 x 6)."""
    x = torch.as_tensor(store.features(store.ids()[0])[:10], dtype=torch.float64)[None]
    recon = x.clone()
    recon[..., feats.LOCAL_ROT.start + 4] += 0.29
    pos, rot = feats.features_to_pose_torch(recon)
    ref_pos, ref_rot = feats.features_to_pose_torch(x)
    terms = vae_loss.reconstruction_terms(pos, rot, ref_pos, ref_rot, six=vae_loss.rotation_columns(recon),
                                          ref_six=vae_loss.rotation_columns(x))
    assert torch.allclose(terms["d_jrot"], torch.full_like(terms["d_jrot"], 0.29 / 174), atol=1e-12)


def test_r_bq_uses_the_rewards_half_angle_distance():
    """The VAE's bounded rotation distance equals the reward's bounded_quat_dist of the same rotations, and is half
    the rotation angle; the body_sum form keeps the full angle."""
    from lsp_core.body.kinematics import matrix_to_quat
    from lsp_core.envs.rewards import bounded_quat_dist

    gen = torch.Generator().manual_seed(3)
    a = feats.rot_from_6d(torch.randn(64, 6, generator=gen, dtype=torch.float64))
    b = feats.rot_from_6d(torch.randn(64, 6, generator=gen, dtype=torch.float64))
    ours = vae_loss.bounded_rotation_distance(a, b)
    reward = bounded_quat_dist(matrix_to_quat(a).numpy(), matrix_to_quat(b).numpy())
    assert np.allclose(ours.numpy(), reward, atol=1e-6)
    assert torch.allclose(ours, 0.5 * vae_loss.rotation_angle(a, b))
    # one body turned by 0.6 rad: r_bq = exp(-2 0.3^2) (element_mean) vs exp(-2 0.6^2) (body_sum)
    x = torch.zeros(1, 1, 32, 3, dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64).expand(1, 1, 32, 3, 3).clone()
    turned = rot.clone()
    c, s = math.cos(0.6), math.sin(0.6)
    turned[0, 0, 5] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    half = vae_loss.reconstruction_terms(x, turned, x, rot)["r_bq"]
    full = vae_loss.reconstruction_terms(x, turned, x, rot, form="body_sum")["r_bq"]
    assert float(half) == pytest.approx(math.exp(-2 * 0.09)) and float(full) == pytest.approx(math.exp(-2 * 0.36))


def test_kinematic_loss_matches_qpos_forward_kinematics(store):
    """The feature path of the loss sees the same world positions as FK of the stored qpos (up to X/Y origin)."""
    cid = store.ids()[0]
    pos, _ = feats.features_to_pose_torch(torch.as_tensor(store.features(cid)[:20], dtype=torch.float64))
    qpos = torch.as_tensor(store.qpos(cid)[:20])
    fk = feats.kinematics().positions(qpos)
    fk = fk - torch.cat([qpos[0, :2], torch.zeros(1, dtype=qpos.dtype)])  # features integrate X/Y from 0
    assert torch.allclose(pos, fk, atol=1e-4)


def _cfg(**kw):
    base = dict(window=32, batch_size=8, steps=10, log_every=5, checkpoint_every=5, lr=1e-3)
    base.update(kw)
    return VAETrainConfig(**base)


def test_short_training_lowers_heldout_loss(store, tmp_path):
    mean, std = store.feature_stats
    valid = WindowSampler(feature_clips(store, "valid"), 32, 16).fixed_windows()
    torch.manual_seed(0)
    before = evaluate_vae_windows(VAE(VAEConfig(), mean, std), valid, 0.2)
    train_vae(tmp_path, store, VAEConfig(), _cfg(steps=100, batch_size=16, log_every=50), progress=False, log=lambda m: None)
    after = evaluate_vae_windows(load_vae(tmp_path), valid, 0.2)
    print({k: (before[k], after[k]) for k in before})
    assert after["vae_valid/loss"] < before["vae_valid/loss"] - 0.1, (before, after)
    assert after["vae_valid/joint_error_ref_root_cm"] < 0.5 * before["vae_valid/joint_error_ref_root_cm"]


def test_resume_reproduces_an_uninterrupted_run(store, tmp_path):
    train_vae(tmp_path / "a", store, VAEConfig(), _cfg(steps=10), progress=False, log=lambda m: None)
    train_vae(tmp_path / "b", store, VAEConfig(), _cfg(steps=5), progress=False, log=lambda m: None)
    train_vae(tmp_path / "b", store, VAEConfig(), _cfg(steps=10), progress=False, log=lambda m: None)
    a, b = load_torch(tmp_path / "a" / "vae.pt"), load_torch(tmp_path / "b" / "vae.pt")
    assert b["num_steps"] == 10
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key


def test_nan_loss_stops_training_and_keeps_last_good_checkpoint(store, tmp_path):
    train_vae(tmp_path, store, VAEConfig(), _cfg(steps=5), progress=False, log=lambda m: None)
    good = load_torch(tmp_path / "vae.pt")
    bad_root = tmp_path / "bad_store"
    shutil.copytree(store.path, bad_root)
    for cid in store.ids(split="train"):
        with np.load(bad_root / "clips" / f"{cid}.npz") as f:
            qpos, x = f["qpos"], f["features"]
        np.savez(bad_root / "clips" / f"{cid}.npz", qpos=qpos, features=np.full_like(x, np.nan))
    with pytest.raises(TrainingDiverged, match=r"at step 5 on batch \[.+@\d+"):
        train_vae(tmp_path, ClipStore(bad_root), VAEConfig(), _cfg(steps=10), progress=False, log=lambda m: None)
    kept = load_torch(tmp_path / "vae.pt")
    assert kept["num_steps"] == 5 and all(torch.equal(good["model"][k], kept["model"][k]) for k in good["model"])


def test_checkpoint_with_other_layout_or_latent_size_is_refused(store, tmp_path):
    train_vae(tmp_path, store, VAEConfig(), _cfg(steps=1), progress=False, log=lambda m: None)
    with pytest.raises(ValueError, match="latent size 32, but the config asks for 16"):
        load_vae(tmp_path, expect_latent_dim=16)
    with pytest.raises(ValueError, match="latent size 32, but the config asks for 16"):
        train_vae(tmp_path, store, VAEConfig(latent_dim=16), _cfg(steps=2), progress=False, log=lambda m: None)
    with pytest.raises(ValueError, match="has config .*'channels': 64.* but this run asks for .*'channels': 32"):
        train_vae(tmp_path, store, VAEConfig(channels=32), _cfg(steps=2), progress=False, log=lambda m: None)
    ckpt = load_torch(tmp_path / "vae.pt")
    ckpt["feature_layout"] = ckpt["feature_layout"][:-6]
    save_torch(tmp_path / "vae.pt", ckpt)
    with pytest.raises(ValueError, match="feature layout 171 features .* but lsp_core.body.features has 177"):
        load_vae(tmp_path)


def test_foot_skating_hand_computed():
    """Left toe slides along the floor at 0.3 m/s; the right toe is lifted 0.5 m: skating = 30 cm/s."""
    from lsp_core.training.eval import foot_skating

    names = feats.kinematics().body_names
    t = torch.arange(20, dtype=torch.float64) * feats.DT_S
    pos = torch.zeros(1, 20, len(names), 3, dtype=torch.float64)
    pos[0, :, names.index("ltoes"), 0] = 0.3 * t
    pos[0, :, names.index("rtoes"), 2] = 0.5
    assert foot_skating(pos) == pytest.approx(30.0)
    pos[0, :, names.index("ltoes"), 0] = 0.0
    assert foot_skating(pos) == pytest.approx(0.0)
