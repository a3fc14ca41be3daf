"""CMU exponential-map import (lsp_core.mocap.expmap) against the AMC route on the same recordings.

References: MuJoCo's own Euler / axis-angle conversions, the 20 CMU ASF files, and the 58
exp-map files that are the same recordings as AMC files in ``cmu_amc/`` (mocap README, section 2).
"""
from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from lsp_core.mocap import amc, expmap

# (exp-map file under cmu_expmap/, AMC clip, exp-map frame of AMC frame 1): README section 2 table
# and, for the cropped AMC copies, the "Renumbered files" list of section 1.
_WALK_EXTRA_TEST = ["35_07", "35_08", "35_09", "35_10", "35_11", "35_12", "35_13", "35_14", "35_15", "35_16",
                    "35_28", "35_29", "35_30", "35_31", "35_32", "35_33", "35_34"]
_CROPPED_START = {"10_04": 98, "32_01": 120, "32_02": 120, "38_02": 50, "39_08": 30, "39_12": 30, "55_04": 150,
                  "35_09": 10, "35_10": 10, "35_11": 16, "35_12": 20, "35_13": 80, "35_30": 160}
PAIRS = (
    [(f"train/walking/walking_{i}", c) for i, c in zip(range(1, 6), ["02_01", "05_01", "06_01", "07_01", "07_02"])]
    + [("test/walking/walking_1", "35_01")]
    + [(f"train/walking_extra/walking_{i}", c) for i, c in zip(range(13, 19), ["08_02", "08_03", "08_08", "08_09", "08_10",
                                                                               "10_04"])]
    + [(f"train/walking_extra/walking_{i}", c) for i, c in zip(range(24, 37), ["29_01", "32_01", "32_02", "16_15", "16_16",
                                                                               "16_21", "16_22", "16_31", "16_32", "16_47",
                                                                               "16_58", "38_01", "38_02"])]
    + [(f"train/walking_extra/walking_{i}", c) for i, c in zip(range(37, 43), ["39_03", "39_04", "39_06", "39_07", "39_08",
                                                                               "39_09"])]
    + [(f"train/walking_extra/walking_{i}", c) for i, c in zip(range(44, 48), ["39_12", "39_13", "39_14", "43_01"])]
    + [("train/walking_extra/walking_51", "49_01"), ("train/walking_extra/walking_52", "55_04")]
    + [(f"test/walking_extra/walking_{i}", c) for i, c in zip(range(7, 24), _WALK_EXTRA_TEST)]
    + [("test/running/running_1", "16_35"), ("train/running/running_2", "16_36"),
       ("test/jumping/jumping_1", "49_02"), ("train/jumping/jumping_2", "49_03")]
)
# Pairs compared after the full conversion to V2020 qpos (both routes through amc_values_to_qpos):
# walks, turns (16_21, 29_01 with its root through rx = 90°), a root starting at rx = -182° (32_01),
# a wrist beyond -90° (39_13), runs and jumps.
QPOS_PAIRS = ["02_01", "05_01", "07_01", "35_01", "08_02", "10_04", "29_01", "32_01", "16_21", "39_13",
              "43_01", "35_13", "16_35", "16_36", "49_03"]


@pytest.fixture(scope="module")
def data(mocap_dir) -> Path:
    """The mocap folder (conftest: env LSP_DATA), with its cmu_expmap/ and cmu_amc/ folders."""
    if not (mocap_dir / "cmu_expmap").is_dir() or not (mocap_dir / "cmu_amc").is_dir():
        pytest.skip(f"{mocap_dir} has no cmu_expmap/ and cmu_amc/ folders")
    return mocap_dir


def _aligned_values(mocap_dir: Path, expmap_file: str, clip: str) -> tuple[np.ndarray, np.ndarray]:
    """(exp-map frame values, AMC frame values) over the frames both files hold: [N, 62] each."""
    from dm_control.suite.utils import parse_amc

    rows = expmap.read_expmap_rows(mocap_dir / "cmu_expmap" / f"{expmap_file}.txt")
    from_expmap = np.stack(expmap.expmap_frame_values(rows))
    from_amc = np.stack(parse_amc.parse(str(mocap_dir / "cmu_amc" / f"{clip}.amc")))
    start = _CROPPED_START.get(clip, 1) - 1
    num = min(len(from_expmap) - start, len(from_amc))
    return from_expmap[start:start + num], from_amc[:num]


def _angle_diff(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    return np.abs((a - b + period / 2) % period - period / 2)


def test_builtin_skeleton_matches_every_cmu_asf(data):
    builtin = expmap.cmu_skeleton()
    asf_files = sorted((data / "cmu_amc").glob("*.asf"))
    assert len(asf_files) >= 20
    for path in asf_files:
        skeleton = expmap.read_asf(path)
        assert skeleton.children == builtin.children, path.name
        assert skeleton.dofs == builtin.dofs, path.name
        for bone, axis in builtin.axis_deg.items():
            np.testing.assert_allclose(skeleton.axis_deg[bone], axis, atol=1e-9, err_msg=f"{path.name} {bone}")


def test_block_layout_is_depth_first_with_end_sites():
    layout = expmap.cmu_skeleton().block_layout()
    assert len(layout) == expmap.EXPMAP_BLOCKS
    expected = {0: "root", 1: "lhipjoint", 2: "lfemur", 5: "ltoes", 6: None, 7: "rhipjoint", 8: "rfemur", 12: None,
                13: "lowerback", 18: "head", 19: None, 20: "lclavicle", 25: "lfingers", 26: None, 27: "lthumb", 28: None,
                29: "rclavicle", 36: "rthumb", 37: None}
    for index, name in expected.items():
        assert layout[index] == name, index


def test_rotation_helpers_match_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(50):
        euler = rng.uniform(-np.pi, np.pi, 3) * np.array([1.0, 0.5, 1.0])
        quat, mat = np.zeros(4), np.zeros(9)
        mujoco.mju_euler2Quat(quat, euler, "XYZ")  # extrinsic x, y, z: Rz·Ry·Rx
        mujoco.mju_quat2Mat(mat, quat)
        np.testing.assert_allclose(expmap._euler_matrix(*euler), mat.reshape(3, 3), atol=1e-12)
        np.testing.assert_allclose(expmap.matrix_to_euler_zyx(mat.reshape(3, 3)), euler, atol=1e-9)
        other = expmap.other_euler_branch(euler[None], middle=1)[0]
        np.testing.assert_allclose(expmap._euler_matrix(*other), mat.reshape(3, 3), atol=1e-12)
        v = rng.normal(size=3)
        mujoco.mju_axisAngle2Quat(quat, v / np.linalg.norm(v), np.linalg.norm(v))
        mujoco.mju_quat2Mat(mat, quat)
        np.testing.assert_allclose(expmap.expmap_to_matrix(v), mat.reshape(3, 3), atol=1e-12)


def test_root_block_is_composed_z_x_y(data):
    """The root block is log((Rz·Rx·Ry)ᵀ) of the AMC root angles; the README's Z-Y-X is off by degrees."""
    from dm_control.suite.utils import parse_amc

    rows = expmap.read_expmap_rows(data / "cmu_expmap/train/walking_extra/walking_25.txt")[119:]
    angles = np.deg2rad(np.stack(parse_amc.parse(str(data / "cmu_amc/32_01.amc")))[:, 3:6])
    stored = expmap.expmap_to_matrix(rows[:len(angles), 3:6])
    zero = np.zeros(len(angles))
    rx, ry, rz = (expmap._euler_matrix(*a) for a in ((angles[:, 0], zero, zero), (zero, angles[:, 1], zero),
                                                     (zero, zero, angles[:, 2])))
    zxy_error = np.abs(np.swapaxes(rz @ rx @ ry, -1, -2) - stored).max()
    zyx_error = np.abs(np.swapaxes(rz @ ry @ rx, -1, -2) - stored).max()
    print(f"root block vs AMC (32_01), largest matrix-entry error: Z-X-Y {zxy_error:.1e}, Z-Y-X {zyx_error:.2f}")
    assert zxy_error < 1e-5 < 0.1 < zyx_error


def test_all_58_pairs_agree_in_amc_angles(data):
    """Frame by frame, decoded Euler angles equal the AMC file's to its print precision.

    AMC prints 6 significant digits (rounding <= 5e-4 deg = 8.7e-6 rad for |angle| >= 100°); the
    exp-map files 9. Threshold 5e-5 rad (5x margin) for every angle of every frame; positions to 1e-4
    ASF units (AMC rounds them to 5e-5).
    """
    assert len(PAIRS) == 58
    worst = []
    for expmap_file, clip in PAIRS:
        from_expmap, from_amc = _aligned_values(data, expmap_file, clip)
        assert len(from_amc) > 150, clip
        np.testing.assert_allclose(from_expmap[:, :3], from_amc[:, :3], atol=1e-4, err_msg=clip)
        worst.append(np.deg2rad(_angle_diff(from_expmap[:, 3:], from_amc[:, 3:], 360.0)).max())
    print(f"58 pairs, AMC angles: worst per pair median {np.median(worst):.2e} rad, max {np.max(worst):.2e} rad")
    assert max(worst) < 5e-5


def test_paired_clips_agree_as_v2020_qpos(data):
    """Both routes through the full conversion: per-pair median and max hinge difference (rad, mod 2pi)."""
    by_clip = {clip: f for f, clip in PAIRS}
    medians, maxima, root_errors = [], [], []
    for clip in QPOS_PAIRS:
        from_expmap, from_amc = _aligned_values(data, by_clip[clip], clip)
        q_expmap = amc.amc_values_to_qpos(list(from_expmap), amc.AMC_FPS, name=clip)
        q_amc = amc.amc_values_to_qpos(list(from_amc), amc.AMC_FPS, name=clip)
        assert q_expmap.shape == q_amc.shape, clip
        hinge = _angle_diff(q_expmap[:, 7:], q_amc[:, 7:], 2 * np.pi)
        medians.append(np.median(hinge))
        maxima.append(hinge.max())
        dot = np.clip(np.abs(np.sum(q_expmap[:, 3:7] * q_amc[:, 3:7], axis=1)), 0.0, 1.0)
        root_errors.append(max(2 * np.arccos(dot).max(), np.abs(q_expmap[:, :3] - q_amc[:, :3]).max()))
        print(f"{by_clip[clip]} vs {clip}: hinges median {medians[-1]:.1e} max {maxima[-1]:.1e} rad; "
              f"root {root_errors[-1]:.1e}")
    print(f"{len(QPOS_PAIRS)} pairs as qpos: median {np.median(medians):.1e} rad, max {np.max(maxima):.1e} rad, "
          f"root rotation/position max {np.max(root_errors):.1e}")
    assert len(QPOS_PAIRS) >= 10
    assert np.median(medians) < 1e-5 and np.max(maxima) < 5e-5
    assert np.max(root_errors) < 1e-4  # rad for the root rotation, m for the root position


def test_load_expmap_whole_file(data):
    qpos = expmap.load_expmap(data / "cmu_expmap/train/walking/walking_1.txt",
                              asf_path=data / "cmu_amc/02.asf")
    reference = amc.load_amc(data / "cmu_amc/02_01.amc")
    assert qpos.shape == reference.shape == (96, 63)  # 343 frames at 120 Hz -> 2.85 s at 0.03 s
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-9)
    assert np.abs(_angle_diff(qpos[:, 7:], reference[:, 7:], 2 * np.pi)).max() < 5e-5


@pytest.mark.parametrize("expmap_file", ["test/walking_extra/walking_6", "train/walking_extra/walking_22",
                                         "train/walking_extra/walking_48", "train/running/running_3"])
def test_unpaired_clips_move_the_way_they_face(data, expmap_file):
    """Clips with no AMC copy: the root's Euler branch (module docstring) must give a heading that
    matches the direction of travel (a wrong branch mirrors it: walking_22 starts at rx = -167°,
    walking_48 turns to ry = -83°; both fail with the other branch)."""
    import mujoco

    from lsp_core.body import humanoid

    qpos = expmap.load_expmap(data / "cmu_expmap" / f"{expmap_file}.txt")[::3]
    model = humanoid.floor_model()
    state = mujoco.MjData(model)
    left, right = model.body("walker/lfemur").id, model.body("walker/rfemur").id
    facing = []
    for q in qpos:
        state.qpos[:] = q
        mujoco.mj_kinematics(model, state)
        hips = state.xpos[left, :2] - state.xpos[right, :2]
        facing.append([hips[1], -hips[0]])  # right-to-left hip axis turned by -90°: forward
    facing, travel = np.array(facing)[:-1], np.diff(qpos[:, :2], axis=0)
    moving = np.linalg.norm(travel, axis=1) > 0.5 * 3 * amc.CONTROL_DT_S  # faster than 0.5 m/s
    cos = np.sum(facing * travel, 1)[moving] / np.linalg.norm(facing[moving], axis=1) / np.linalg.norm(travel[moving], axis=1)
    assert moving.mean() > 0.5 and np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 20.0


def _copy_lines(data: Path, tmp_path: Path, edit) -> Path:
    lines = (data / "cmu_expmap/train/walking/walking_1.txt").read_text().splitlines()
    path = tmp_path / "clip.txt"
    path.write_text("\n".join(edit(lines)) + "\n")
    return path


@pytest.mark.parametrize("edit, reason", [
    (lambda lines: lines[:-1] + [lines[-1][:len(lines[-1]) // 2]], "truncated or corrupt: line 344 has"),
    (lambda lines: lines[:10] + [lines[10].replace(",", ",x", 1)] + lines[11:], "line 11 is not comma-separated numbers"),
    (lambda lines: lines[:5] + [lines[5].replace(",", ",nan,", 1).rsplit(",", 1)[0]] + lines[6:],
     "non-finite values on line 6"),
    (lambda lines: lines[:2], "too short"),
    (lambda lines: lines[:40], "too short"),
    (lambda lines: [], "too short"),
])
def test_bad_files_raise_clip_import_error(data, tmp_path, edit, reason):
    path = _copy_lines(data, tmp_path, edit)
    with pytest.raises(amc.ClipImportError) as info:
        expmap.load_expmap(path)
    assert str(path) in str(info.value) and reason in info.value.reason


def test_missing_file_and_bad_asf_raise_clip_import_error(tmp_path, data):
    with pytest.raises(amc.ClipImportError, match="unreadable exp-map file"):
        expmap.load_expmap(tmp_path / "absent.txt")
    bad_asf = tmp_path / "bad.asf"
    bad_asf.write_text(":bonedata\n begin\n name lfemur\n end\n:hierarchy\n begin\n root lfemur\n end\n")
    with pytest.raises(amc.ClipImportError, match="bad.asf.*axis"):
        expmap.load_expmap(data / "cmu_expmap/train/walking/walking_1.txt", asf_path=bad_asf)
    small_asf = tmp_path / "small.asf"  # a valid ASF whose skeleton is not the 38-block CMU one
    small_asf.write_text(":bonedata\n begin\n name lfemur\n axis 0 0 20 XYZ\n dof rx ry rz\n end\n"
                         ":hierarchy\n begin\n root lfemur\n end\n")
    with pytest.raises(amc.ClipImportError, match="walking_1.txt.*small.asf does not fit the exp-map layout"):
        expmap.load_expmap(data / "cmu_expmap/train/walking/walking_1.txt", asf_path=small_asf)
