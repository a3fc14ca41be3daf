"""Mocap tracking for low-level pre-training (paper Sec. 2.3, App. C; CoMic, Hasenclever et al. 2020).

An episode starts at a random (clip, frame) pair, uniform over all frames that leave at least
``min_steps`` steps, with qpos from the reference, qvel by finite differences and actuator
activations preset to the reference pose. After each control step the time index advances
and the walker is scored against the reference frame at the new index with the CoMic reward
(``lsp_core.envs.rewards``); the episode terminates when the termination error exceeds 0.3
and is truncated at the clip's last frame.

Long-horizon references (``TrackingConfig.continuations``, :mod:`lsp_core.lowlevel.continuations`): each entry of
the file becomes one more clip, ``<source>~c<j>``, whose frames are the source clip's followed by a prior-sampled,
VAE-decoded continuation; it starts like any clip (uniform over its frames, so a share of episodes runs from the
source's own frames through the seam). At frames past the seam an episode ends on a fall (root below
``fall_root_height_m``) instead of the termination-error cut, and the CoMic termination term is floored at 0 there
(otherwise a large error would pay the policy to fall). ``info["continued"]`` marks those steps.

Observation keys besides ``proprio``:
- ``latent`` [32]: the reference's latent z_{t+k} = tanh(mu_{t+k}) (``lsp encode`` keeps the pre-tanh
  posterior mean in the VAE run ``vae_run``, App. C.2; k = the encoder's half width from that run's
  latents/meta.json, see :func:`tracking_offset`; clamped to the clip's last frame); zeros when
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


_FLAT_FIELDS = {"qpos": (63,), "qvel": (62,), "body_positions": (31, 3), "body_quaternions": (31, 4),
                "center_of_mass": (3,), "appendages": (5, 3), "activation": (56,), "mu": (LATENT_DIM,)}


class MissingLatentsForTracking(FileNotFoundError):
    """The clip store lacks the latents the tracking task feeds the policy."""


def tracking_offset(meta: dict, configured: int | None, where: str = "the latents") -> int:
    """k of z_{t+k} (Sec. 2.3): the encoder half width recorded in the latents' meta.json; a configured k that differs
    is refused with both values (the policy would see latents k' frames ahead while each encodes +-k frames)."""
    if "encoder_half_width" not in meta:
        raise ValueError(f"{where}: meta.json records no encoder_half_width; re-run `lsp encode`")
    k = int(meta["encoder_half_width"])
    if configured is not None and int(configured) != k:
        raise ValueError(f"TrackingConfig.latent_offset = {configured}, but the VAE that encoded {where} has encoder "
                         f"half width k = {k} (meta.json); pi_lo sees z_(t+k): leave latent_offset unset or make it {k}")
    return k


class Tracking(Task):
    kinematics = True
    info_keys = rewards.REWARD_TERMS + ("termination_error", "clip_end", "continued")

    def __init__(self, cfg: config.TrackingConfig, model, store=None) -> None:
        super().__init__(cfg, model)
        from lsp_core.mocap.store import ClipStore

        self.store = store if store is not None else ClipStore(cfg.store)
        ids = self.store.ids(None if cfg.split == "all" else cfg.split)
        if not ids:
            raise ValueError(f"clip store {cfg.store}: no clips in split {cfg.split!r}")
        self.latent_offset = 0 if cfg.latent_offset is None else int(cfg.latent_offset)
        if cfg.use_latents:
            if cfg.vae_run:
                self.store = self.store.with_latents(cfg.vae_run)
            if self.store.latents_dir is None:
                raise MissingLatentsForTracking(
                    f"clip store {cfg.store}: the tracking task feeds z_(t+k) to the policy: name the VAE run whose latents"
                    f" to use (vae_run; `lsp encode --run-dir VAE_RUN --data {cfg.store}` writes them) or use_latents=False")
            meta = self.store.latents_meta(cfg.vae_run or None)
            self.latent_offset = tracking_offset(meta, cfg.latent_offset, str(self.store.latents_dir))
            missing = [c for c in ids if not self.store.has_latents(c)]
            if missing:
                raise MissingLatentsForTracking(
                    f"clip store {cfg.store}: no latents for {len(missing)} of {len(ids)} clips (first: {missing[0]}); "
                    f"the tracking task feeds z_(t+k) to the policy: make them with "
                    f"`lsp encode --run-dir VAE_RUN --data {cfg.store}` "
                    f"(or pass use_latents=False)")
        frames = np.array([int(self.store.info(c)["frames"]) for c in ids])
        keep = frames >= cfg.min_steps + 2
        if not keep.any():
            raise ValueError(f"clip store {cfg.store}: every clip is shorter than min_steps + 2 = {cfg.min_steps + 2}")
        self.clip_ids = [c for c, k in zip(ids, keep) if k]
        self.frames = frames[keep]
        self.seams = self.frames.copy()              # frames from here on are a continuation (none in a real clip)
        self._extensions: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        if cfg.continuations:
            self._add_continuations(cfg.continuations)
        self._clip_index = {c: k for k, c in enumerate(self.clip_ids)}
        self.offsets = np.concatenate([[0], np.cumsum(self.frames)[:-1]])
        self._flat = {k: np.zeros((int(self.frames.sum()),) + shape) for k, shape in _FLAT_FIELDS.items()}
        self.num_starts = self.frames - 1 - cfg.min_steps
        self.cum_starts = np.cumsum(self.num_starts)
        continued = self.seams < self.frames
        # a reset picks a continued clip with probability continuation_share (uniform over its start frames), else a
        # real clip; without continuations every start is on a real clip
        self._start_groups = [np.flatnonzero(~continued), np.flatnonzero(continued)]
        self._group_cum = [np.cumsum(self.num_starts[g]) for g in self._start_groups]
        self.dt_s = config.CONTROL_DT_S
        self._cache: dict[str, reference.ClipReference] = {}
        S = len(cfg.future_root_steps)
        self.obs_layout = {"latent": (LATENT_DIM,), "ref_offset_xy": (2,), "future_root": (3 * S,)}
        self.future = np.asarray(cfg.future_root_steps)

    def _add_continuations(self, path: str) -> None:
        """Append the entries of a continuations file whose source clip is among this task's clips."""
        from lsp_core.lowlevel.continuations import load_continuations

        cont = load_continuations(path)
        known = {c: int(f) for c, f in zip(self.clip_ids, self.frames)}
        counts: dict[str, int] = {}
        ids, frames, seams = [], [], []
        for source, qpos, z in zip(cont.sources, cont.qpos, cont.z):
            if source not in known:
                continue
            if z.shape != (len(qpos), LATENT_DIM):
                raise ValueError(f"continuations file {path}: entry of {source!r} has latents {z.shape} for "
                                 f"{len(qpos)} frames")
            j = counts[source] = counts.get(source, -1) + 1
            cid = f"{source}~c{j}"
            self._extensions[cid] = (source, qpos, z)
            ids.append(cid), frames.append(known[source] + len(qpos)), seams.append(known[source])
        if not ids:
            raise ValueError(f"continuations file {path}: none of its {len(cont)} entries continues a clip of split "
                             f"{self.cfg.split!r} of {self.cfg.store}")
        self.clip_ids += ids
        self.frames = np.concatenate([self.frames, frames])
        self.seams = np.concatenate([self.seams, seams])

    def _clip_arrays(self, clip_id: str) -> tuple[np.ndarray, np.ndarray | None]:
        """qpos [T,63] and latents z = tanh(mu) [T,32] (None without latents) of a clip or a continued clip."""
        source, qpos, z = self._extensions.get(clip_id, (clip_id, None, None))
        real_qpos = self.store.qpos(source)
        real_z = np.tanh(self.store.latents(source)[0]) if self.cfg.use_latents else None
        if qpos is None:
            return real_qpos, real_z
        return (np.concatenate([real_qpos, qpos]),
                None if real_z is None else np.concatenate([real_z, z]).astype(np.float32))

    def clip(self, clip_id: str) -> reference.ClipReference:
        """The reference of a clip (built once, cached, and copied into the flat per-frame arrays)."""
        if clip_id not in self._cache:
            qpos, mu = self._clip_arrays(clip_id)
            ref = reference.build_reference(self.model, self.idx, clip_id, qpos, self.dt_s, mu)
            c = self._clip_index[clip_id]
            if ref.frames != self.frames[c]:
                raise ValueError(f"clip store {self.cfg.store}: clip {clip_id!r} has {ref.frames} frames, "
                                 f"its index row says {self.frames[c]}")
            rows = slice(self.offsets[c], self.offsets[c] + ref.frames)
            for key in _FLAT_FIELDS:
                value = getattr(ref, key)
                if value is not None:
                    self._flat[key][rows] = value
            self._cache[clip_id] = ref
        return self._cache[clip_id]

    def prebuild_references(self) -> int:
        """Build every clip's reference now (otherwise each clip's first reset pays it once); -> clips built."""
        missing = [c for c in self._clip_index if c not in self._cache]
        for clip_id in missing:
            self.clip(clip_id)
        return len(missing)

    def bind(self, n, rngs, models):
        super().bind(n, rngs, models)
        self.refs: list[reference.ClipReference | None] = [None] * n
        self.t = np.zeros(n, int)
        self.clip_index = np.zeros(n, int)

    def reset(self, i, rng, model, data):
        group = 0
        if len(self._start_groups[1]):
            group = int(rng.random() < self.cfg.continuation_share)
        members, cum = self._start_groups[group], self._group_cum[group]
        k = int(rng.integers(cum[-1]))
        j = int(np.searchsorted(cum, k, side="right"))
        start = k - (cum[j - 1] if j else 0)
        self.start_at(i, data, self.clip_ids[members[j]], int(start))

    def start_at(self, i: int, data, clip_id: str, frame: int) -> None:
        """Put env i on ``clip_id`` at ``frame`` (state from the reference); BatchEnv runs mj_forward."""
        if clip_id not in self._clip_index:
            raise ValueError(f"tracking: clip {clip_id!r} is not among this task's clips")
        ref = self.clip(clip_id)
        if not 0 <= frame < ref.frames - 1:
            raise ValueError(f"tracking: frame {frame} outside clip {clip_id!r} (0..{ref.frames - 2})")
        self.refs[i], self.t[i] = ref, frame
        self.clip_index[i] = self._clip_index[clip_id]
        data.qpos[:] = ref.qpos[frame]
        data.qvel[:] = ref.qvel[frame]
        data.act[:] = ref.activation[frame]
        data.ctrl[:] = ref.activation[frame]

    def reference_action(self, rows=None, offset: int = 1) -> np.ndarray:
        """The open-loop reference controller's action for envs ``rows`` (default all): the actuator
        activations whose position targets are the reference pose at t + ``offset`` (clamped to the clip's
        last frame), i.e. what ``start_at`` presets from the clip, one frame ahead. [n, 56] float64."""
        rows = np.arange(self.n) if rows is None else np.asarray(rows)
        return self._flat["activation"][self._frame_rows(rows, offset)].copy()

    def _frame_rows(self, rows, offset=0) -> np.ndarray:
        """Flat-array rows of frame t + offset (clamped to the clip's last frame) for envs ``rows``."""
        c = self.clip_index[rows]
        return self.offsets[c] + np.minimum(self.t[rows] + offset, self.frames[c] - 1)

    def _reference_at(self, rows, offset=0) -> dict:
        g, f = self._frame_rows(rows, offset), self._flat
        return {
            "center_of_mass": f["center_of_mass"][g], "joints_velocity": f["qvel"][g, 6:], "appendages": f["appendages"][g],
            "body_quaternions": f["body_quaternions"][g], "body_positions": f["body_positions"][g], "joints": f["qpos"][g, 7:],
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
        walker, ref = self.walker_features(buf), self._reference_at(np.arange(self.n))
        error = rewards.termination_error(walker["body_positions"], ref["body_positions"], walker["joints"], ref["joints"])
        return rewards.comic_terms(walker, ref, error, self.cfg.termination_error_threshold), error

    def evaluate(self, buf, datas):
        self.t += 1
        terms, error = self.score(buf)
        continued = self.t >= self.seams[self.clip_index]
        terminated = error > self.cfg.termination_error_threshold
        if continued.any():
            fallen = buf.xpos[:, self.idx.root, 2] < self.cfg.fall_root_height_m
            terminated = np.where(continued, fallen, terminated)
            terms["termination"] = np.where(continued, np.maximum(terms["termination"], 0.0), terms["termination"])
        reward = sum(terms.values())
        clip_end = self.t >= self.frames[self.clip_index] - 1
        info = {**terms, "termination_error": error, "clip_end": clip_end.astype(np.float64),
                "continued": continued.astype(np.float64)}
        return reward, terminated, clip_end & ~terminated, info

    def observe(self, buf, rows, out):
        rows = np.arange(self.n)[rows]  # an index array or a slice
        root, f = buf.xpos[rows, self.idx.root], self._flat
        if self.cfg.use_latents:
            out["latent"][rows] = f["mu"][self._frame_rows(rows, self.latent_offset)]
        else:
            out["latent"][rows] = 0.0
        out["ref_offset_xy"][rows] = f["qpos"][self._frame_rows(rows), :2] - root[:, :2]
        c = self.clip_index[rows]
        future = self.offsets[c][:, None] + np.minimum(self.t[rows][:, None] + self.future, self.frames[c][:, None] - 1)
        out["future_root"][rows] = (f["qpos"][future, :3] - root[:, None]).reshape(len(rows), -1)
