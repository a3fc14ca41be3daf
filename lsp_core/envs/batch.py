"""``BatchEnv``: n humanoid environments stepped per call on raw MuJoCo (paper Sec. 2.3, 4, App. B).

The arena is compiled once per process (``lsp_core.envs.arenas``); each environment owns an
``MjData`` (and, for tasks with per-episode geometry, a copy of the compiled ``MjModel``), so
resets only write arrays and never recompile.
"""
from __future__ import annotations

import copy
import time

import mujoco
import numpy as np

from lsp_core.envs import arenas, config, robot, tasks, tracking

NUM_ACTIONS = 56
_ALL_ROWS = slice(None)
_BADQPOS, _BADQVEL, _BADQACC = (int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                 mujoco.mjtWarning.mjWARN_BADQACC))


def make_task(cfg: config.TaskConfig, store=None) -> tasks.Task:
    """The task object for a config, on its (cached) compiled arena."""
    if isinstance(cfg, config.TrackingConfig):
        return tracking.Tracking(cfg, arenas.flat_model(), store=store)
    if isinstance(cfg, config.GoToTargetsConfig):
        return tasks.GoToTargets(cfg, arenas.flat_model(markers=2))
    if isinstance(cfg, config.GoToSphereConfig):
        return tasks.GoToSphere(cfg, arenas.flat_model(markers=2))
    if isinstance(cfg, config.GapsConfig):
        return tasks.Gaps(cfg, arenas.gaps_model(cfg.num_platforms))
    if isinstance(cfg, config.StairsConfig):
        return tasks.Stairs(cfg, arenas.stairs_model(cfg.num_stairs))
    if isinstance(cfg, config.ButterfliesConfig):
        return tasks.Butterflies(cfg, arenas.flat_model(butterflies=cfg.num_spheres))
    raise ValueError(f"no task for config {type(cfg).__name__}")


class BatchEnv:
    """n instances of one task, stepped together; numpy arrays in and out; auto-reset.

    Call sequence::

        env = BatchEnv("gaps", n=16, seed=0)          # or a TaskConfig; task_kwargs override fields
        obs = env.reset()                             # dict of float32 [n, ...]
        obs, reward, terminated, truncated, info = env.step(actions)   # actions [n, 56] in [-1, 1]

    - ``obs["proprio"]`` [n, 218] in ``robot.PROPRIO_LAYOUT`` order, ``obs["ref_offset_xy"]`` [n, 2]
      (zero on transfer tasks) and the task's keys (``env.obs_layout``; docs/envs.md).
    - Actions follow the actuator order ``env.actuator_names`` (sorted by name, not qpos order),
      clipped to [-1, 1] by MuJoCo's ctrlrange. Wrong shapes or NaN/inf raise ValueError naming
      the task and the env index, before anything is stepped.
    - ``reward`` float64 [n]; ``terminated`` / ``truncated`` bool [n] (truncated: time limit
      ``max_steps`` or, for tracking, the clip's end). Finished envs are reset inside ``step``:
      the returned obs is the new episode's first; ``info["final_obs"]`` holds the finished
      episode's last obs for those rows (all rows present, only done rows meaningful).
    - ``info``: the task's reward terms / event counters as float64 [n] (``env.info_keys``),
      ``episode_step`` [n] (steps taken in the finished or running episode), ``physics_unstable``
      [n] (1 where MuJoCo found NaN/inf/huge values and reset the simulation; that episode is
      truncated with reward 0).
    - Physics state for callers computing goals (the high level): ``qpos`` [n,63], ``qvel``
      [n,62], ``root_pos`` [n,3], ``heading`` [n] (rad from +X), all copies;
      ``set_state(i, qpos, qvel, act=None)`` places env i (tests, planning); ``observe()`` recomputes obs.

    Each env draws from its own generator spawned from ``seed``, so the same seed gives the same
    episodes. One control step is 6 physics steps of 0.005 s: ``mj_step2``, ``mj_step`` x 5 and
    ``mj_step1``, so positions, velocities and position/velocity sensors in mjData match the
    returned qpos/qvel (dm_control's convention) at the cost of exactly 6 ``mj_step``.
    """

    def __init__(self, task: str | config.TaskConfig, n: int, seed: int = 0, clip_store=None, **task_kwargs) -> None:
        if int(n) < 1:
            raise ValueError(f"BatchEnv: n must be >= 1, got {n}")
        self.cfg = config.make_config(task, **task_kwargs)
        self.name = self.cfg.name
        self.n = n = int(n)
        self.task = make_task(self.cfg, store=clip_store)
        base = self.task.model
        self.models = [copy.copy(base) for _ in range(n)] if self.task.per_env_model else [base] * n
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]
        self.idx = self.task.idx
        self.actuator_names = self.idx.actuator_names
        self.buf = robot.StateBuffers(base, n, self.task.extra_geoms)
        self.task.bind(n, self.rngs, self.models)
        self.obs_layout = {"proprio": (robot.PROPRIO_SIZE,), **self.task.obs_layout}
        self.info_keys = tuple(self.task.info_keys)
        self._obs = {k: np.zeros((n,) + shape, np.float32) for k, shape in self.obs_layout.items()}
        self.episode_step = np.zeros(n, int)
        self._all = np.arange(n)
        self._unstable = np.zeros(n, bool)
        self._kin = self.task.kinematics
        self.buf.bind(self.datas, self._kin)
        # mjData arrays are views that stay valid for the data's life: look them up once, not per step
        self._ctrl = [d.ctrl for d in self.datas]
        self._warnings = [d.warning.number for d in self.datas]
        self.physics_s = 0.0  # cumulative wall time inside the MuJoCo calls of step() (for benchmarks)

    # -- state -------------------------------------------------------------------------------
    @property
    def qpos(self) -> np.ndarray:
        return self.buf.qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        return self.buf.qvel.copy()

    @property
    def root_pos(self) -> np.ndarray:
        return self.buf.xpos[:, self.idx.root].copy()

    @property
    def heading(self) -> np.ndarray:
        return robot.heading(self.buf.xmat[:, self.idx.root].reshape(-1, 3, 3))

    def set_state(self, i: int, qpos, qvel=None, act=None) -> dict:
        """Place env i at qpos (and qvel / act, default zero / unchanged); returns the new obs."""
        qpos = np.asarray(qpos, float)
        qvel = np.zeros(self.models[i].nv) if qvel is None else np.asarray(qvel, float)
        if qpos.shape != (self.models[i].nq,) or qvel.shape != (self.models[i].nv,):
            raise ValueError(f"{self.name}: set_state({i}) needs qpos [{self.models[i].nq}] and qvel "
                             f"[{self.models[i].nv}], got {qpos.shape} and {qvel.shape}")
        if not (np.isfinite(qpos).all() and np.isfinite(qvel).all()):
            raise ValueError(f"{self.name}: set_state({i}): qpos and qvel must be finite")
        d = self.datas[i]
        d.qpos[:], d.qvel[:] = qpos, qvel
        if act is not None:
            d.act[:] = act
        mujoco.mj_forward(self.models[i], d)
        self.buf.gather_bound(i)
        return self.observe()

    # -- episodes -----------------------------------------------------------------------------
    def _reset_env(self, i: int) -> None:
        m, d = self.models[i], self.datas[i]
        # The task writes qpos, qvel, act and ctrl; nothing else carries state between episodes here
        # (no applied forces, mocap bodies or plugins), so a full mj_resetData is not needed.
        d.time = 0.0
        d.qacc_warmstart[:] = 0.0
        self.task.reset(i, self.rngs[i], m, d)
        mujoco.mj_forward(m, d)
        self.buf.gather_bound(i)
        self.episode_step[i] = 0

    def seed_env(self, i: int, seed: int) -> None:
        """Re-seed env i as if it were ``BatchEnv(task, 1, seed)``'s only env (takes effect at its next reset),
        so env i of a batch and a single env seeded alike run the same episodes (Gymnasium's vector seeding)."""
        self.rngs[i] = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(1)[0])

    def start_episode(self, i: int, *where) -> None:
        """Start env i's episode at a state the task chooses from ``where`` (tracking: ``clip_id, frame``;
        ``Tracking.start_at``) instead of a random one; call ``observe()`` afterwards for the obs."""
        if not hasattr(self.task, "start_at"):
            raise ValueError(f"{self.name}: the task has no start_at; episodes can only start at random")
        m, d = self.models[i], self.datas[i]
        d.time = 0.0
        d.qacc_warmstart[:] = 0.0
        self.task.start_at(i, d, *where)
        mujoco.mj_forward(m, d)
        self.buf.gather_bound(i)
        self.episode_step[i] = 0

    def reset(self) -> dict:
        """Start a new episode in every env; returns obs (a fresh dict of float32 arrays)."""
        for i in range(self.n):
            self._reset_env(i)
        return self.observe()

    def reset_env(self, i: int) -> dict:
        """Start a new episode in env i only; returns obs of all envs."""
        self._reset_env(i)
        return self.observe()

    def observe(self, rows: np.ndarray | None = None) -> dict:
        """Observations of ``rows`` (default all) from the buffers; returns copies of all rows."""
        rows = self._all if rows is None else rows
        robot.proprioception(self.buf, self.idx, self._obs_rows("proprio", rows), rows)
        self.task.observe(self.buf, rows, self._obs)
        return {k: v.copy() for k, v in self._obs.items()}

    def _obs_rows(self, key, rows):
        if rows is self._all:
            return self._obs[key]
        return _RowWriter(self._obs[key], rows)

    # -- stepping -----------------------------------------------------------------------------
    def check_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.n, NUM_ACTIONS):
            raise ValueError(f"{self.name}: actions must have shape ({self.n}, {NUM_ACTIONS}), got {a.shape}")
        if np.count_nonzero(np.isfinite(a)) != a.size:  # count_nonzero: no Python-level wrapper, unlike .all()
            i, j = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"{self.name}: env {i} action {j} ({self.actuator_names[j]}) is {a[i, j]}; "
                             f"actions must be finite")
        return a

    def _physics(self, actions: np.ndarray) -> np.ndarray:
        """Step every env; returns a bool [n] of envs whose simulation blew up (MuJoCo reset them)."""
        gather, clock, substeps = self.buf.gather_bound, time.perf_counter, config.SUBSTEPS - 1
        step1, step2, step = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_step
        spent, unstable = 0.0, self._unstable
        for i, (m, d, ctrl, count) in enumerate(zip(self.models, self.datas, self._ctrl, self._warnings)):
            ctrl[:] = actions[i]
            t0 = clock()
            step2(m, d)
            step(m, d, substeps)
            step1(m, d)
            spent += clock() - t0
            # On NaN/inf/huge qpos, qvel or qacc MuJoCo calls mj_resetData and counts a warning;
            # the counts are cleared whenever seen, so any count means "this step".
            if count[_BADQPOS] or count[_BADQVEL] or count[_BADQACC]:
                unstable[i] = True
                count[[_BADQPOS, _BADQVEL, _BADQACC]] = 0
            else:
                unstable[i] = False
            gather(i)
        self.physics_s += spent
        return unstable

    def step(self, actions):
        """One control step (0.03 s) of every env; see the class docstring for what comes back."""
        actions = self.check_actions(actions)
        unstable = self._physics(actions)
        reward, terminated, truncated, info = self.task.evaluate(self.buf, self.datas)
        self.episode_step += 1
        if np.count_nonzero(unstable):  # the state is MuJoCo's reset pose, not a task outcome: no reward, cut the episode
            reward = np.where(unstable, 0.0, reward)
            terminated = terminated & ~unstable
            truncated = truncated | unstable
        truncated = (truncated | (self.episode_step >= self.cfg.max_steps)) & ~terminated
        info = dict(info, episode_step=self.episode_step.astype(np.float64), physics_unstable=unstable.astype(np.float64))
        robot.proprioception(self.buf, self.idx, self._obs["proprio"])
        self.task.observe(self.buf, _ALL_ROWS, self._obs)  # a slice: views, not fancy-index copies
        ended = terminated | truncated
        if np.count_nonzero(ended):
            info["final_obs"] = {k: v.copy() for k, v in self._obs.items()}
            done = np.flatnonzero(ended)
            for i in done:
                self._reset_env(i)
            self.observe(done)
        return {k: v.copy() for k, v in self._obs.items()}, reward, terminated, truncated, info


class _RowWriter:
    """``out[:, a:b] = x`` writes into ``target[rows, a:b]`` (lets proprioception fill a subset)."""

    def __init__(self, target: np.ndarray, rows: np.ndarray) -> None:
        self.target, self.rows = target, rows

    def __setitem__(self, key, value) -> None:
        cols = key[1] if isinstance(key, tuple) else slice(None)
        self.target[self.rows, cols] = value
