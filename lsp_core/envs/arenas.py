"""Task arenas in MJCF (dm_control's mjcf and arena tools), compiled once per process.

Each arena holds the V2020 walker (``lsp_core.body.humanoid``) on a free joint, plus task objects
(paper App. B): gap platforms, stair boxes, butterflies (sites) and the net fixed to the left
hand, goal markers (sites). Geometry that is randomised per episode (platform and stair
lengths, sphere and goal positions) is written into a per-environment copy of the compiled
``MjModel`` at reset, so resets never recompile. The physics timestep is set to 0.005 s
(6 substeps per 0.03 s control step); the walker's own default is 0.002 s.
"""
from __future__ import annotations

import functools

import mujoco
import numpy as np

from lsp_core.body import humanoid

PHYSICS_DT_S = 0.005
CORRIDOR_HALF_WIDTH_M = 4.0  # Gaps / Stairs corridor (Gehring et al. 2021: 8 m wide)
GAP_DEPTH_M = 0.05  # the area between platforms lies 5 cm below the platform tops
BOX_HALF_HEIGHT_M = 0.1
NET_RADIUS_M = 0.15
NET_HANDLE_M = 0.5
BUTTERFLY_RADIUS_M = 0.1
MARKER_RADIUS_M = 0.25


def _floor_arena(floor_z: float = 0.0):
    from dm_control.locomotion.arenas import floors

    arena = floors.Floor(size=(100.0, 100.0))
    if floor_z:
        arena.mjcf_model.find("geom", "groundplane").pos = (0.0, 0.0, floor_z)
    return arena


def _attach(arena, walker) -> None:
    walker.create_root_joints(arena.attach(walker))


def _compile(mjcf_model) -> mujoco.MjModel:
    model = humanoid.compile_mjcf(mjcf_model)
    model.opt.timestep = PHYSICS_DT_S
    if model.nq != humanoid.NQ:
        raise RuntimeError(f"arena adds joints: nq {model.nq} != {humanoid.NQ}")
    return model


def add_net(walker) -> None:
    """A light net on a handle, fixed to the left hand (Butterflies, App. B); it collides with nothing."""
    hand = walker.mjcf_model.find("body", "lhand")
    # The hand's fingers point along its local -y axis.
    hand.add("geom", name="net_handle", type="capsule", fromto=(0, -0.05, 0, 0, -0.05 - NET_HANDLE_M, 0),
             size=(0.01,), mass=0.02, contype=0, conaffinity=0, rgba=(0.45, 0.3, 0.15, 1))
    hand.add("geom", name="net", type="sphere", pos=(0, -0.05 - NET_HANDLE_M - NET_RADIUS_M, 0),
             size=(NET_RADIUS_M,), mass=0.02, contype=0, conaffinity=0, rgba=(0.9, 0.9, 0.9, 0.35))


def _add_sites(worldbody, prefix: str, count: int, radius: float, rgba) -> None:
    for i in range(count):
        worldbody.add("site", name=f"{prefix}{i}", type="sphere", size=(radius,), pos=(0, 0, -10), rgba=rgba)


@functools.lru_cache(maxsize=None)
def flat_model(markers: int = 0, butterflies: int = 0) -> mujoco.MjModel:
    """Flat floor; ``markers`` goal sites (``marker<i>``); ``butterflies`` spheres and the net."""
    walker = humanoid.make_walker()
    if butterflies:
        add_net(walker)
    arena = _floor_arena()
    _attach(arena, walker)
    wb = arena.mjcf_model.worldbody
    _add_sites(wb, "marker", markers, MARKER_RADIUS_M, (0.2, 0.8, 0.2, 0.6))
    _add_sites(wb, "butterfly", butterflies, BUTTERFLY_RADIUS_M, (0.95, 0.6, 0.1, 1.0))
    return _compile(arena.mjcf_model)


def _box(worldbody, name: str, rgba) -> None:
    """A box geom in its own static body (``name``), so MuJoCo's broadphase bounds it separately."""
    body = worldbody.add("body", name=name, pos=(0, 0, -10))
    body.add("geom", name=name, type="box", size=(0.5, CORRIDOR_HALF_WIDTH_M, BOX_HALF_HEIGHT_M),
             rgba=rgba, contype=1, conaffinity=1)


@functools.lru_cache(maxsize=None)
def gaps_model(num_platforms: int) -> mujoco.MjModel:
    """Start platform ``platform0`` and ``num_platforms`` platforms; the floor lies 5 cm lower."""
    walker = humanoid.make_walker()
    arena = _floor_arena(floor_z=-GAP_DEPTH_M)
    arena.mjcf_model.find("geom", "groundplane").rgba = (0.8, 0.25, 0.1, 1)
    _attach(arena, walker)
    for i in range(num_platforms + 1):
        o = 0.1 * (i % 2)
        _box(arena.mjcf_model.worldbody, f"platform{i}", (0.2 + o, 0.3 + o, 0.4 + o, 1))
    return _compile(arena.mjcf_model)


@functools.lru_cache(maxsize=None)
def stairs_model(num_stairs: int) -> mujoco.MjModel:
    """``num_stairs`` stair boxes ``stair<i>`` and a top platform ``top`` on a flat floor."""
    walker = humanoid.make_walker()
    arena = _floor_arena()
    _attach(arena, walker)
    for i in range(num_stairs):
        _box(arena.mjcf_model.worldbody, f"stair{i}", (0.8, 0.9, 0.8, 1) if i % 2 == 0 else (0.6, 0.6, 0.6, 1))
    _box(arena.mjcf_model.worldbody, "top", (0.8, 0.9, 0.8, 1))
    return _compile(arena.mjcf_model)


def set_box(model: mujoco.MjModel, geom: int, center, half_size) -> None:
    """Move/resize a box made by ``_box`` in a (per-env) model copy, keeping its collision bounds
    (rbound, aabb and its body's one-node BVH) valid."""
    half_size = np.asarray(half_size, float)
    body = model.geom_bodyid[geom]
    model.body_pos[body] = center
    model.geom_size[geom] = half_size
    model.geom_rbound[geom] = float(np.linalg.norm(half_size))
    model.geom_aabb[geom, 3:] = half_size
    model.bvh_aabb[model.body_bvhadr[body], 3:] = half_size


def geom_ids(model: mujoco.MjModel, prefix: str, count: int) -> np.ndarray:
    return np.array([model.geom(f"{prefix}{i}").id for i in range(count)])


def site_ids(model: mujoco.MjModel, prefix: str, count: int) -> np.ndarray:
    return np.array([model.site(f"{prefix}{i}").id for i in range(count)], dtype=int)
