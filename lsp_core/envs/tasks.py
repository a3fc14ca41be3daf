"""Task logic on batch buffers: resets, task observations, rewards and events (paper App. B).

A task sees n environments at once. ``BatchEnv`` calls, per control step, ``evaluate(buf, datas)``
after the physics and ``observe(buf, rows, out)`` to fill its own observation keys; on an
episode end it calls ``reset(i, rng, model, data)`` for that environment only. Falling never
ends an episode unless a task says so (App. B). Positions "relative to the torso" are X/Y
offsets from the root body rotated into the heading frame (x forward, y left).
"""
from __future__ import annotations

import abc

import numpy as np

from lsp_core.envs import arenas, config, robot

try:  # the ufunc that np.clip ends in; np.clip itself first runs Python-level integer-bound checks (microseconds)
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    _clip = np.clip


def _norm(d: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(d, axis=-1)`` of a float64 array (the same operations, without its argument handling)."""
    return np.sqrt(np.add.reduce(d * d, axis=-1))


def _count_true(mask: np.ndarray) -> np.ndarray:
    """``np.sum(mask, axis=1)`` of a bool [n, k] (the same reduction and int dtype, without np.sum's wrapper)."""
    return np.add.reduce(mask, axis=1, dtype=np.int_)


class Task(abc.ABC):
    """Base: the robot starts upright at the origin facing +X, zero velocity, activations at the pose."""

    per_env_model = False  # True: geometry/sites change per episode, so each env gets a model copy
    kinematics = False  # True: BatchEnv gathers xquat and subtree_com (tracking reward)
    extra_geoms = np.zeros(0, int)  # geoms whose world position BatchEnv gathers into buf.geom_xpos
    obs_layout: dict[str, tuple[int, ...]] = {}
    info_keys: tuple[str, ...] = ()

    def __init__(self, cfg: config.TaskConfig, model) -> None:
        self.cfg, self.model, self.idx = cfg, model, robot.RobotIndex(model)
        self.start_qpos = robot.upright_qpos()
        self.obs_layout = {"ref_offset_xy": (2,), **type(self).obs_layout}

    def bind(self, n: int, rngs: list[np.random.Generator], models: list) -> None:
        self.n, self.rngs, self.models = n, rngs, models

    def reset(self, i: int, rng: np.random.Generator, model, data) -> None:
        data.qpos[:] = self.start_qpos
        data.qvel[:] = 0.0
        data.act[:] = self.idx.pose_to_activation(self.start_qpos)
        data.ctrl[:] = data.act

    def observe(self, buf: robot.StateBuffers, rows: np.ndarray | slice, out: dict) -> None:
        """Fill the task's keys of ``out`` for envs ``rows`` (an index array, or ``slice(None)`` for all)."""
        out["ref_offset_xy"][rows] = 0.0  # zero on transfer tasks (App. C)

    @abc.abstractmethod
    def evaluate(self, buf: robot.StateBuffers, datas: list):
        """-> reward [n], terminated [n] bool, truncated [n] bool (task-level), info {key: [n]}."""

    def _root(self, buf, rows=slice(None)):
        """Root position [n,3] and heading [n] (``robot.heading``, read from the two xmat entries it uses)."""
        return buf.xpos[rows, self.idx.root], robot.root_heading(buf, self.idx, rows)


class GoToTargets(Task):
    """Goals uniform in an area x area square; reward 1 within reach_m, then the next goal at once."""

    per_env_model = True
    obs_layout = {"targets": (4,)}
    info_keys = ("target_reached",)

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        self.goals = np.zeros((n, 2, 2))  # [current, next] X/Y
        self.markers = arenas.site_ids(self.model, "marker", 2)

    def _sample(self, rng) -> np.ndarray:
        half = self.cfg.area_m / 2
        return rng.uniform(-half, half, size=2)

    def _show(self, i: int) -> None:
        model = self.models[i]
        model.site_pos[self.markers, :2] = self.goals[i]
        model.site_pos[self.markers, 2] = 0.05
        model.site_rgba[self.markers[1], 3] = 0.25

    def reset(self, i, rng, model, data):
        super().reset(i, rng, model, data)
        self.goals[i] = [self._sample(rng), self._sample(rng)]
        self._show(i)

    def observe(self, buf, rows, out):
        super().observe(buf, rows, out)
        pos, yaw = self._root(buf, rows)
        rel = self.goals[rows] - pos[:, None, :2]
        out["targets"][rows] = robot.to_heading_frame(rel, yaw).reshape(-1, 4)

    def evaluate(self, buf, datas):
        reached = _norm(buf.xpos[:, self.idx.root, :2] - self.goals[:, 0]) < self.cfg.reach_m
        if np.count_nonzero(reached):
            for i in np.flatnonzero(reached):
                self.goals[i] = [self.goals[i, 1], self._sample(self.rngs[i])]
                self._show(i)
        no = np.zeros(self.n, bool)
        return reached.astype(np.float64), no, no, {"target_reached": reached.astype(np.float64)}


class GoToSphere(GoToTargets):
    """Goal on a circle of radius_m; reward -distance (m); within reach_m ends the episode (success)."""

    obs_layout = {"goal": (2,)}
    info_keys = ("success", "distance_m")

    def _sample(self, rng):
        angle = rng.uniform(-np.pi, np.pi)
        return self.cfg.radius_m * np.array([np.cos(angle), np.sin(angle)])

    def reset(self, i, rng, model, data):
        Task.reset(self, i, rng, model, data)
        goal = self._sample(rng)
        self.goals[i] = [goal, goal]
        self._show(i)

    def observe(self, buf, rows, out):
        Task.observe(self, buf, rows, out)
        pos, yaw = self._root(buf, rows)
        out["goal"][rows] = robot.to_heading_frame(self.goals[rows, 0] - pos[:, :2], yaw)

    def evaluate(self, buf, datas):
        dist = _norm(buf.xpos[:, self.idx.root, :2] - self.goals[:, 0])
        success = dist < self.cfg.reach_m
        return -dist, success, np.zeros(self.n, bool), {"success": success.astype(np.float64), "distance_m": dist}


class Gaps(Task):
    """Platforms and gaps of random length; +1 per newly reached platform; touching the floor between
    platforms (5 cm lower) gives -1 and ends the episode. Contacts are checked once per control step."""

    per_env_model = True
    obs_layout = {"gaps": (3,)}
    info_keys = ("platforms_reached", "gap_touched")

    def __init__(self, cfg, model):
        super().__init__(cfg, model)
        self.boxes = arenas.geom_ids(model, "platform", cfg.num_platforms + 1)
        self.floor = model.geom("groundplane").id

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        self.platform_starts = np.zeros((n, self.cfg.num_platforms))
        self.gap_starts = np.zeros((n, self.cfg.num_platforms))
        self.reached = np.zeros(n, int)

    def reset(self, i, rng, model, data):
        super().reset(i, rng, model, data)
        c, P = self.cfg, self.cfg.num_platforms
        gaps = c.scale * rng.uniform(c.min_gap_m, c.max_gap_m, size=P)
        sizes = c.scale * rng.uniform(c.min_platform_m, c.max_platform_m, size=P)
        x = c.scale * c.start_platform_m
        start_lo = -arenas.CORRIDOR_HALF_WIDTH_M
        hz = arenas.BOX_HALF_HEIGHT_M
        w = arenas.CORRIDOR_HALF_WIDTH_M
        arenas.set_box(model, self.boxes[0], ((start_lo + x) / 2, 0, -hz), ((x - start_lo) / 2, w, hz))
        for j in range(P):
            self.gap_starts[i, j] = x
            x += gaps[j]
            self.platform_starts[i, j] = x
            arenas.set_box(model, self.boxes[j + 1], (x + sizes[j] / 2, 0, -hz),
                           (sizes[j] / 2, arenas.CORRIDOR_HALF_WIDTH_M, hz))
            x += sizes[j]
        self.reached[i] = 0

    def observe(self, buf, rows, out):
        super().observe(buf, rows, out)
        x = buf.xpos[rows, self.idx.root, 0]
        out["gaps"][rows] = _next_two(x, self.gap_starts[rows], self.platform_starts[rows], self.reached[rows])

    def evaluate(self, buf, datas):
        x = buf.xpos[:, self.idx.root, 0]
        count = _count_true(self.platform_starts < x[:, None])
        reward = np.maximum(count - self.reached, 0).astype(np.float64)
        self.reached = np.maximum(self.reached, count)
        touched = np.array([np.count_nonzero(d.contact.geom[: d.ncon] == self.floor) > 0 for d in datas])
        reward[touched] = -1.0
        no = np.zeros(self.n, bool)
        return reward, touched, no, {"platforms_reached": self.reached.astype(np.float64),
                                     "gap_touched": touched.astype(np.float64)}


def _next_two(x, first, second, reached) -> np.ndarray:
    """[distance to next ``first`` edge, distance to next ``second`` edge, next not yet reached]. [n,3]."""
    n = len(x)
    out = np.zeros((n, 3))
    nf = _count_true(first < x[:, None])
    ns = _count_true(second < x[:, None])
    rows = np.arange(n)
    out[:, 0] = np.where(nf < first.shape[1], first[rows, np.minimum(nf, first.shape[1] - 1)] - x, 1.0)
    out[:, 1] = np.where(ns < second.shape[1], second[rows, np.minimum(ns, second.shape[1] - 1)] - x, 1.0)
    out[:, 2] = ns >= reached
    return out


class Stairs(Task):
    """10 stairs up, a top platform, 10 down (heights fixed, lengths random); +1 per newly reached
    stair (the root passing the stair's centre, as in Gehring et al. 2021)."""

    per_env_model = True
    obs_layout = {"stairs": (4,)}
    info_keys = ("stairs_reached",)

    def __init__(self, cfg, model):
        super().__init__(cfg, model)
        S = cfg.num_stairs
        self.boxes = np.append(arenas.geom_ids(model, "stair", S), model.geom("top").id)
        up = cfg.step_height_m * np.arange(1, S // 2 + 1)
        self.heights = np.concatenate([up, up[::-1], [up[-1]]])  # stairs then the top platform

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        S = self.cfg.num_stairs
        self.centers = np.zeros((n, S))
        self.lo = np.zeros((n, S + 1))
        self.hi = np.zeros((n, S + 1))
        self.reached = np.zeros(n, int)

    def reset(self, i, rng, model, data):
        super().reset(i, rng, model, data)
        c, S = self.cfg, self.cfg.num_stairs
        lengths = c.scale * rng.uniform(c.min_step_m, c.max_step_m, size=S)
        x, top = c.scale * c.start_m, 2 * c.scale * c.top_half_m
        for j in range(S):
            if j == S // 2:
                self.lo[i, S], self.hi[i, S] = x, x + top
                x += top
            self.lo[i, j], self.hi[i, j] = x, x + lengths[j]
            x += lengths[j]
        self.centers[i] = (self.lo[i, :S] + self.hi[i, :S]) / 2
        for j, geom in enumerate(self.boxes):
            half = (self.hi[i, j] - self.lo[i, j]) / 2
            h = self.heights[j] / 2
            arenas.set_box(model, geom, (self.lo[i, j] + half, 0, h), (half, arenas.CORRIDOR_HALF_WIDTH_M, h))
        self.reached[i] = 0

    def observe(self, buf, rows, out):
        super().observe(buf, rows, out)
        x = buf.xpos[rows, self.idx.root, 0]
        S, n = self.cfg.num_stairs, len(x)
        ns = _count_true(self.centers[rows] < x[:, None])
        r = np.arange(n)
        d1 = np.where(ns < S, self.centers[rows][r, np.minimum(ns, S - 1)] - x, 10.0)
        d2 = np.where(ns + 1 < S, self.centers[rows][r, np.minimum(ns + 1, S - 1)] - x, 20.0)
        rel_z = buf.xpos[rows, self.idx.root, 2] - self.surface_height(x, rows)
        out["stairs"][rows] = np.stack([d1, d2, ns >= self.reached[rows], rel_z], axis=1)

    def surface_height(self, x: np.ndarray, rows=slice(None)) -> np.ndarray:
        """Height (m) of the terrain under X positions [n] of envs ``rows`` (0 on the floor)."""
        covered = (self.lo[rows] <= x[:, None]) & (x[:, None] < self.hi[rows])
        return np.max(np.where(covered, self.heights, 0.0), axis=1)

    def evaluate(self, buf, datas):
        x = buf.xpos[:, self.idx.root, 0]
        count = _count_true(self.centers < x[:, None])
        reward = np.maximum(count - self.reached, 0).astype(np.float64)
        self.reached = np.maximum(self.reached, count)
        no = np.zeros(self.n, bool)
        return reward, no, no, {"stairs_reached": self.reached.astype(np.float64)}


class Butterflies(Task):
    """Spheres in an area x area square at 1.43-2.73 m; +1 per sphere the net (left hand) touches.

    A sphere counts as touched when the net's path during the control step passes within 0.25 m
    (net + sphere radius) of its centre. Observation: untouched spheres projected onto a unit
    sphere at the head, rasterised into
    cell_deg x cell_deg latitude/longitude cells (heading frame; rows latitude from -90 deg,
    columns longitude from -180 deg, 0 = straight ahead); each cell holds exp(-distance) of the
    closest sphere projected into it, 0 where none is.
    """

    per_env_model = True
    info_keys = ("caught",)

    def __init__(self, cfg, model):
        super().__init__(cfg, model)
        self.extra_geoms = np.array([model.geom(robot.PREFIX + "net").id])
        self.lat_cells, self.lon_cells = 180 // cfg.cell_deg, 360 // cfg.cell_deg
        self.obs_layout = {"ref_offset_xy": (2,), "butterflies": (self.lat_cells * self.lon_cells,)}
        self.sites = arenas.site_ids(model, "butterfly", cfg.num_spheres)
        self.touch_dist = arenas.NET_RADIUS_M + arenas.BUTTERFLY_RADIUS_M
        self.cell_rad = np.deg2rad(cfg.cell_deg)

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        self.spheres = np.zeros((n, self.cfg.num_spheres, 3))
        self.alive = np.zeros((n, self.cfg.num_spheres), bool)
        self.prev_net = np.zeros((n, 3))  # net position at the last observation (start of the next step)

    def reset(self, i, rng, model, data):
        super().reset(i, rng, model, data)
        c, k = self.cfg, self.cfg.num_spheres
        self.spheres[i, :, :2] = rng.uniform(-c.area_m / 2, c.area_m / 2, size=(k, 2))
        self.spheres[i, :, 2] = rng.uniform(c.min_height_m, c.max_height_m, size=k)
        self.alive[i] = True
        model.site_pos[self.sites] = self.spheres[i]
        model.site_rgba[self.sites, 3] = 1.0

    def raster(self, head: np.ndarray, yaw: np.ndarray, spheres: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """[n,3], [n], [n,K,3], [n,K] -> [n, lat_cells * lon_cells]."""
        n = len(head)
        rel = spheres - head[:, None]
        dist = _norm(rel)
        xy = robot.to_heading_frame(rel[..., :2], yaw)
        lon = np.arctan2(xy[..., 1], xy[..., 0])
        lat = np.arcsin(_clip(rel[..., 2] / np.maximum(dist, 1e-9), -1.0, 1.0))
        step = self.cell_rad
        col = _clip(((lon + np.pi) // step).astype(int), 0, self.lon_cells - 1)
        row = _clip(((lat + np.pi / 2) // step).astype(int), 0, self.lat_cells - 1)
        cells = np.arange(n)[:, None] * (self.lat_cells * self.lon_cells) + row * self.lon_cells + col
        out = np.zeros(n * self.lat_cells * self.lon_cells)
        np.maximum.at(out, cells[alive], np.exp(-dist[alive]))
        return out.reshape(n, -1)

    def observe(self, buf, rows, out):
        super().observe(buf, rows, out)
        _, yaw = self._root(buf, rows)
        head = buf.xpos[rows, self.idx.head]
        self.prev_net[rows] = buf.geom_xpos[rows, 0]
        out["butterflies"][rows] = self.raster(head, yaw, self.spheres[rows], self.alive[rows])

    def evaluate(self, buf, datas):
        # Swept test: the net's path over the control step (a segment) against each sphere, so a fast
        # swing through a sphere between two control steps still counts.
        start, end = self.prev_net[:, None], buf.geom_xpos[:, 0][:, None]
        path = end - start
        # np.add.reduce / logical_or.reduce: what np.sum / .any / .sum do, without their Python-level wrappers
        along = _clip(np.add.reduce((self.spheres - start) * path, axis=-1)
                        / np.maximum(np.add.reduce(path * path, axis=-1), 1e-12), 0, 1)
        closest = start + along[..., None] * path
        touched = self.alive & (_norm(self.spheres - closest) < self.touch_dist)
        self.alive &= ~touched
        for i in np.flatnonzero(np.logical_or.reduce(touched, axis=1)):
            self.models[i].site_rgba[self.sites[touched[i]], 3] = 0.0
        reward = np.add.reduce(touched, axis=1, dtype=np.int_).astype(np.float64)
        no = np.zeros(self.n, bool)
        return reward, no, no, {"caught": np.add.reduce(~self.alive, axis=1, dtype=np.int_).astype(np.float64)}
