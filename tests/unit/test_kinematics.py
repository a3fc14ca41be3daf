"""HumanoidKinematics against MuJoCo's own mj_kinematics (float64, max error < 1e-4 m)."""
import mujoco
import numpy as np
import pytest
import torch

from lsp_core.body import humanoid
from lsp_core.body.kinematics import HumanoidKinematics, matrix_to_quat, quat_to_matrix


def mujoco_bodies(qpos: np.ndarray, names):
    model = humanoid.floor_model()
    data = mujoco.MjData(model)
    ids = [model.body(humanoid.WALKER_PREFIX + n).id for n in names]
    pos, rot = [], []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pos.append(data.xpos[ids].copy())
        rot.append(data.xmat[ids].reshape(-1, 3, 3).copy())
    return np.array(pos), np.array(rot)


def random_qpos(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = np.zeros((n, humanoid.NQ))
    q[:, :3] = rng.normal(size=(n, 3))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(-np.pi, np.pi, size=(n, humanoid.NUM_HINGES))
    return q


def test_body_names_are_walker_bodies_in_model_order():
    kin = HumanoidKinematics()
    assert kin.body_names == humanoid.walker_body_names()
    assert kin.body_names[0] == "root" and len(kin.body_names) == 32
    assert len(kin.hinged_bodies) == 28


def test_fk_matches_mujoco_on_random_poses():
    kin = HumanoidKinematics()
    qpos = random_qpos(64)
    ref_pos, ref_rot = mujoco_bodies(qpos, kin.body_names)
    pos, rot = kin.forward(torch.tensor(qpos))
    pos_err = np.abs(pos.numpy() - ref_pos).max()
    rot_err = np.abs(rot.numpy() - ref_rot).max()
    print(f"random poses: max position error {pos_err:.2e} m, max rotation-matrix error {rot_err:.2e}")
    assert pos.shape == (64, 32, 3) and rot.shape == (64, 32, 3, 3)
    assert pos_err < 1e-4 and rot_err < 1e-6


def test_fk_matches_mujoco_on_clip_poses(small_store):
    kin = HumanoidKinematics()
    qpos = np.concatenate([small_store.qpos(i) for i in small_store.ids()])
    ref_pos, _ = mujoco_bodies(qpos, kin.body_names)
    pos = kin.positions(torch.tensor(qpos)).numpy()
    err = np.abs(pos - ref_pos).max()
    print(f"clip poses ({len(qpos)} frames): max position error {err:.2e} m")
    assert err < 1e-4


def test_fk_batched_shapes_and_float32():
    kin = HumanoidKinematics()
    qpos = torch.tensor(random_qpos(6), dtype=torch.float32).reshape(2, 3, 63)
    pos = kin.positions(qpos)
    assert pos.shape == (2, 3, 32, 3) and pos.dtype == torch.float32
    ref = kin.positions(qpos.double().reshape(6, 63)).reshape(2, 3, 32, 3)
    assert torch.allclose(pos.double(), ref, atol=1e-4)


def test_fk_is_differentiable():
    kin = HumanoidKinematics()
    qpos = torch.tensor(random_qpos(2), requires_grad=True)
    kin.positions(qpos)[..., 5, 2].sum().backward()  # height of the left foot
    grad = qpos.grad
    assert torch.isfinite(grad).all()
    assert grad[:, 2].abs().min() > 0.99  # d foot_z / d root_z == 1
    # the left knee moves the left foot; the right knee does not
    lknee = 7 + humanoid.hinge_names().index("ltibiarx")
    rknee = 7 + humanoid.hinge_names().index("rtibiarx")
    assert grad[:, lknee].abs().min() > 0 and grad[:, rknee].abs().max() == 0


def test_fk_rejects_wrong_shape():
    with pytest.raises(ValueError, match="63"):
        HumanoidKinematics().positions(torch.zeros(4, 62))


def test_quaternion_matrix_round_trip():
    quat = torch.tensor(random_qpos(100, seed=3)[:, 3:7])
    back = matrix_to_quat(quat_to_matrix(quat))
    same = torch.minimum((back - quat).abs().amax(-1), (back + quat).abs().amax(-1))
    assert same.max() < 1e-9
    # against MuJoCo's own conversion
    for q in quat[:5].numpy():
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        assert np.allclose(mat.reshape(3, 3), quat_to_matrix(torch.tensor(q)).numpy(), atol=1e-12)


def test_standing_qpos_is_upright_with_feet_near_the_floor():
    kin = HumanoidKinematics()
    pos = kin.positions(torch.tensor(humanoid.standing_qpos()))
    names = kin.body_names
    head_z = pos[names.index("head"), 2].item()
    foot_z = min(pos[names.index("lfoot"), 2].item(), pos[names.index("rfoot"), 2].item())
    assert head_z > 1.5 and -0.05 < foot_z < 0.25
