"""The V2020 humanoid on raw MuJoCo: index arrays, batched proprioception, upright pose.

Proprioception follows dm_control's CMU humanoid observables as used by CoMic (Hasenclever
et al. 2020) and the paper (Sec. 2.3, App. A): every entry is computed with vectorised numpy
from the ``mjData`` arrays of n environments gathered into batch buffers, never through
dm_control's per-step observable graph. ``PROPRIO_LAYOUT`` is the documented order
(docs/envs.md); ``tests/test_envs_obs.py`` checks each block against dm_control's own
observables for the same state.

Action order: actuators are sorted by name (``headrx, headry, headrz, lclaviclery, ...``),
which differs from the joint (qpos) order; ``RobotIndex.actuator_names`` lists it and
``joints_pos`` / ``joints_vel`` / ``actuator_activation`` use the same actuator order.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from lsp_core.body import humanoid

PREFIX = humanoid.WALKER_PREFIX
TOUCH_THRESHOLD = 1e-3  # dm_control legacy_base: touch sensors are thresholded to {0, 1}
APPENDAGES = ("rradius", "lradius", "rfoot", "lfoot", "head")  # end effectors + head (dm_control order)
UPRIGHT_POS = (0.0, 0.0, 1.143)  # dm_control cmu_humanoid _UPRIGHT_POS_V2020
UPRIGHT_QUAT = np.array([0.859, 1.0, 1.0, 0.859]) / np.linalg.norm([0.859, 1.0, 1.0, 0.859])
# The walker faces along its root body's local +z axis (nose direction): heading = atan2 of it.
FORWARD_AXIS = 2

# (name, size) in the order they are concatenated into obs["proprio"].
PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("joints_pos", 56),
    ("joints_vel", 56),
    ("actuator_activation", 56),
    ("body_height", 1),
    ("end_effectors_pos", 12),
    ("appendages_pos", 15),
    ("world_zaxis", 3),
    ("sensors_velocimeter", 3),
    ("sensors_gyro", 3),
    ("sensors_accelerometer", 3),
    ("sensors_touch", 10),
)
PROPRIO_SIZE = sum(size for _, size in PROPRIO_LAYOUT)


def layout_slices(layout) -> dict[str, slice]:
    """{name: slice} for a ((name, size), ...) layout."""
    out, start = {}, 0
    for name, size in layout:
        out[name] = slice(start, start + size)
        start += size
    return out


def upright_qpos(x: float = 0.0, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """Standing pose (zero hinges) at (x, y) facing ``heading`` rad from +X. [63] float64."""
    qpos = np.zeros(humanoid.NQ)
    qpos[:3] = (x, y, UPRIGHT_POS[2])
    yaw = np.array([np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)])
    mujoco.mju_mulQuat(qpos[3:7], yaw, UPRIGHT_QUAT)
    return qpos


def _sensor_slice(model, name: str) -> slice:
    s = model.sensor(PREFIX + name)
    return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))


@dataclasses.dataclass
class RobotIndex:
    """Index arrays into a compiled model holding the walker (any arena)."""

    model: mujoco.MjModel

    def __post_init__(self) -> None:
        m = self.model
        body = lambda name: m.body(PREFIX + name).id  # noqa: E731
        self.root = body("root")
        self.head = body("head")
        self.appendages = np.array([body(n) for n in APPENDAGES])
        self.tracking_bodies = np.array([body(n) for n in humanoid.walker_body_names()[1:]])  # dm_control: all but root
        self.hinges = np.array([m.joint(PREFIX + n).id for n in humanoid.hinge_names()])
        self.hinge_qpos = m.jnt_qposadr[self.hinges]
        self.hinge_dof = m.jnt_dofadr[self.hinges]
        act_joints = m.actuator_trnid[:, 0]
        self.actuator_names = tuple(m.actuator(a).name.removeprefix(PREFIX) for a in range(m.nu))
        self.act_qpos = m.jnt_qposadr[act_joints]
        self.act_dof = m.jnt_dofadr[act_joints]
        rng = m.jnt_range[act_joints]
        self.act_offset, self.act_scale = rng[:, 1] + rng[:, 0], rng[:, 1] - rng[:, 0]
        self.hinge_range = m.jnt_range[self.hinges]
        free = int(np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE)[0])  # on the attachment frame body
        self.root_qpos, self.root_dof = int(m.jnt_qposadr[free]), int(m.jnt_dofadr[free])
        self.velocimeter = _sensor_slice(m, "sensor_root_veloc")
        self.gyro = _sensor_slice(m, "sensor_root_gyro")
        self.accelerometer = _sensor_slice(m, "sensor_root_accel")
        touch = [s for s in range(m.nsensor) if m.sensor_type[s] == mujoco.mjtSensor.mjSENS_TOUCH
                 and m.sensor(s).name.startswith(PREFIX)]
        self.touch = np.array([int(m.sensor_adr[s]) for s in touch])
        ee = [m.sensor(PREFIX + f"{n}_end_effector") for n in APPENDAGES[:4]]
        self.end_effectors = np.concatenate([np.arange(s.adr[0], s.adr[0] + 3) for s in ee])
        self.walker_geoms = np.array([g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(PREFIX)])
        assert self.touch.size == 10 and self.end_effectors.size == 12

    def walker_qpos_slice(self) -> slice:
        return slice(self.root_qpos, self.root_qpos + humanoid.NQ)

    def walker_qvel_slice(self) -> slice:
        return slice(self.root_dof, self.root_dof + humanoid.NQ - 1)

    def pose_to_activation(self, walker_qpos: np.ndarray) -> np.ndarray:
        """Actuator activations (ctrl units, [-1, 1]) whose targets are the pose. [..., 63] -> [..., 56]."""
        q = walker_qpos[..., 7:][..., self.act_qpos - self.root_qpos - 7]
        return np.clip((2 * q - self.act_offset) / self.act_scale, -1.0, 1.0)


class StateBuffers:
    """Per-batch copies of the mjData arrays the observations need. Shapes [n, ...] float64.

    All float64 arrays are views into one [n, F] buffer ``flat`` (qpos, qvel, act, sensordata, xpos,
    xmat, xquat, subtree_com per row), so :func:`proprioception` picks most of its entries with
    one precomputed column index (``proprio_columns``) instead of one fancy index per block.
    """

    def __init__(self, model: mujoco.MjModel, n: int, extra_geoms: np.ndarray | None = None) -> None:
        nb = model.nbody
        shapes = {"qpos": (model.nq,), "qvel": (model.nv,), "act": (model.na,), "sensordata": (model.nsensordata,),
                  "xpos": (nb, 3), "xmat": (nb, 9), "xquat": (nb, 4), "subtree_com": (nb, 3)}
        sizes = {k: int(np.prod(shape)) for k, shape in shapes.items()}
        self.flat = np.zeros((n, sum(sizes.values())))
        self.offsets: dict[str, int] = {}
        start = 0
        for key, shape in shapes.items():
            self.offsets[key] = start
            view = self.flat[:, start:start + sizes[key]].reshape((n,) + shape)
            assert np.shares_memory(view, self.flat)
            setattr(self, key, view)
            start += sizes[key]
        self.extra_geoms = np.zeros(0, int) if extra_geoms is None else np.asarray(extra_geoms, int)
        self.geom_xpos = np.zeros((n, self.extra_geoms.size, 3))
        self._pairs: list[list[tuple[np.ndarray, np.ndarray]]] = []
        self._proprio_cols: tuple | None = None  # (RobotIndex, *proprio_columns), filled by proprioception

    def gather(self, i: int, data: mujoco.MjData, kinematics: bool) -> None:
        """Copy env i's arrays; ``kinematics`` adds xquat and subtree_com (tracking reward)."""
        self.qpos[i] = data.qpos
        self.qvel[i] = data.qvel
        self.act[i] = data.act
        self.sensordata[i] = data.sensordata
        self.xpos[i] = data.xpos
        self.xmat[i] = data.xmat
        if kinematics:
            self.xquat[i] = data.xquat
            self.subtree_com[i] = data.subtree_com
        if self.extra_geoms.size:
            self.geom_xpos[i] = data.geom_xpos[self.extra_geoms]

    def bind(self, datas: list, kinematics: bool) -> None:
        """Remember each env's mjData arrays (views that stay valid for the data's life) so that
        :meth:`gather_bound` copies them without looking the attributes up again."""
        keys = ("qpos", "qvel", "act", "sensordata", "xpos", "xmat") + (("xquat", "subtree_com") if kinematics else ())
        self._pairs = [[(getattr(self, k)[i], getattr(d, k)) for k in keys] for i, d in enumerate(datas)]
        self._geom_src = [d.geom_xpos for d in datas]

    def gather_bound(self, i: int) -> None:
        """:meth:`gather` for env i of the datas given to :meth:`bind` (the same copies)."""
        for dst, src in self._pairs[i]:
            dst[...] = src
        if self.extra_geoms.size:
            self.geom_xpos[i] = self._geom_src[i][self.extra_geoms]

    def columns(self, key: str, index) -> np.ndarray:
        """Columns of ``flat`` holding ``getattr(self, key)[:, index]`` (index into the flattened per-row array)."""
        return self.offsets[key] + np.arange(int(np.prod(getattr(self, key).shape[1:])))[index]


def root_frame(buf: StateBuffers, idx: RobotIndex, rows=slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Root position [n,3] and rotation matrix [n,3,3] (columns: body axes in world)."""
    return buf.xpos[rows, idx.root], buf.xmat[rows, idx.root].reshape(-1, 3, 3)


def heading(xmat_root: np.ndarray) -> np.ndarray:
    """Yaw (rad from +X) of the walker's forward axis. xmat_root [n,3,3] -> [n]."""
    return np.arctan2(xmat_root[:, 1, FORWARD_AXIS], xmat_root[:, 0, FORWARD_AXIS])


def root_heading(buf: StateBuffers, idx: RobotIndex, rows=slice(None)) -> np.ndarray:
    """``heading`` of the root body of envs ``rows`` from the buffers, without reshaping xmat. [n]."""
    xmat = buf.xmat[rows, idx.root]
    return np.arctan2(xmat[:, 3 + FORWARD_AXIS], xmat[:, FORWARD_AXIS])


_SIGN_LEFT = np.array([1.0, -1.0])


def to_heading_frame(vec_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate world X/Y vectors into the heading frame (x forward, y left). [n,...,2], [n] -> same.

    forward = cos * x + sin * y, left = cos * y - sin * x (as two products and one sum per entry)."""
    shape = (-1,) + (1,) * (vec_xy.ndim - 1)
    c, s = np.cos(yaw).reshape(shape), np.sin(yaw).reshape(shape)
    out = vec_xy * c                                  # (c x, c y)
    out += vec_xy[..., ::-1] * s * _SIGN_LEFT         # + (s y, -(s x))
    return out


def appendages_egocentric(xpos: np.ndarray, xmat_root: np.ndarray, idx: RobotIndex) -> np.ndarray:
    """Appendage positions relative to the root in the root frame (dm_control appendages_pos). [n,5,3]."""
    rel = xpos[:, idx.appendages] - xpos[:, idx.root][:, None]
    return np.einsum("nkj,nji->nki", rel, xmat_root)


def proprio_columns(buf: StateBuffers, idx: RobotIndex) -> np.ndarray:
    """Columns of ``buf.flat`` that :func:`proprioception` gathers at once, in this order: ``PROPRIO_LAYOUT``
    entries 0:181 (joints_pos .. end_effectors_pos), 196:208 (world_zaxis .. sensors_accelerometer), 208:218
    (touch, before thresholding), then the appendages' positions [15], the root position repeated for each
    appendage [15] and the root's rotation matrix [9] (for appendages_pos, entries 181:196)."""
    sd = lambda sl: buf.columns("sensordata", sl)  # noqa: E731
    xpos = lambda bodies: buf.columns("xpos", (3 * np.asarray(bodies)[:, None] + np.arange(3)).ravel())  # noqa: E731
    head = np.concatenate([buf.columns("qpos", idx.act_qpos), buf.columns("qvel", idx.act_dof),
                           buf.columns("act", slice(None)), buf.columns("xpos", [3 * idx.root + 2]), sd(idx.end_effectors)])
    tail = np.concatenate([buf.columns("xmat", slice(9 * idx.root + 6, 9 * idx.root + 9)), sd(idx.velocimeter), sd(idx.gyro),
                           sd(idx.accelerometer)])
    assert head.size == 181 and tail.size == 12 and idx.touch.size == 10 and idx.appendages.size == 5
    return np.concatenate([head, tail, sd(idx.touch), xpos(idx.appendages), xpos([idx.root] * 5),
                           buf.columns("xmat", slice(9 * idx.root, 9 * idx.root + 9))])


def proprioception(buf: StateBuffers, idx: RobotIndex, out: np.ndarray, rows=slice(None)) -> np.ndarray:
    """Fill ``out`` [n, PROPRIO_SIZE] (float32) in ``PROPRIO_LAYOUT`` order from the buffers.

    One fancy index picks every entry (:func:`proprio_columns`); appendages_pos is
    :func:`appendages_egocentric`'s product on the picked positions."""
    if buf._proprio_cols is None or buf._proprio_cols[0] is not idx:
        buf._proprio_cols = (idx, proprio_columns(buf, idx))
    picked = buf.flat[rows][:, buf._proprio_cols[1]]
    out[:, 0:181] = picked[:, 0:181]
    rel = (picked[:, 203:218] - picked[:, 218:233]).reshape(-1, 5, 3)
    out[:, 181:196] = np.einsum("nkj,nji->nki", rel, picked[:, 233:242].reshape(-1, 3, 3)).reshape(-1, 15)
    out[:, 196:208] = picked[:, 181:193]
    out[:, 208:218] = picked[:, 193:203] > TOUCH_THRESHOLD
    return out
