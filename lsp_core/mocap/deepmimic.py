"""DeepMimic ``humanoid3d`` clips retargeted onto the CMU V2020 humanoid (non-CMU provenance).

The paper maps another skeleton (SMPL) onto V2020's hinges "with a manually defined mapping",
losing the degrees of freedom the hinges lack (App. A); this module does the same for DeepMimic.

A frame (mocap README, section 3) is ``[dt, root_pos(3), root_quat(4, wxyz), chest(4), neck(4),
r_hip(4), r_knee(1), r_ankle(4), r_shoulder(4), r_elbow(1), l_hip(4), l_knee(1), l_ankle(4),
l_shoulder(4), l_elbow(1)]``: metres, Y up, the character facing +X with its right side at +Z.
Every humanoid3d joint frame is aligned with its parent's at the zero pose (standing, legs and arms
straight down); knees and elbows turn about the local Z axis.

Retargeting, by orientation, one body at a time:

1. humanoid3d segment rotations are chained to world rotations R and carried to MuJoCo's Z-up
   world by ``W`` (X -> X, Y -> Z, Z -> -Y): ``R' = W·R·Wᵀ``.
2. Every walker body gets a rest orientation in that same standing pose (:func:`walker_rest_pose`).
   The walker's zero pose has its legs splayed by 20° and its arms out (T-pose), so each leg and arm
   chain is turned until its bone points straight down (bone directions from MuJoCo's kinematics of
   ``floor_model()``) and twisted about it until the knee / elbow hinge axis is lateral, as
   humanoid3d's; each foot is pitched so the bottoms of its heel and toes are level.
3. A body's target world rotation is ``R'(segment)·rest(body)``; the chest and neck rotations are
   split in equal thirds over lowerback/upperback/thorax and lowerneck/upperneck/head. Clavicles,
   wrists, hands, fingers, thumbs and toes stay at zero.
4. Down the tree, the local rotation ``(parent·body_quat)ᵀ·target`` is decomposed onto the body's
   hinges (Z-Y-X; with fewer hinges the missing angles are dropped, a single hinge keeps the
   rotation's component about its axis); children start from the body's actual rotation.

The root: humanoid3d's hip centre (its root) is scaled by the ratio of leg lengths and the walker's
own hip centre is put there. Height: humanoid3d's floor is the 2nd percentile of its foot-box
corner heights (its own kinematics, so the walker's longer feet do not decide it), mapped so that
the walker standing in the rest pose on that floor has its lowest foot at z = 0. Then the same
cleaning and resampling to 0.03 s as AMC clips (:mod:`lsp_core.mocap.amc`). Looping clips
(``"Loop": "wrap"``) are first closed (the last-to-first mismatch blended out near the seam) and
tiled into whole cycles.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path

import numpy as np

from lsp_core.body import humanoid
from lsp_core.mocap.amc import (CONTROL_DT_S, FLOOR_PERCENTILE, MIN_FRAMES, ClipImportError, clean_qpos,
                                lowest_foot_height, resample_qpos)
from lsp_core.mocap.expmap import choose_euler_branch, matrix_to_euler_zyx

FRAME_LAYOUT = (("dt", 1), ("root_pos", 3), ("root", 4), ("chest", 4), ("neck", 4), ("right_hip", 4), ("right_knee", 1),
                ("right_ankle", 4), ("right_shoulder", 4), ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1),
                ("left_ankle", 4), ("left_shoulder", 4), ("left_elbow", 1))
FRAME_SIZE = sum(size for _, size in FRAME_LAYOUT)  # 44
REVOLUTE = ("right_knee", "right_elbow", "left_knee", "left_elbow")
PARENT = {"chest": "root", "neck": "chest", "right_hip": "root", "right_knee": "right_hip", "right_ankle": "right_knee",
          "right_shoulder": "chest", "right_elbow": "right_shoulder", "left_hip": "root", "left_knee": "left_hip",
          "left_ankle": "left_knee", "left_shoulder": "chest", "left_elbow": "left_shoulder"}
# humanoid3d's character file: hip, knee and ankle offsets (m), foot box centre (0.045, -0.0225, 0), size (0.177, 0.055, 0.09).
HIP_OFFSET_M, KNEE_OFFSET_M, ANKLE_OFFSET_M = 0.084887, 0.421546, 0.409870
FOOT_CORNERS_M = tuple((x, -0.05, z) for x in (-0.0435, 0.1335) for z in (-0.045, 0.045))  # sole corners, ankle frame
DEEPMIMIC_LEG_LENGTH_M = KNEE_OFFSET_M + ANKLE_OFFSET_M
REST_HIP_HEIGHT_M = DEEPMIMIC_LEG_LENGTH_M + 0.05  # hips above the floor, standing straight
W = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # humanoid3d world (Y up) -> MuJoCo world (Z up)

# Walker body -> (humanoid3d segment, fraction of that segment's rotation relative to its parent).
BODY_SOURCES = {
    "root": ("root", 1.0),
    "lowerback": ("chest", 1 / 3), "upperback": ("chest", 2 / 3), "thorax": ("chest", 1.0),
    "lowerneck": ("neck", 1 / 3), "upperneck": ("neck", 2 / 3), "head": ("neck", 1.0),
    "rfemur": ("right_hip", 1.0), "rtibia": ("right_knee", 1.0), "rfoot": ("right_ankle", 1.0),
    "lfemur": ("left_hip", 1.0), "ltibia": ("left_knee", 1.0), "lfoot": ("left_ankle", 1.0),
    "rhumerus": ("right_shoulder", 1.0), "rradius": ("right_elbow", 1.0),
    "lhumerus": ("left_shoulder", 1.0), "lradius": ("left_elbow", 1.0),
}
# Chains turned straight down in the rest pose: (bone start, bone end, bodies turned with it).
_REST_CHAINS = (("lfemur", "ltibia", ("lfemur", "ltibia", "lfoot", "ltoes")),
                ("rfemur", "rtibia", ("rfemur", "rtibia", "rfoot", "rtoes")),
                ("lhumerus", "lradius", ("lhumerus", "lradius", "lwrist", "lhand", "lfingers", "lthumb")),
                ("rhumerus", "rradius", ("rhumerus", "rradius", "rwrist", "rhand", "rfingers", "rthumb")))


@dataclasses.dataclass(frozen=True)
class DeepMimicConfig:
    """Retargeting settings (the paper's own data is CMU only, App. A; these clips are extra)."""

    loop_min_s: float = 4.0  # looping clips are tiled into whole cycles lasting at least this long
    scale_root: bool = True  # scale the root path by the leg-length ratio (walker / humanoid3d): less foot sliding

    def __post_init__(self):
        if not self.loop_min_s >= 0:
            raise ValueError(f"loop_min_s must be >= 0, got {self.loop_min_s}")


# ---------------------------------------------------------------- rotations (quaternions wxyz, [..., 4])
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Quaternions [..., 4] (normalised here) -> rotation matrices [..., 3, 3]."""
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] -> unit quaternions [N, 4] (MuJoCo's conversion), w >= 0."""
    import mujoco

    out = np.empty((len(m), 4))
    for i, row in enumerate(m.reshape(-1, 9)):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(row))
    return out * np.where(out[:, :1] < 0, -1.0, 1.0)


def quat_power(q: np.ndarray, fraction) -> np.ndarray:
    """q^fraction along the shortest arc (slerp from identity); ``fraction`` scalar or [...]."""
    q = np.where(q[..., :1] < 0, -q, q)
    vec_norm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    half = np.arctan2(vec_norm, q[..., :1]) * np.asarray(fraction, dtype=np.float64)[..., None]
    axis = q[..., 1:] / np.maximum(vec_norm, 1e-300)
    return np.concatenate([np.cos(half), np.sin(half) * axis], -1)


def axis_quat(axis, angle) -> np.ndarray:
    """Rotation by ``angle`` [...] about a body axis (0, 1, 2) or a 3-vector -> quaternions [..., 4]."""
    angle = np.asarray(angle, dtype=np.float64)
    unit = np.eye(3)[axis] if np.ndim(axis) == 0 else np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([np.cos(angle / 2)[..., None], np.sin(angle / 2)[..., None] * unit], -1)


STANDING_FACING_X = quat_mul(axis_quat(2, np.pi / 2), axis_quat(0, np.pi / 2))  # walker root: upright, facing +X


# ---------------------------------------------------------------- reading
def read_deepmimic(path: str | Path) -> tuple[np.ndarray, bool]:
    """A DeepMimic motion file -> (frames [N, 44] float64, looping). Raises ClipImportError."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClipImportError(path, f"not a readable DeepMimic JSON file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("Frames"), list):
        raise ClipImportError(path, "no 'Frames' list (not a DeepMimic motion file)")
    for number, frame in enumerate(doc["Frames"], start=1):
        if not isinstance(frame, list) or len(frame) != FRAME_SIZE:
            size = len(frame) if isinstance(frame, list) else type(frame).__name__
            raise ClipImportError(path, f"truncated or corrupt: frame {number} has {size} values, expected {FRAME_SIZE}")
    try:
        frames = np.asarray(doc["Frames"], dtype=np.float64).reshape(-1, FRAME_SIZE)
    except (TypeError, ValueError) as exc:
        raise ClipImportError(path, f"non-numeric frame values ({exc})") from None
    if len(frames) < 2:
        raise ClipImportError(path, f"too short: {len(frames)} frames")
    if not np.isfinite(frames).all():
        raise ClipImportError(path, f"non-finite values in frame {int(np.argwhere(~np.isfinite(frames))[0, 0]) + 1}")
    dt = frames[:-1, 0]
    if (dt <= 0).any() or np.abs(dt - dt.mean()).max() > 1e-6 * dt.mean():
        raise ClipImportError(path, f"frame durations must be one positive rate, got {dt.min():.6g} to {dt.max():.6g} s")
    return frames, doc.get("Loop") == "wrap"


def split_frames(frames: np.ndarray) -> dict[str, np.ndarray]:
    """[N, 44] -> {"dt" [N], "root_pos" [N, 3], and per segment a unit quaternion [N, 4]}."""
    parts, start = {}, 0
    for name, size in FRAME_LAYOUT:
        value = frames[:, start:start + size]
        parts[name] = value / np.linalg.norm(value, axis=1, keepdims=True) if size == 4 else value
        start += size
    for name in REVOLUTE:
        parts[name] = axis_quat(2, parts[name][:, 0])
    parts["dt"] = parts["dt"][:, 0]
    return parts


def close_and_tile_loop(parts: dict[str, np.ndarray], min_s: float, seam_fraction: float = 0.25) -> dict[str, np.ndarray]:
    """Make a looping clip periodic, then repeat it into whole cycles lasting at least ``min_s``.

    DeepMimic's last frame (at T = sum of dt) stands for the next cycle's first, but differs from it
    (up to about 20° per joint). With c = q(0)·q(T)⁻¹, each rotation becomes c^w(t)·q(t), where w ramps
    smoothly from -1/2 at t = 0 to 0 over the first ``seam_fraction`` of the cycle and from 0 to +1/2
    over the last, so both ends meet halfway and the middle is untouched; the root height likewise.
    Later cycles skip the repeated frame and are shifted by the cycle's horizontal displacement.
    """
    times = np.concatenate([[0.0], np.cumsum(parts["dt"][:-1])])
    u = times / times[-1]

    def ramp(x):
        return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))

    weight = 0.5 * ramp((u - 1.0 + seam_fraction) / seam_fraction) - 0.5 * ramp((seam_fraction - u) / seam_fraction)
    out = dict(parts)
    for name in ("root",) + tuple(PARENT):
        q = parts[name]
        last = q[-1] if q[-1] @ q[0] >= 0 else -q[-1]
        correction = quat_mul(q[0], last * np.array([1.0, -1.0, -1.0, -1.0]))
        out[name] = quat_mul(quat_power(np.broadcast_to(correction, q.shape), weight), q)
    rise = parts["root_pos"][0, 1] - parts["root_pos"][-1, 1]
    out["root_pos"] = parts["root_pos"] + np.outer(weight, [0.0, rise, 0.0])
    shift = (out["root_pos"][-1] - out["root_pos"][0]) * np.array([1.0, 0.0, 1.0])
    cycles = max(1, math.ceil(min_s / times[-1] - 1e-6))  # tolerance: dt is printed to 6 digits
    tiled = {}
    for name, value in out.items():
        pieces = [value] + [value[1:] + (k * shift if name == "root_pos" else 0) for k in range(1, cycles)]
        tiled[name] = np.concatenate(pieces)
    return tiled


def deepmimic_world_rotations(parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """World quaternions [N, 4] of every humanoid3d segment (its Y-up world)."""
    world = {"root": parts["root"]}
    for name, parent in PARENT.items():  # parents come first in PARENT
        world[name] = quat_mul(world[parent], parts[name])
    return world


def sole_heights(parts: dict[str, np.ndarray], world: dict[str, np.ndarray]) -> np.ndarray:
    """Per frame, the lowest bottom corner of humanoid3d's two foot boxes [N] (m, its Y up)."""
    lowest = np.full(len(parts["root"]), np.inf)
    for name, sign in (("left", -1.0), ("right", 1.0)):
        ankle = parts["root_pos"] + quat_to_mat(world["root"]) @ np.array([0.0, 0.0, sign * HIP_OFFSET_M])
        ankle = ankle + quat_to_mat(world[name + "_hip"]) @ np.array([0.0, -KNEE_OFFSET_M, 0.0])
        ankle = ankle + quat_to_mat(world[name + "_knee"]) @ np.array([0.0, -ANKLE_OFFSET_M, 0.0])
        for corner in FOOT_CORNERS_M:
            lowest = np.minimum(lowest, (ankle + quat_to_mat(world[name + "_ankle"]) @ np.array(corner))[:, 1])
    return lowest


# ---------------------------------------------------------------- the walker's side
@dataclasses.dataclass(frozen=True)
class WalkerBody:
    name: str
    parent: int  # index into walker_bodies(), -1 for the root
    body_rot: np.ndarray  # [3, 3] frame relative to the parent at zero hinges
    axes: tuple[int, ...]  # hinge axes (0 x, 1 y, 2 z) in joint order
    qpos_index: tuple[int, ...]  # their indices among the 56 hinges


@functools.lru_cache(maxsize=1)
def walker_bodies() -> tuple[WalkerBody, ...]:
    """The walker's bodies from ``root`` down, parents first, with their hinges (floor_model())."""
    model = humanoid.floor_model()
    names = humanoid.walker_body_names()
    ids = [model.body(humanoid.WALKER_PREFIX + n).id for n in names]
    bodies = []
    for i, body_id in enumerate(ids):
        joints = [j for j in range(model.njnt) if model.jnt_bodyid[j] == body_id and model.jnt_type[j] == 3]
        for j in joints:
            if sorted(model.jnt_axis[j]) != [0.0, 0.0, 1.0]:
                raise RuntimeError(f"hinge {model.joint(j).name} has axis {model.jnt_axis[j]}: expected a body axis")
        bodies.append(WalkerBody(names[i], ids.index(model.body_parentid[body_id]) if i else -1,
                                 quat_to_mat(model.body_quat[body_id].copy()),
                                 tuple(int(np.argmax(model.jnt_axis[j])) for j in joints),
                                 tuple(int(model.jnt_qposadr[j]) - 7 for j in joints)))
    return tuple(bodies)


@functools.lru_cache(maxsize=1)
def walker_rest_pose() -> dict[str, np.ndarray]:
    """World rotation [3, 3] of each walker body in humanoid3d's rest pose (standing, limbs down, facing +X)."""
    import mujoco

    model = humanoid.floor_model()
    data = mujoco.MjData(model)
    data.qpos[3:7] = STANDING_FACING_X
    mujoco.mj_kinematics(model, data)
    ids = {b.name: model.body(humanoid.WALKER_PREFIX + b.name).id for b in walker_bodies()}
    rest = {name: data.xmat[i].reshape(3, 3).copy() for name, i in ids.items()}
    first_axis = {b.name: b.axes[0] for b in walker_bodies() if b.axes}
    for start, end, turned in _REST_CHAINS:
        bone = data.xpos[ids[end]] - data.xpos[ids[start]]
        turn = _minimal_rotation(bone / np.linalg.norm(bone), np.array([0.0, 0.0, -1.0]))
        hinge = turn @ rest[end][:, first_axis[end]]  # knee / elbow axis once the bone points down
        lateral = np.pi / 2 if hinge[1] >= 0 else -np.pi / 2
        turn = quat_to_mat(axis_quat(2, lateral - np.arctan2(hinge[1], hinge[0]))) @ turn
        for name in turned:
            rest[name] = turn @ rest[name]
    for foot, toes in (("lfoot", "ltoes"), ("rfoot", "rtoes")):
        level = quat_to_mat(axis_quat(1, -_foot_pitch(model, rest[foot], ids[foot], ids[toes])))
        rest[foot], rest[toes] = level @ rest[foot], level @ rest[toes]
    return rest


def _minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation [3, 3] taking unit vector a to unit vector b (b != -a)."""
    v, c = np.cross(a, b), float(a @ b)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _foot_pitch(model, foot_rot: np.ndarray, foot_id: int, toes_id: int) -> float:
    """Angle (about +Y, + tilts toes down) between the rearmost and frontmost geom bottoms of a foot."""
    points = []  # (forward, bottom height) of capsule ends and spheres, ankle at the origin
    for g in np.flatnonzero(np.isin(model.geom_bodyid, [foot_id, toes_id])):
        offset = model.body_pos[toes_id] if model.geom_bodyid[g] == toes_id else np.zeros(3)
        centre = foot_rot @ (offset + model.geom_pos[g])
        axis = foot_rot @ quat_to_mat(model.geom_quat[g].copy())[:, 2]
        half = model.geom_size[g][1] if model.geom_type[g] == 3 else 0.0  # capsule half-length
        points += [(end[0], end[2] - model.geom_size[g][0]) for end in (centre + half * axis, centre - half * axis)]
    heel, toe = min(points), max(points)
    return float(np.arctan2(heel[1] - toe[1], toe[0] - heel[0]))


@functools.lru_cache(maxsize=1)
def walker_legs() -> tuple[np.ndarray, float]:
    """(hip centre in the root frame [3], hip-knee + knee-ankle length in m) of the walker."""
    model = humanoid.floor_model()
    pos = {n: model.body(humanoid.WALKER_PREFIX + n).pos for n in ("lhipjoint", "lfemur", "rhipjoint", "rfemur",
                                                                      "ltibia", "lfoot")}
    centre = (pos["lhipjoint"] + pos["lfemur"] + pos["rhipjoint"] + pos["rfemur"]) / 2
    return centre, float(np.linalg.norm(pos["ltibia"]) + np.linalg.norm(pos["lfoot"]))


# ---------------------------------------------------------------- retargeting
def hinge_angles(local: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """Angles [N, len(axes)] of hinges about body axes (applied in order) nearest to rotations [N, 3, 3].

    Two or three hinges: Z-Y-X angles, on the Euler branch whose missing angle is smaller (two) or
    that stays continuous once |ry| nears 90° (three); one hinge: the rotation's component about it.
    """
    if len(axes) == 1:
        j, k = (axes[0] + 1) % 3, (axes[0] + 2) % 3
        return np.arctan2(local[:, k, j] - local[:, j, k], local[:, j, j] + local[:, k, k])[:, None]
    if axes not in ((2, 1, 0), (2, 0), (2, 1)):
        raise RuntimeError(f"unsupported hinge order {axes}")
    euler = matrix_to_euler_zyx(local)  # columns rx, ry, rz
    if len(axes) == 2 or np.abs(euler[:, 1]).max() > 1.2:
        euler = choose_euler_branch(euler, middle=1, free=tuple(a in axes for a in (0, 1, 2)))
    return euler[:, list(axes)]


def _to_mujoco(q: np.ndarray, fraction: float = 1.0) -> np.ndarray:
    """humanoid3d rotations [N, 4] (to a power) as MuJoCo-world matrices W·R·Wᵀ [N, 3, 3]."""
    return W @ quat_to_mat(q if fraction == 1.0 else quat_power(q, fraction)) @ W.T


def retarget(parts: dict[str, np.ndarray], scale_root: bool = True) -> np.ndarray:
    """humanoid3d frames (:func:`split_frames`) -> walker qpos [N, 63] at the source rate (root height not set)."""
    world = deepmimic_world_rotations(parts)
    rest = walker_rest_pose()
    hinges = np.zeros((len(parts["root"]), humanoid.NUM_HINGES))
    actual: list[np.ndarray] = []
    for body in walker_bodies():
        source = BODY_SOURCES.get(body.name)
        if body.parent < 0:
            actual.append(_to_mujoco(world["root"]) @ rest["root"])
            continue
        frame = actual[body.parent] @ body.body_rot
        if source is not None and body.axes:
            segment, fraction = source
            target = _to_mujoco(world[PARENT[segment]]) @ _to_mujoco(parts[segment], fraction) @ rest[body.name]
            angles = hinge_angles(np.swapaxes(frame, -1, -2) @ target, body.axes)
            hinges[:, list(body.qpos_index)] = angles
            for i, axis in enumerate(body.axes):
                frame = frame @ quat_to_mat(axis_quat(axis, angles[:, i]))
        actual.append(frame)
    hip_centre, leg_length = walker_legs()
    scale = leg_length / DEEPMIMIC_LEG_LENGTH_M if scale_root else 1.0
    qpos = np.zeros((len(hinges), humanoid.NQ))
    qpos[:, :3] = (parts["root_pos"] @ W.T) * scale - actual[0] @ hip_centre  # humanoid3d's hips are level with its root
    qpos[:, 3:7] = mat_to_quat(actual[0])
    qpos[:, 7:] = hinges
    return qpos


@functools.lru_cache(maxsize=2)
def rest_floor_offset_m(scale_root: bool = True) -> float:
    """Root height to add so the walker in humanoid3d's rest pose, on humanoid3d's floor, has its lowest foot at z = 0."""
    frame = np.zeros((1, FRAME_SIZE))
    frame[0, 2] = REST_HIP_HEIGHT_M
    start = 0
    for name, size in FRAME_LAYOUT:
        frame[0, start] = 1.0 if size == 4 else frame[0, start]  # identity quaternions
        start += size
    return -float(lowest_foot_height(retarget(split_frames(frame), scale_root))[0])


def load_deepmimic(path: str | Path, config: DeepMimicConfig = DeepMimicConfig()) -> np.ndarray:
    """Import one DeepMimic humanoid3d clip: qpos [T, 63] float64 at 33.3 Hz on the V2020 walker.

    Raises :class:`ClipImportError` naming the file for unreadable, truncated, corrupt, non-finite or
    too-short clips.
    """
    frames, looping = read_deepmimic(path)
    parts = split_frames(frames)
    if looping:
        parts = close_and_tile_loop(parts, config.loop_min_s)
    qpos = retarget(parts, config.scale_root)
    floor = np.percentile(sole_heights(parts, deepmimic_world_rotations(parts)), FLOOR_PERCENTILE)
    scale = walker_legs()[1] / DEEPMIMIC_LEG_LENGTH_M if config.scale_root else 1.0
    qpos[:, 2] += rest_floor_offset_m(config.scale_root) - scale * floor
    qpos = resample_qpos(clean_qpos(qpos), float(frames[0, 0]), CONTROL_DT_S)
    if len(qpos) < MIN_FRAMES:
        raise ClipImportError(path, f"too short: {len(qpos)} frames at 33.3 Hz (minimum {MIN_FRAMES})")
    return qpos
