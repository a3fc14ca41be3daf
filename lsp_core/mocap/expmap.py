"""CMU exponential-map text clips -> AMC frame values -> V2020 qpos (paper App. A data).

The clips in ``cmu_expmap/`` (see the mocap README, section 2) store, per 120 Hz frame, 117
comma-separated numbers: the root position in ASF units (Y up), then 38 axis-angle blocks.
Block 0 is the root rotation; the other 37 follow the ASF bone hierarchy depth first (child
order as in the ASF ``:hierarchy`` section), with a zero-DoF "end site" block after every leaf
bone. For a bone with ASF ``axis`` rotation C and AMC Euler rotation M = Rz·Ry·Rx, its block is
the axis-angle vector of (C·M·C⁻¹)ᵀ. Row 0 of every file is a rest pose.

The root differs from the README's description: its block is the axis-angle vector of
(Rz·Rx·Ry)ᵀ built from the AMC root angles (rx, ry, rz), i.e. composed in Z-X-Y order rather than
the Z-Y-X the AMC format means. Found by trying all six orders, transposed or not, against the
paired AMC clips: only this one fits (to 1e-6, the files' precision); read as Z-Y-X the root is
off by up to 0.8° in 02_01 (small root angles) and wholly wrong in 32_01 (rx near -180°).
Decomposing in the same Z-X-Y order recovers the AMC numbers themselves, which ``parse_amc``
then reads the AMC way. Here the branch matters for the pose (the two Z-X-Y triples
are different Z-Y-X rotations): the first frame takes |ry| <= 90° like AMC writers, later frames
the triple continuous with the previous one (32_01 starts at rx = -182°; 29_01 passes rx = 90°);
all 201 AMC files start with |ry| <= 90°. The root position columns are the AMC root position
(ASF units, Y up) unchanged.

The inverse used here: M = C⁻¹·expm(v)ᵀ·C, decomposed into Z-Y-X Euler angles, keeping the
bone's DoFs. Of the two Euler triples of a rotation, bones with fewer than 3 DoFs take the one
whose missing angles are zero (a wrist ``ry`` beyond ±90° needs the second one), 3-DoF bones and
the root the one continuous with the previous frame. That gives AMC-style frame values in
``parse_amc._CMU_MOCAP_JOINT_ORDER``, which go through the same conversion as AMC files
(:func:`lsp_core.mocap.amc.amc_values_to_qpos`).

The ASF skeleton needed (hierarchy, ``axis``, ``dof``) is the same in all 20 CMU ASF files
shipped with the data (checked by ``tests/test_mocap_expmap.py``), so a copy of it is built in
(:data:`CMU_BONES`); :func:`read_asf` reads any other ASF file.
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from lsp_core.mocap.amc import AMC_FPS, ClipImportError, amc_values_to_qpos

EXPMAP_COLUMNS = 117  # 3 root position + 38 blocks x 3
EXPMAP_BLOCKS = 38

# The CMU ASF skeleton (identical in every subject's ASF): name, parent, axis (deg, XYZ), dofs.
CMU_BONES: tuple[tuple[str, str, tuple[float, float, float], tuple[str, ...]], ...] = (
    ("lhipjoint", "root", (0, 0, 0), ()),
    ("lfemur", "lhipjoint", (0, 0, 20), ("rx", "ry", "rz")),
    ("ltibia", "lfemur", (0, 0, 20), ("rx",)),
    ("lfoot", "ltibia", (-90, 0, 20), ("rx", "rz")),
    ("ltoes", "lfoot", (-90, 0, 20), ("rx",)),
    ("rhipjoint", "root", (0, 0, 0), ()),
    ("rfemur", "rhipjoint", (0, 0, -20), ("rx", "ry", "rz")),
    ("rtibia", "rfemur", (0, 0, -20), ("rx",)),
    ("rfoot", "rtibia", (-90, 0, -20), ("rx", "rz")),
    ("rtoes", "rfoot", (-90, 0, -20), ("rx",)),
    ("lowerback", "root", (0, 0, 0), ("rx", "ry", "rz")),
    ("upperback", "lowerback", (0, 0, 0), ("rx", "ry", "rz")),
    ("thorax", "upperback", (0, 0, 0), ("rx", "ry", "rz")),
    ("lowerneck", "thorax", (0, 0, 0), ("rx", "ry", "rz")),
    ("upperneck", "lowerneck", (0, 0, 0), ("rx", "ry", "rz")),
    ("head", "upperneck", (0, 0, 0), ("rx", "ry", "rz")),
    ("lclavicle", "thorax", (0, 0, 0), ("ry", "rz")),
    ("lhumerus", "lclavicle", (180, -30, -90), ("rx", "ry", "rz")),
    ("lradius", "lhumerus", (180, -30, -90), ("rx",)),
    ("lwrist", "lradius", (0, 90, 90), ("ry",)),
    ("lhand", "lwrist", (0, 90, 90), ("rx", "rz")),
    ("lfingers", "lhand", (0, 90, 90), ("rx",)),
    ("lthumb", "lwrist", (-90, 45, 0), ("rx", "rz")),
    ("rclavicle", "thorax", (0, 0, 0), ("ry", "rz")),
    ("rhumerus", "rclavicle", (180, 30, 90), ("rx", "ry", "rz")),
    ("rradius", "rhumerus", (180, 30, 90), ("rx",)),
    ("rwrist", "rradius", (0, -90, -90), ("ry",)),
    ("rhand", "rwrist", (0, -90, -90), ("rx", "rz")),
    ("rfingers", "rhand", (0, -90, -90), ("rx",)),
    ("rthumb", "rwrist", (-90, -45, 0), ("rx", "rz")),
)


@dataclasses.dataclass(frozen=True)
class AsfSkeleton:
    """What the exp-map conversion needs from an ASF file.

    ``axis_deg[name]``: the bone's ``axis`` angles (deg, applied X then Y then Z: C = Rz·Ry·Rx);
    ``dofs[name]``: its AMC degrees of freedom in file order; ``children[name]``: child bones in
    ``:hierarchy`` order (``"root"`` included).
    """

    axis_deg: dict[str, tuple[float, float, float]]
    dofs: dict[str, tuple[str, ...]]
    children: dict[str, tuple[str, ...]]

    def block_layout(self) -> list[str | None]:
        """Bone name per exp-map block: depth-first from the root, ``None`` for end sites."""
        layout: list[str | None] = []

        def visit(name: str) -> None:
            layout.append(name)
            kids = self.children.get(name, ())
            for child in kids:
                visit(child)
            if not kids:
                layout.append(None)

        visit("root")
        return layout


def cmu_skeleton() -> AsfSkeleton:
    """The built-in CMU skeleton (:data:`CMU_BONES`)."""
    children: dict[str, list[str]] = {}
    for name, parent, _, _ in CMU_BONES:
        children.setdefault(parent, []).append(name)
    return AsfSkeleton(axis_deg={name: tuple(map(float, axis)) for name, _, axis, _ in CMU_BONES},
                       dofs={name: dofs for name, _, _, dofs in CMU_BONES},
                       children={k: tuple(v) for k, v in children.items()})


def read_asf(path: str | Path) -> AsfSkeleton:
    """Read bone ``name``/``axis``/``dof`` entries and the ``:hierarchy`` of an Acclaim ASF file."""
    path = Path(path)
    try:
        text = path.read_text().replace("\r", "")
        bonedata = text.split(":bonedata", 1)[1].split(":hierarchy", 1)[0]
        hierarchy = text.split(":hierarchy", 1)[1]
    except (OSError, UnicodeDecodeError, IndexError) as exc:
        raise ClipImportError(path, f"unreadable ASF ({type(exc).__name__}: {exc})") from exc
    axis_deg, dofs = {}, {}
    for block in re.split(r"^\s*begin\s*$", bonedata, flags=re.M)[1:]:
        fields = {line.split()[0]: line.split()[1:] for line in block.splitlines() if line.split()}
        if "name" not in fields or len(fields.get("axis", ())) != 4 or fields["axis"][3].upper() != "XYZ":
            raise ClipImportError(path, f"bone entry without a name or an 'axis ax ay az XYZ' line: {block.strip()[:60]!r}")
        name = fields["name"][0]
        axis_deg[name] = tuple(float(a) for a in fields["axis"][:3])
        dofs[name] = tuple(d.lower() for d in fields.get("dof", ()))
    children = {}
    for line in re.split(r"^\s*end\s*$", hierarchy, maxsplit=1, flags=re.M)[0].splitlines():
        tokens = line.split()
        if tokens and tokens[0] != "begin":
            children[tokens[0]] = tuple(tokens[1:])
    unknown = sorted({c for kids in children.values() for c in kids} - set(axis_deg))
    if unknown or "root" not in children:
        raise ClipImportError(path, f"hierarchy names unknown bones {unknown} or has no root line")
    return AsfSkeleton(axis_deg=axis_deg, dofs=dofs, children=children)


def _euler_matrix(rx, ry, rz) -> np.ndarray:
    """Rz·Ry·Rx for angles in radians (broadcast over leading dims) -> [..., 3, 3]."""
    rx, ry, rz = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (rx, ry, rz)))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    return np.stack([
        np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
        np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
        np.stack([-sy, cy * sx, cy * cx], -1),
    ], -2)


def expmap_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle vectors [..., 3] -> rotation matrices [..., 3, 3]."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    safe = np.where(angle > 1e-12, angle, 1.0)
    sinc = np.where(angle > 1e-12, np.sin(safe) / safe, 1.0)
    cosc = np.where(angle > 1e-12, (1 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + sinc * k + cosc * (k @ k)


def matrix_to_euler_zyx(m: np.ndarray) -> np.ndarray:
    """Inverse of M = Rz·Ry·Rx on the principal branch (|ry| <= pi/2): [..., 3, 3] -> [..., 3] (rx, ry, rz)."""
    ry = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    rx = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    rz = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([rx, ry, rz], -1)


def matrix_to_euler_zxy(m: np.ndarray) -> np.ndarray:
    """Inverse of M = Rz·Rx·Ry on the principal branch (|rx| <= pi/2): [..., 3, 3] -> [..., 3] (rx, ry, rz)."""
    rx = np.arcsin(np.clip(m[..., 2, 1], -1.0, 1.0))
    ry = np.arctan2(-m[..., 2, 0], m[..., 2, 2])
    rz = np.arctan2(-m[..., 0, 1], m[..., 1, 1])
    return np.stack([rx, ry, rz], -1)


def other_euler_branch(angles: np.ndarray, middle: int) -> np.ndarray:
    """The second Euler triple of the same rotation: middle angle -> pi - a, the outer two + pi. [..., 3]."""
    other = angles + np.pi
    other[..., middle] = np.pi - angles[..., middle]
    return _wrap(other)


def _wrap(angles: np.ndarray) -> np.ndarray:
    return (angles + np.pi) % (2 * np.pi) - np.pi


def choose_euler_branch(angles: np.ndarray, middle: int, free: tuple[bool, bool, bool],
                        start_on_other: bool = False) -> np.ndarray:
    """Per frame, pick one of the two Euler branches of [N, 3] principal-branch angles (rad).

    A bone with fewer than 3 DoFs takes the branch whose missing angles are nearest zero. A
    3-DoF rotation starts on the principal branch (or the other one, ``start_on_other``) and then
    follows the branch nearest to the previous frame, as AMC writers keep angles continuous.
    """
    other = other_euler_branch(angles, middle)
    if not all(free):
        locked = ~np.asarray(free)
        use_other = np.abs(other[:, locked]).sum(1) < np.abs(angles[:, locked]).sum(1)
        return np.where(use_other[:, None], other, angles)
    chosen = angles.copy()
    if start_on_other:
        chosen[0] = other[0]
    for t in range(1, len(angles)):
        if np.abs(_wrap(other[t] - chosen[t - 1])).sum() < np.abs(_wrap(angles[t] - chosen[t - 1])).sum():
            chosen[t] = other[t]
    return chosen


def root_euler_from_expmap(v: np.ndarray) -> np.ndarray:
    """Root blocks [N, 3] -> AMC root angles [N, 3] (rx, ry, rz; rad), undoing the Z-X-Y composition.

    A Z-X-Y matrix has two Euler triples that are *different* AMC (Z-Y-X) rotations, mirror
    images in heading when upright. AMC files start on the Z-Y-X principal branch (|ry| <= 90°,
    ry being the heading about Y up) and then stay continuous; the same rule picks the triple here.
    """
    angles = matrix_to_euler_zxy(np.swapaxes(expmap_to_matrix(v), -1, -2))
    start_on_other = bool(np.abs(_wrap(angles[0, 1])) > np.pi / 2)
    return choose_euler_branch(angles, middle=0, free=(True, True, True), start_on_other=start_on_other)


def read_expmap_rows(path: str | Path) -> np.ndarray:
    """The numeric rows of an exp-map file with the rest-pose row 0 dropped: [N, 117] float64."""
    path = Path(path)
    try:
        lines = [(n, line) for n, line in enumerate(path.read_text().splitlines(), start=1) if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ClipImportError(path, f"unreadable exp-map file ({type(exc).__name__}: {exc})") from exc
    rows = []
    for number, line in lines:
        try:
            row = [float(x) for x in line.split(",")]
        except ValueError:
            raise ClipImportError(path, f"line {number} is not comma-separated numbers: {line[:40]!r}") from None
        if len(row) != EXPMAP_COLUMNS:
            raise ClipImportError(path, f"truncated or corrupt: line {number} has {len(row)} columns, "
                                        f"expected {EXPMAP_COLUMNS}")
        rows.append(row)
    if len(rows) < 3:
        raise ClipImportError(path, f"too short: {len(rows)} rows (row 0 is a rest pose; need at least 2 frames)")
    data = np.asarray(rows[1:], dtype=np.float64)
    if not np.isfinite(data).all():
        bad = int(np.argwhere(~np.isfinite(data).all(axis=1))[0, 0])
        raise ClipImportError(path, f"non-finite values on line {lines[bad + 1][0]}")
    return data


def expmap_frame_values(rows: np.ndarray, skeleton: AsfSkeleton | None = None) -> list[np.ndarray]:
    """Exp-map rows [N, 117] -> AMC frame values: per frame 62 numbers in ``_CMU_MOCAP_JOINT_ORDER``.

    Root position is copied (ASF units), every rotation becomes Euler angles in degrees; a bone's
    AMC rotation is M = C⁻¹·expm(v)ᵀ·C (README section 2) split as Rz·Ry·Rx; the root's
    expm(v)ᵀ is split as Rz·Rx·Ry (module docstring).
    """
    from dm_control.suite.utils import parse_amc

    skeleton = skeleton or cmu_skeleton()
    layout = skeleton.block_layout()
    if len(layout) != EXPMAP_BLOCKS:
        raise ValueError(f"skeleton gives {len(layout)} exp-map blocks, expected {EXPMAP_BLOCKS}")
    blocks = rows[:, 3:].reshape(len(rows), EXPMAP_BLOCKS, 3)
    euler_deg = {}
    for index, name in enumerate(layout):
        if name is None:
            continue
        if name == "root":  # composed as Rz·Rx·Ry in these files (module docstring)
            angles = root_euler_from_expmap(blocks[:, index])
        else:
            local = np.swapaxes(expmap_to_matrix(blocks[:, index]), -1, -2)
            c = _euler_matrix(*np.deg2rad(skeleton.axis_deg[name]))
            free = tuple(dof in skeleton.dofs[name] for dof in ("rx", "ry", "rz"))
            angles = choose_euler_branch(matrix_to_euler_zyx(c.T @ local @ c), middle=1, free=free)
        euler_deg[name] = dict(zip(("rx", "ry", "rz"), np.rad2deg(angles).T))
    columns = [rows[:, 0], rows[:, 1], rows[:, 2]] + [euler_deg["root"][k] for k in ("rx", "ry", "rz")]
    for joint in parse_amc._CMU_MOCAP_JOINT_ORDER[6:]:
        bone, dof = joint[:-2], joint[-2:]
        if dof not in skeleton.dofs.get(bone, ()):
            raise ValueError(f"skeleton has no DoF {dof} for bone {bone} (needed for {joint})")
        columns.append(euler_deg[bone][dof])
    values = np.stack(columns, axis=1)
    return list(values)


def load_expmap(path: str | Path, asf_path: str | Path | None = None) -> np.ndarray:
    """Import one CMU exp-map clip: qpos [T, 63] float64 at 33.3 Hz on the V2020 walker.

    ``asf_path``: an ASF file for the bone axes and hierarchy; by default the built-in CMU
    skeleton (the same in every CMU subject's ASF). Raises :class:`ClipImportError` naming the
    file for unreadable, truncated, non-finite or too-short clips.
    """
    skeleton = read_asf(asf_path) if asf_path is not None else cmu_skeleton()
    rows = read_expmap_rows(path)
    try:
        values = expmap_frame_values(rows, skeleton)
    except (ValueError, KeyError) as exc:
        raise ClipImportError(path, f"skeleton {asf_path or 'CMU built-in'} does not fit the exp-map layout: {exc}") from exc
    return amc_values_to_qpos(values, AMC_FPS, name=str(path))
