"""DeepMimic humanoid3d clips retargeted onto the V2020 walker (lsp_core.mocap.deepmimic).

References: MuJoCo's kinematics of the walker on the retargeted qpos, and an independent forward
kinematics of humanoid3d written here from its character file's joint offsets.
"""
from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from lsp_core.body import humanoid
from lsp_core.mocap import amc, deepmimic

# humanoid3d joint offsets from the parent joint (its character file, m), Y up, right side +Z.
H3D_OFFSETS = {"chest": (0, 0.236151, 0), "neck": (0, 0.223894, 0), "right_hip": (0, 0, 0.084887),
               "right_knee": (0, -0.421546, 0), "right_ankle": (0, -0.40987, 0), "right_shoulder": (-0.02405, 0.2435, 0.18311),
               "right_elbow": (0, -0.274788, 0), "right_wrist": (0, -0.258947, 0), "left_hip": (0, 0, -0.084887),
               "left_knee": (0, -0.421546, 0), "left_ankle": (0, -0.40987, 0), "left_shoulder": (-0.02405, 0.2435, -0.18311),
               "left_elbow": (0, -0.274788, 0), "left_wrist": (0, -0.258947, 0)}
H3D_PARENT = {"chest": "root", "neck": "chest", "right_hip": "root", "right_knee": "right_hip", "right_ankle": "right_knee",
              "right_shoulder": "chest", "right_elbow": "right_shoulder", "right_wrist": "right_elbow", "left_hip": "root",
              "left_knee": "left_hip", "left_ankle": "left_knee", "left_shoulder": "chest", "left_elbow": "left_shoulder",
              "left_wrist": "left_elbow"}
# (walker body, its child, humanoid3d joint, its child): the same bone on both skeletons.
BONES = {"left thigh": ("lfemur", "ltibia", "left_hip", "left_knee"),
         "left shin": ("ltibia", "lfoot", "left_knee", "left_ankle"),
         "right thigh": ("rfemur", "rtibia", "right_hip", "right_knee"),
         "right shin": ("rtibia", "rfoot", "right_knee", "right_ankle"),
         "left upper arm": ("lhumerus", "lradius", "left_shoulder", "left_elbow"),
         "left forearm": ("lradius", "lwrist", "left_elbow", "left_wrist"),
         "right upper arm": ("rhumerus", "rradius", "right_shoulder", "right_elbow"),
         "right forearm": ("rradius", "rwrist", "right_elbow", "right_wrist"),
         "hips (right to left)": ("rfemur", "lfemur", "right_hip", "left_hip")}


@pytest.fixture(scope="module")
def clips(mocap_dir):
    path = mocap_dir / "deepmimic"
    if not (path / "humanoid3d_walk.txt").exists():
        pytest.skip(f"no DeepMimic clips under {path}")
    return path


def _h3d_positions(frames: np.ndarray) -> dict[str, np.ndarray]:
    """humanoid3d joint positions [N, 3] in MuJoCo's Z-up world, from frames [N, 44]."""
    def quat(a):  # wxyz -> matrix via MuJoCo
        out = np.empty((len(a), 9))
        for i, q in enumerate(a):
            mujoco.mju_quat2Mat(out[i], q / np.linalg.norm(q))
        return out.reshape(-1, 3, 3)

    columns = {"root": 4, "chest": 8, "neck": 12, "right_hip": 16, "right_ankle": 21, "right_shoulder": 25, "left_hip": 30,
               "left_ankle": 35, "left_shoulder": 39}
    local = {name: quat(frames[:, c:c + 4]) for name, c in columns.items()}
    for name, c in {"right_knee": 20, "right_elbow": 29, "left_knee": 34, "left_elbow": 43}.items():
        zero = np.zeros(len(frames))
        local[name] = quat(np.stack([np.cos(frames[:, c] / 2), zero, zero, np.sin(frames[:, c] / 2)], 1))  # about local Z
    rot, pos = {"root": local["root"]}, {"root": frames[:, 1:4]}
    for name, parent in H3D_PARENT.items():
        pos[name] = pos[parent] + rot[parent] @ np.array(H3D_OFFSETS[name], dtype=float)
        rot[name] = rot[parent] @ local[name] if name in local else rot[parent]
    to_z_up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    return {name: p @ to_z_up.T for name, p in pos.items()}


def _walker_positions(qpos: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    model = humanoid.floor_model()
    data = mujoco.MjData(model)
    ids = {n: model.body(humanoid.WALKER_PREFIX + n).id for n in humanoid.walker_body_names()}
    out = np.empty((len(qpos), model.nbody, 3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        out[t] = data.xpos
    return out, ids


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_bones_point_where_humanoid3d_bones_point(clips):
    frames, _ = deepmimic.read_deepmimic(clips / "humanoid3d_long_walk1.txt")
    frames = frames[::8]  # 15 Hz is plenty here
    reference = _h3d_positions(frames)
    walker, ids = _walker_positions(deepmimic.retarget(deepmimic.split_frames(frames)))
    for bone, (body, child, joint, joint_child) in BONES.items():
        error = _angle_deg(walker[:, ids[child]] - walker[:, ids[body]], reference[joint_child] - reference[joint])
        print(f"{bone}: direction error median {np.median(error):.2f} max {error.max():.2f} deg")
        assert np.median(error) < 0.5 and error.max() < 2.0, bone


def test_rest_pose_stands_straight_with_level_feet():
    frame = np.zeros((2, deepmimic.FRAME_SIZE))
    frame[:, 2] = 0.9
    start = 0
    for _, size in deepmimic.FRAME_LAYOUT:
        frame[:, start] = 1.0 if size == 4 else frame[:, start]
        start += size
    qpos = deepmimic.retarget(deepmimic.split_frames(frame))[:1]
    walker, ids = _walker_positions(qpos)
    for top, bottom in (("lfemur", "lfoot"), ("rfemur", "rfoot"), ("lhumerus", "lwrist"), ("rhumerus", "rwrist")):
        assert _angle_deg(walker[0, ids[bottom]] - walker[0, ids[top]], np.array([0, 0, -1.0])) < 1.0, top
    assert _angle_deg(walker[0, ids["lfemur"]] - walker[0, ids["rfemur"]], np.array([0, 1.0, 0])) < 1.0  # facing +X
    model = humanoid.floor_model()
    data = mujoco.MjData(model)
    data.qpos[:] = qpos[0]
    mujoco.mj_kinematics(model, data)
    for side in "lr":
        geoms = [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.removeprefix(humanoid.WALKER_PREFIX)
                 in (side + "foot", side + "toes")]
        bottoms = [amc._geom_bottom(model, data, g) for g in geoms]
        assert max(bottoms) - min(bottoms) < 0.005, side  # heel capsules and toe spheres level


def test_walk_clip_is_a_plausible_walk(clips):
    qpos = deepmimic.load_deepmimic(clips / "humanoid3d_long_walk1.txt")
    assert np.isfinite(qpos).all() and qpos.shape[1] == humanoid.NQ
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-9)
    lowest = amc.lowest_foot_height(qpos)
    on_floor = np.mean(np.abs(lowest) < 0.03)
    step = np.linalg.norm(np.diff(qpos[:, :2], axis=0), axis=1)
    speed = step.mean() / amc.CONTROL_DT_S
    names = humanoid.hinge_names()
    left, right = qpos[:, 7 + names.index("lfemurrx")], qpos[:, 7 + names.index("rfemurrx")]
    correlation = np.corrcoef(left, right)[0, 1]
    print(f"long_walk1: lowest foot within 3 cm of the floor in {on_floor:.0%} of frames (median {np.median(lowest):.3f} m), "
          f"speed {speed:.2f} m/s, left/right femur flexion correlation {correlation:.2f}")
    assert on_floor > 0.9
    assert 0.7 < speed < 1.6
    assert correlation < -0.6
    walker, ids = _walker_positions(qpos[::5])
    left_axis = walker[:, ids["lfemur"], :2] - walker[:, ids["rfemur"], :2]
    facing = np.stack([left_axis[:, 1], -left_axis[:, 0]], 1)  # left rotated by -90°: forward
    heading = np.diff(qpos[::5, :2], axis=0)
    moving = np.linalg.norm(heading, axis=1) > 0.5 * 5 * amc.CONTROL_DT_S  # faster than 0.5 m/s
    assert np.median(_angle_deg(facing[:-1][moving], heading[moving])) < 20.0  # walks forwards


def _expected_frames(path, min_s: float) -> int:
    doc = json.loads(path.read_text())
    period = (len(doc["Frames"]) - 1) * doc["Frames"][0][0]
    cycles = max(1, math.ceil(min_s / period - 1e-6)) if doc.get("Loop") == "wrap" else 1
    return int(np.floor(cycles * period / 0.03 + 1e-9)) + 1


@pytest.mark.parametrize("clip", ["humanoid3d_walk", "humanoid3d_run", "humanoid3d_jog", "humanoid3d_stealthy_walk0"])
def test_loops_and_24hz_clips_resample_to_the_right_length(clips, clip):
    path = clips / f"{clip}.txt"
    config = deepmimic.DeepMimicConfig()
    qpos = deepmimic.load_deepmimic(path, config)
    assert len(qpos) == _expected_frames(path, config.loop_min_s)
    if json.loads(path.read_text()).get("Loop") == "wrap":
        assert len(qpos) * amc.CONTROL_DT_S >= config.loop_min_s - 0.03


@pytest.mark.parametrize("clip", ["humanoid3d_walk", "humanoid3d_run"])
def test_tiled_loop_has_no_seam_jump(clips, clip):
    """Loop closure: no bigger hinge step than inside one cycle, and no knee bent backwards (humanoid3d's
    knees never pass straight; spreading the run's 18° seam mismatch over the whole cycle did that)."""
    frames, looping = deepmimic.read_deepmimic(clips / f"{clip}.txt")
    parts = deepmimic.split_frames(frames)
    one = deepmimic.retarget(parts)  # at the source rate
    tiled = deepmimic.retarget(deepmimic.close_and_tile_loop(parts, 4.0))
    assert looping and len(tiled) > 3 * len(one)
    within_cycle = np.abs(np.diff(one[:, 7:], axis=0)).max()
    overall = np.abs(np.diff(tiled[:, 7:], axis=0)).max()
    print(f"{clip}: largest hinge step: one cycle {within_cycle:.3f} rad, tiled {overall:.3f} rad")
    assert overall < 1.2 * within_cycle
    names = humanoid.hinge_names()
    assert min(tiled[:, 7 + names.index(k)].min() for k in ("ltibiarx", "rtibiarx")) > -0.01


def _write(tmp_path, text: str):
    path = tmp_path / "clip.txt"
    path.write_text(text)
    return path


def _broken(clips, edit):
    doc = json.loads((clips / "humanoid3d_walk.txt").read_text())
    edit(doc)
    return json.dumps(doc)


@pytest.mark.parametrize("make, reason", [
    (lambda c: (c / "humanoid3d_walk.txt").read_text()[:3000], "not a readable DeepMimic JSON file"),
    (lambda c: _broken(c, lambda d: d["Frames"][7].pop()), "truncated or corrupt: frame 8 has 43 values"),
    (lambda c: _broken(c, lambda d: d["Frames"][3].__setitem__(5, float("nan"))), "non-finite values in frame 4"),
    (lambda c: _broken(c, lambda d: d["Frames"][2].__setitem__(5, "x")), "non-numeric frame values"),
    (lambda c: _broken(c, lambda d: d.pop("Frames")), "no 'Frames' list"),
    (lambda c: _broken(c, lambda d: d.__setitem__("Frames", d["Frames"][:1])), "too short"),
    (lambda c: _broken(c, lambda d: d.update(Frames=d["Frames"][:10], Loop="none")), "too short"),
    (lambda c: _broken(c, lambda d: d["Frames"][4].__setitem__(0, 0.1)), "frame durations must be one positive rate"),
])
def test_bad_files_raise_clip_import_error(clips, tmp_path, make, reason):
    path = _write(tmp_path, make(clips))
    with pytest.raises(amc.ClipImportError) as info:
        deepmimic.load_deepmimic(path)
    assert str(path) in str(info.value) and reason in info.value.reason


def test_config_rejects_negative_loop_length():
    with pytest.raises(ValueError, match="loop_min_s"):
        deepmimic.DeepMimicConfig(loop_min_s=-1.0)
