"""Mocap tracking for low-level pre-training (paper Sec. 2.3, App. C; CoMic, Hasenclever et al. 2020).

An episode starts at a random (clip, frame) pair, uniform over all frames that leave at least
``min_steps`` steps, with qpos from the reference, qvel by finite differences and actuator
activations preset to the reference pose. After each control step the time index advances
and the walker is scored against the reference frame at the new index with the CoMic reward
(``lsp_core.envs.rewards``); the episode terminates when the termination error exceeds 0.3
and is truncated at the clip's last frame.

Observation keys besides ``proprio``:
- ``latent`` [32]: the reference's latent z_{t+k} = tanh(mu_{t+k}) (the store keeps the pre-tanh
  posterior mean, App. C.2; k = ``latent_offset``, clamped to the clip's last frame); zeros when
  ``use_latents`` is False;
- ``ref_offset_xy`` [2]: world X/Y of the current reference root minus the walker's root;
- ``future_root`` [3 S]: world X/Y/Z of the reference root at t + s minus the walker's root, for
  each s in ``future_root_steps`` (clamped to the last frame); for the value function (App. C).
"""
from __future__ import annotations

import numpy as np

from lsp_core.envs import config, reference, rewards, robot
from lsp_core.envs.tasks import Task

LATENT_DIM = 32


class MissingLatentsForTracking(FileNotFoundError):
    """The clip store lacks the latents the tracking task feeds the policy."""


class Tracking(Task):
    kinematics = True
    info_keys = rewards.REWARD_TERMS + ("termination_error", "clip_end")

    def __init__(self, cfg: config.TrackingConfig, model, store=None) -> None:
        super().__init__(cfg, model)
        from lsp_core.mocap.store import ClipStore

        self.store = store if store is not None else ClipStore(cfg.store)
        ids = self.store.ids(None if cfg.split == "all" else cfg.split)
        if not ids:
            raise ValueError(f"clip store {cfg.store}: no clips in split {cfg.split!r}")
        if cfg.use_latents:
            missing = [c for c in ids if not self.store.has_latents(c)]
            if missing:
                raise MissingLatentsForTracking(
                    f"clip store {cfg.store}: no latents for {len(missing)} of {len(ids)} clips (first: {missing[0]}); "
                    f"the tracking task feeds z_(t+k) to the policy: make them with "
                    f"`lsp encode --run VAE_RUN --data {cfg.store}` "
                    f"(or pass use_latents=False)")
        frames = np.array([int(self.store.info(c)["frames"]) for c in ids])
        keep = frames >= cfg.min_steps + 2
        if not keep.any():
            raise ValueError(f"clip store {cfg.store}: every clip is shorter than min_steps + 2 = {cfg.min_steps + 2}")
        self.clip_ids = [c for c, k in zip(ids, keep) if k]
        self.num_starts = frames[keep] - 1 - cfg.min_steps
        self.cum_starts = np.cumsum(self.num_starts)
        self.dt_s = config.CONTROL_DT_S
        self._cache: dict[str, reference.ClipReference] = {}
        S = len(cfg.future_root_steps)
        self.obs_layout = {"latent": (LATENT_DIM,), "ref_offset_xy": (2,), "future_root": (3 * S,)}
        self.future = np.asarray(cfg.future_root_steps)

    def clip(self, clip_id: str) -> reference.ClipReference:
        """The reference of a clip (built once, cached)."""
        if clip_id not in self._cache:
            mu = np.tanh(self.store.latents(clip_id)[0]) if self.cfg.use_latents else None
            self._cache[clip_id] = reference.build_reference(self.model, self.idx, clip_id, self.store.qpos(clip_id),
                                                             self.dt_s, mu)
        return self._cache[clip_id]

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        self.refs: list[reference.ClipReference | None] = [None] * n
        self.t = np.zeros(n, int)

    def reset(self, i, rng, model, data):
        k = int(rng.integers(self.cum_starts[-1]))
        c = int(np.searchsorted(self.cum_starts, k, side="right"))
        start = k - (self.cum_starts[c - 1] if c else 0)
        self.start_at(i, data, self.clip_ids[c], int(start))

    def start_at(self, i: int, data, clip_id: str, frame: int) -> None:
        """Put env i on ``clip_id`` at ``frame`` (state from the reference); BatchEnv runs mj_forward."""
        ref = self.clip(clip_id)
        if not 0 <= frame < ref.frames - 1:
            raise ValueError(f"tracking: frame {frame} outside clip {clip_id!r} (0..{ref.frames - 2})")
        self.refs[i], self.t[i] = ref, frame
        data.qpos[:] = ref.qpos[frame]
        data.qvel[:] = ref.qvel[frame]
        data.act[:] = ref.activation[frame]
        data.ctrl[:] = ref.activation[frame]

    def _reference_at(self, rows, offset=0) -> dict:
        refs = [self.refs[i] for i in rows]
        ts = [min(self.t[i] + offset, r.frames - 1) for i, r in zip(rows, refs)]
        return {
            "center_of_mass": np.stack([r.center_of_mass[t] for r, t in zip(refs, ts)]),
            "joints_velocity": np.stack([r.qvel[t, 6:] for r, t in zip(refs, ts)]),
            "appendages": np.stack([r.appendages[t] for r, t in zip(refs, ts)]),
            "body_quaternions": np.stack([r.body_quaternions[t] for r, t in zip(refs, ts)]),
            "body_positions": np.stack([r.body_positions[t] for r, t in zip(refs, ts)]),
            "joints": np.stack([r.qpos[t, 7:] for r, t in zip(refs, ts)]),
        }

    def walker_features(self, buf: robot.StateBuffers, rows=slice(None)) -> dict:
        """The walker's reward features from the batch buffers (dm_control ``get_features`` names)."""
        idx = self.idx
        xmat_root = buf.xmat[rows, idx.root].reshape(-1, 3, 3)
        return {
            "center_of_mass": buf.subtree_com[rows, idx.root],
            "joints_velocity": buf.qvel[rows][:, idx.hinge_dof],
            "appendages": robot.appendages_egocentric(buf.xpos[rows], xmat_root, idx),
            "body_quaternions": buf.xquat[rows][:, idx.tracking_bodies],
            "body_positions": buf.xpos[rows][:, idx.tracking_bodies],
            "joints": buf.qpos[rows][:, idx.hinge_qpos],
        }

    def score(self, buf: robot.StateBuffers) -> tuple[dict, np.ndarray]:
        """CoMic terms against the reference at the current time index, and the termination error."""
        walker, ref = self.walker_features(buf), self._reference_at(range(self.n))
        error = rewards.termination_error(walker["body_positions"], ref["body_positions"], walker["joints"], ref["joints"])
        return rewards.comic_terms(walker, ref, error, self.cfg.termination_error_threshold), error

    def evaluate(self, buf, datas):
        self.t += 1
        terms, error = self.score(buf)
        reward = sum(terms.values())
        terminated = error > self.cfg.termination_error_threshold
        clip_end = np.array([t >= r.frames - 1 for t, r in zip(self.t, self.refs)])
        info = {**terms, "termination_error": error, "clip_end": clip_end.astype(np.float64)}
        return reward, terminated, clip_end & ~terminated, info

    def observe(self, buf, rows, out):
        rows = np.asarray(rows)
        root = buf.xpos[rows, self.idx.root]
        refs = [self.refs[i] for i in rows]
        last = np.array([r.frames - 1 for r in refs])
        t = self.t[rows]
        if self.cfg.use_latents:
            out["latent"][rows] = np.stack([r.mu[min(tt + self.cfg.latent_offset, e)] for r, tt, e in zip(refs, t, last)])
        else:
            out["latent"][rows] = 0.0
        out["ref_offset_xy"][rows] = np.stack([r.qpos[tt, :2] for r, tt in zip(refs, t)]) - root[:, :2]
        fut = np.minimum(t[:, None] + self.future, last[:, None])
        future_root = np.stack([r.qpos[f, :3] for r, f in zip(refs, fut)]) - root[:, None]
        out["future_root"][rows] = future_root.reshape(len(rows), -1)
