"""CMU ASF/AMC clips -> V2020 humanoid qpos at 33.3 Hz (paper App. A).

Parsing and the Euler -> qpos conversion are dm_control's own
(``dm_control.suite.utils.parse_amc``: ``parse`` and ``Amcvals2qpos`` against the suite's
``humanoid_CMU`` model, which is built from the same CMU skeleton). This module adds what
putting clips on the V2020 walker needs (see the pitfalls in the mocap README):

1. drop all-zero frames (09_10 starts with one) and reject non-finite values;
2. hinge angles mapped by joint name onto the V2020 walker's qpos order;
3. root quaternion sign continuity, hinge unwrapping, single-frame root glitch repair;
4. resampling from 120 Hz to the control period 0.03 s (linear, then quaternion renormalised);
5. a per-clip vertical shift so that the lowest foot touches the floor.

Joint angles are *not* clipped to the V2020 ranges: the store keeps what was captured, and
consumers that need in-range references call :func:`clip_to_joint_range`.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from lsp_core.body import humanoid

CONTROL_DT_S = 0.03
AMC_FPS = 120.0
AMC_VALUES_PER_FRAME = 62
MIN_FRAMES = 30  # at 33.3 Hz: shorter clips are skipped (0.9 s)
FLOOR_PERCENTILE = 2.0  # robust "lowest" foot height over a clip


class ClipImportError(ValueError):
    """A clip that cannot be imported; names the file and the reason."""

    def __init__(self, path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@functools.lru_cache(maxsize=1)
def _suite_converter():
    """dm_control's Amcvals2qpos for the suite humanoid_CMU, plus its qpos joint names."""
    from dm_control.suite import humanoid_CMU
    from dm_control.suite.utils import parse_amc

    physics = humanoid_CMU.Physics.from_xml_string(*humanoid_CMU.get_model_and_assets())
    axis = physics.named.data.qpos.axes.row
    index2joint = {}
    for name in axis.names:
        index = axis.convert_key_item(name)
        indices = range(index.start, index.stop) if isinstance(index, slice) else [index]
        for i in indices:
            index2joint[i] = name
    converter = parse_amc.Amcvals2qpos(index2joint, parse_amc._CMU_MOCAP_JOINT_ORDER)
    suite_hinges = [index2joint[i] for i in range(7, physics.model.nq)]
    return converter, suite_hinges


@functools.lru_cache(maxsize=1)
def _suite_to_v2020_index() -> np.ndarray:
    """Index array so that ``v2020_hinges = suite_hinges[:, index]`` (mapping by name)."""
    _, suite_hinges = _suite_converter()
    position = {name: i for i, name in enumerate(suite_hinges)}
    missing = [n for n in humanoid.hinge_names() if n not in position]
    if missing:
        raise RuntimeError(f"V2020 hinges missing from the suite model: {missing}")
    return np.array([position[n] for n in humanoid.hinge_names()])


def load_amc(path: str | Path) -> np.ndarray:
    """Parse an AMC file with dm_control and convert it: qpos [T, 63] float64 at 33.3 Hz."""
    from dm_control.suite.utils import parse_amc

    path = Path(path)
    try:
        frame_values = parse_amc.parse(str(path))
    except (ValueError, IndexError, UnicodeDecodeError, OSError) as exc:
        raise ClipImportError(path, f"unreadable AMC ({type(exc).__name__}: {exc})") from exc
    return amc_values_to_qpos(frame_values, AMC_FPS, name=str(path))


def amc_values_to_qpos(frame_values: list[np.ndarray], source_fps: float = AMC_FPS, name: str = "") -> np.ndarray:
    """AMC frame values (``parse_amc.parse`` format) -> V2020 qpos [T, 63] at 33.3 Hz.

    ``frame_values``: per frame a flat array of 62 numbers in ``_CMU_MOCAP_JOINT_ORDER``
    (root xyz in ASF units with Y up, root Euler angles and hinge angles in degrees).
    """
    frames = _validated_frames(frame_values, name)
    converter, _ = _suite_converter()
    suite_qpos = np.stack([converter(f) for f in frames])  # [N, 63] suite order
    qpos = np.empty((len(frames), humanoid.NQ))
    qpos[:, :7] = suite_qpos[:, :7]
    qpos[:, 7:] = suite_qpos[:, 7:][:, _suite_to_v2020_index()]
    qpos = clean_qpos(qpos)
    qpos = resample_qpos(qpos, 1.0 / source_fps, CONTROL_DT_S)
    if len(qpos) < MIN_FRAMES:
        raise ClipImportError(name, f"too short: {len(qpos)} frames at 33.3 Hz (minimum {MIN_FRAMES})")
    return put_feet_on_floor(qpos)


def _validated_frames(frame_values, name: str) -> np.ndarray:
    if len(frame_values) == 0:
        raise ClipImportError(name, "no frames")
    lengths = {len(f) for f in frame_values}
    if lengths != {AMC_VALUES_PER_FRAME}:
        bad = next(i for i, f in enumerate(frame_values) if len(f) != AMC_VALUES_PER_FRAME)
        raise ClipImportError(name, f"truncated or corrupt: frame {bad + 1} has {len(frame_values[bad])} values, "
                                    f"expected {AMC_VALUES_PER_FRAME}")
    frames = np.stack(frame_values).astype(np.float64)
    if not np.isfinite(frames).all():
        bad = int(np.argwhere(~np.isfinite(frames).all(axis=1))[0, 0])
        raise ClipImportError(name, f"non-finite values in frame {bad + 1}")
    frames = frames[np.abs(frames).sum(axis=1) > 0]  # drop all-zero frames (09_10's first)
    if len(frames) < 2:
        raise ClipImportError(name, "fewer than 2 non-zero frames")
    return frames


def clean_qpos(qpos: np.ndarray) -> np.ndarray:
    """Quaternion sign continuity, unit norm, hinge unwrapping, root glitch repair. [N,63]."""
    qpos = qpos.copy()
    quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    for t in range(1, len(quat)):
        if np.dot(quat[t], quat[t - 1]) < 0:
            quat[t] = -quat[t]
    qpos[:, 3:7] = _repair_root_glitches(quat)
    qpos[:, 7:] = np.unwrap(qpos[:, 7:], axis=0)
    return qpos


def _repair_root_glitches(quat: np.ndarray, glitch_rad: float = 0.25, calm_rad: float = 0.1) -> np.ndarray:
    """Replace single frames whose root rotation jumps away and back (e.g. 16_17 frame 475)."""
    if len(quat) < 3:
        return quat

    def angle(a, b):
        return 2 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0, 1))

    to_prev, to_next, across = angle(quat[1:-1], quat[:-2]), angle(quat[1:-1], quat[2:]), angle(quat[:-2], quat[2:])
    glitches = np.flatnonzero((to_prev > glitch_rad) & (to_next > glitch_rad) & (across < calm_rad)) + 1
    for t in glitches:
        mid = quat[t - 1] + quat[t + 1]
        quat[t] = mid / np.linalg.norm(mid)
    return quat


def resample_qpos(qpos: np.ndarray, source_dt_s: float, target_dt_s: float) -> np.ndarray:
    """Linear resampling of every qpos component, then root quaternion renormalisation."""
    duration = (len(qpos) - 1) * source_dt_s
    source_t = np.arange(len(qpos)) * source_dt_s
    target_t = np.arange(0.0, duration + 1e-9, target_dt_s)
    out = np.stack([np.interp(target_t, source_t, qpos[:, i]) for i in range(qpos.shape[1])], axis=1)
    out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=1, keepdims=True)
    return out


def lowest_foot_height(qpos: np.ndarray) -> np.ndarray:
    """Per frame, the lowest point (m) of the walker's foot and toe geoms. qpos [T,63] -> [T]."""
    import mujoco

    model = humanoid.floor_model()
    data = mujoco.MjData(model)
    geoms = [g for g in range(model.ngeom)
             if any(k in model.body(model.geom_bodyid[g]).name for k in ("foot", "toes"))]
    heights = np.empty(len(qpos))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        heights[t] = min(_geom_bottom(model, data, g) for g in geoms)
    return heights


def _geom_bottom(model, data, g: int) -> float:
    z = data.geom_xpos[g, 2]
    size = model.geom_size[g]
    kind = model.geom_type[g]
    if kind == 2:  # sphere
        return z - size[0]
    if kind == 3:  # capsule: half-length along local z
        return z - size[0] - abs(data.geom_xmat[g].reshape(3, 3)[2, 2] * size[1])
    if kind == 6:  # box
        return z - float(np.abs(data.geom_xmat[g].reshape(3, 3)[2, :]) @ size)
    return z


def put_feet_on_floor(qpos: np.ndarray) -> np.ndarray:
    """Shift the root vertically (one shift per clip) so the lowest foot touches z = 0."""
    qpos = qpos.copy()
    qpos[:, 2] -= np.percentile(lowest_foot_height(qpos), FLOOR_PERCENTILE)
    return qpos


def clip_to_joint_range(qpos: np.ndarray) -> np.ndarray:
    """Clip the 56 hinges to the V2020 joint ranges (for consumers that need it). [...,63]."""
    model = humanoid.floor_model()
    ranges = model.jnt_range[model.jnt_type == 3]
    out = np.array(qpos, copy=True)
    out[..., 7:] = np.clip(out[..., 7:], ranges[:, 0], ranges[:, 1])
    return out
