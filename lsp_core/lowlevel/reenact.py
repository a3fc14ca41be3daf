"""Re-enacting latent sequences on the physical humanoid: demonstrations against prior samples (paper Sec. 4).

The paper's measure: "we sample 100 latent state sequences of 10 seconds each from the prior [...] and measure
the average per-frame reward between reenacted and decoded states. The average per-frame reward on the
original demonstration dataset is 0.89; on sampled trajectories, we observe a drop to 0.78." Its Fig. 3
samples start "from a demonstration trajectory", so here every sequence starts from one:

1. ``sequences`` (held-out clip, start frame s) pairs, seeded, uniform over the frames that leave a context
   of ``context_frames`` latents before s (inclusive) and ``min_steps`` frames after it;
2. ``reenact_heldout``: pi_lo starts at the demonstration's state at s and tracks the demonstration itself
   (the mocap clip and its encoded latents z = tanh(mu), exactly as in training), for H steps;
3. ``reenact_prior_samples``: the Transformer prior is conditioned on the demonstration's latents
   z_(s-c+1..s) and continues them autoregressively by H + k latents (temperature 1, the prior's own
   distribution); the VAE decodes [context, samples] into the reference (root X/Y integrated from the
   demonstration's root at the context's first frame); pi_lo starts at the decoded state at s, sees
   z_(t+k) of that sequence, and is scored against the decoded states for H steps;
4. ``reenact_heldout_decoded``: as 3 with the demonstration's own continuation instead of samples, i.e.
   scored against the decoded demonstration (separates the decoder's share of the drop from the prior's).

H = min(``horizon_steps``, frames the held-out clip has left after s): the paper's sequences are 10 s, but
held-out demonstrations here last 1.2-5.4 s, and both arms get the same H so that their rewards compare. An
episode ends early when the CoMic termination error exceeds 0.3 (as in training); ``reward_per_step`` is the
CoMic reward (max 1.45) summed over every episode's steps / their steps, ``mean_steps`` the steps before the end.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from lsp_core.lowlevel.evaluate import Controller, rollout

_ATANH_LIMIT = 1.0 - 1e-6     # tanh-space latents are stored pre-tanh, as `lsp encode` writes them


@dataclasses.dataclass(frozen=True)
class ReenactConfig:
    """The re-enactment measure of Sec. 4 (defaults: the paper's 100 sequences of 10 s)."""

    sequences: int = 100                  # Sec. 4: 100 sampled sequences
    horizon_steps: int = 333              # Sec. 4: 10 s at 33.3 Hz (capped by the held-out clip, module doc)
    context_frames: int = 16              # not stated in the paper: demonstration latents conditioning the prior
    temperature: float = 1.0              # the prior's own distribution (planning's high temperature is App. F)
    mixture_temperature: float = 1.0
    seed: int = 12345
    split: str = "valid"                  # held-out clips
    termination_error_threshold: float = 0.3
    min_steps: int = 10                   # as TrackingConfig.min_steps

    def __post_init__(self) -> None:
        for name in ("sequences", "horizon_steps", "context_frames", "min_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"ReenactConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.temperature < 0 or self.mixture_temperature <= 0:
            raise ValueError(f"ReenactConfig: temperature must be >= 0 and mixture_temperature > 0, got {self}")


class DecodedClips:
    """Latent sequences and their decoded qpos, read by the tracking env like a clip store (``Tracking``'s
    store interface: ids, info, qpos, latents, latents_dir, latents_meta, has_latents).

    ``latents_meta`` is the meta.json of the VAE run that decodes them (so the env feeds z_(t+k) with its k);
    ``latents(id)`` returns pre-tanh values as ``lsp encode`` does (artanh of the tanh-space sequence).
    """

    def __init__(self, meta: dict, latents_dir: Path) -> None:
        self.meta, self.latents_dir = dict(meta), Path(latents_dir)
        self.path = self.latents_dir
        self._qpos: dict[str, np.ndarray] = {}
        self._z: dict[str, np.ndarray] = {}
        self._info: dict[str, dict] = {}

    def add(self, clip_id: str, z: np.ndarray, qpos: np.ndarray, tag: str = "") -> None:
        if len(z) != len(qpos):
            raise ValueError(f"DecodedClips.add({clip_id!r}): {len(z)} latents but {len(qpos)} qpos frames")
        self._z[clip_id], self._qpos[clip_id] = np.asarray(z, np.float64), np.asarray(qpos, np.float64)
        self._info[clip_id] = {"id": clip_id, "frames": len(qpos), "tag": tag, "split": "all"}

    def ids(self, split: str | None = None) -> list[str]:
        return list(self._info)

    def info(self, clip_id: str) -> dict:
        return self._info[clip_id]

    def qpos(self, clip_id: str) -> np.ndarray:
        return self._qpos[clip_id]

    def latents(self, clip_id: str) -> tuple[np.ndarray, np.ndarray]:
        z = np.clip(self._z[clip_id], -_ATANH_LIMIT, _ATANH_LIMIT)
        return np.arctanh(z), np.ones_like(z)

    def latents_meta(self, vae_run=None) -> dict:
        return self.meta

    def has_latents(self, clip_id: str | None = None) -> bool:
        return clip_id is None or clip_id in self._z


def segments(store, cfg: ReenactConfig) -> list[dict]:
    """The seeded (clip, start, horizon) triples of :class:`ReenactConfig` on ``store``'s ``cfg.split`` clips."""
    ids = store.ids(None if cfg.split == "all" else cfg.split)
    c = cfg.context_frames
    frames = np.array([int(store.info(i)["frames"]) for i in ids])
    starts = frames - 1 - cfg.min_steps - (c - 1)          # s in [c - 1, T - 2 - min_steps]: the env's own range
    keep = starts > 0
    if not keep.any():
        raise ValueError(f"clip store {store.path}: no {cfg.split!r} clip has {c} context frames plus "
                         f"{cfg.min_steps + 1} frames to track (context_frames={c})")
    ids, frames, starts = [i for i, k in zip(ids, keep) if k], frames[keep], starts[keep]
    rng = np.random.default_rng([cfg.seed, 4])
    picks = rng.choice(len(ids), size=cfg.sequences, p=starts / starts.sum())
    out = []
    for p in picks:
        s = c - 1 + int(rng.integers(starts[p]))
        out.append({"clip": ids[p], "start": s, "horizon": min(cfg.horizon_steps, int(frames[p]) - 1 - s),
                    "tag": store.info(ids[p]).get("tag", "")})
    return out


@torch.no_grad()
def decode_qpos(vae, z: np.ndarray, start_xy: np.ndarray) -> np.ndarray:
    """The VAE's decoded motion of tanh-space latents z [T, D] as qpos [T, 63], root X/Y from ``start_xy``."""
    from lsp_core.body import features as feats

    features = vae.decode(torch.as_tensor(z, dtype=torch.float32)[None])[0].double().numpy()
    return feats.features_to_qpos(features, start_xy=start_xy)


@torch.no_grad()
def sample_continuations(prior, contexts: np.ndarray, horizon: int, cfg: ReenactConfig) -> np.ndarray:
    """The prior's autoregressive continuations [N, horizon, D] of ``contexts`` [N, c, D] (tanh-space), seeded."""
    generator = torch.Generator().manual_seed(cfg.seed)
    z = prior.sample(torch.as_tensor(contexts, dtype=torch.float32), horizon, cfg.temperature,
                     cfg.mixture_temperature, generator=generator)
    return z.double().numpy()


def build_sequences(store, vae, prior, cfg: ReenactConfig, k: int) -> tuple[list[dict], np.ndarray | None]:
    """Each segment with its demonstration latents ``demo`` [c + H', D] (H' frames after s that the clip has,
    up to H + k) and, when ``prior`` is given, ``sampled`` = [context, H + k prior latents]; also the samples."""
    segs = segments(store, cfg)
    c = cfg.context_frames
    for seg in segs:
        z = np.tanh(store.latents(seg["clip"])[0]).astype(np.float64)      # float32 tanh, as the prior's data
        first = seg["start"] - c + 1
        seg["demo"] = z[first:seg["start"] + seg["horizon"] + k + 1]
        seg["start_xy"] = store.qpos(seg["clip"])[first, :2]
    if prior is None:
        return segs, None
    longest = max(seg["horizon"] for seg in segs) + k
    samples = sample_continuations(prior, np.stack([seg["demo"][:c] for seg in segs]), longest, cfg)
    for seg, s in zip(segs, samples):
        seg["sampled"] = np.concatenate([seg["demo"][:c], s[:seg["horizon"] + k]])
    return segs, samples


def summarise(episodes: dict, horizons: np.ndarray) -> dict:
    """Report of a set of re-enactment episodes (module doc)."""
    steps = episodes["steps"]
    return {"episodes": int(steps.size), "reward_per_step": float(episodes["reward"].sum() / max(int(steps.sum()), 1)),
            "mean_steps": float(steps.mean()), "median_steps": float(np.median(steps)),
            "horizon_fraction": float(np.mean(steps >= horizons)), "horizon_steps": float(horizons.mean())}


class Reenactment:
    """The three arms of the measure on one set of segments; ``run(controller)`` scores a controller on each.

    ``store``: the clip store with the VAE run's latents chosen (``store.with_latents(vae_run)``).
    """

    def __init__(self, store, vae, prior, cfg: ReenactConfig = ReenactConfig(), vae_run: str | Path | None = None) -> None:
        from lsp_core.envs import BatchEnv, make_config
        from lsp_core.envs.tracking import tracking_offset

        self.cfg = cfg
        meta = store.latents_meta(vae_run)
        k = tracking_offset(meta, None, str(store.latents_dir))
        self.segments, self.samples = build_sequences(store, vae, prior, cfg, k)
        self.horizons = np.array([seg["horizon"] for seg in self.segments])
        common = dict(use_latents=True, termination_error_threshold=cfg.termination_error_threshold,
                      min_steps=cfg.min_steps)
        n = len(self.segments)
        self.envs = {"heldout": (BatchEnv(make_config("tracking", store=str(store.path), split=cfg.split, **common), n,
                                          cfg.seed, clip_store=store),
                                 [(seg["clip"], seg["start"]) for seg in self.segments])}
        arms = {"heldout_decoded": "demo"} if prior is None else {"heldout_decoded": "demo", "prior_samples": "sampled"}
        for arm, key in arms.items():
            clips = DecodedClips(meta, store.latents_dir)
            for j, seg in enumerate(self.segments):
                z = seg[key]
                clips.add(f"{arm}_{j:04d}", z, decode_qpos(vae, z, seg["start_xy"]), seg["tag"])
            env = BatchEnv(make_config("tracking", store=str(store.latents_dir), split="all", **common), n, cfg.seed,
                           clip_store=clips)
            self.envs[arm] = (env, [(f"{arm}_{j:04d}", cfg.context_frames - 1) for j in range(n)])

    def run(self, controller: Controller) -> dict:
        """{arm: report} for ``heldout``, ``heldout_decoded`` and (with a prior) ``prior_samples``."""
        out = {}
        for arm, (env, starts) in self.envs.items():
            out[arm] = summarise(rollout(env, controller, starts, int(self.horizons.max()), limits=self.horizons),
                                 self.horizons)
        return out


PAPER = {"heldout": 0.89, "prior_samples": 0.78, "ratio": 0.78 / 0.89}   # Sec. 4, the paper's per-frame rewards


def reenact_report(run_dir: str | Path, store_dir: str | Path, vae_run: str | Path, prior_run: str | Path | None,
                   cfg: ReenactConfig = ReenactConfig()) -> dict:
    """The JSON block of ``lsp eval lowlevel``: the newest pi_lo of ``run_dir`` (and the open-loop reference
    controller, which needs no learning) re-enacting held-out latents, their decoding and prior samples.

    Keys: ``reenact_heldout``, ``reenact_heldout_decoded``, ``reenact_prior_samples`` (pi_lo; the last is None
    without a prior), ``reenact_reference_controller`` ({arm: report}) and ``reenact`` (config, sources, the
    prior-over-held-out reward ratio and the paper's values).
    """
    from lsp_core.lowlevel.evaluate import _checkpoints, _policy, policy_controller, reference_controller
    from lsp_core.mocap import ClipStore
    from lsp_core.models.prior import load_prior
    from lsp_core.models.vae import load_vae

    torch.set_num_threads(1)
    found = _checkpoints(Path(run_dir))
    if not found:
        raise FileNotFoundError(f"no low-level checkpoint learner_<version>.pt under {Path(run_dir) / 'checkpoints'}")
    policy, version = _policy(found[-1][1])
    vae = load_vae(vae_run).requires_grad_(False)
    prior = None
    if prior_run is not None:
        prior = load_prior(prior_run, expect_latent_dim=vae.latent_dim).requires_grad_(False)
    store = ClipStore(store_dir).with_latents(vae_run)
    reenact = Reenactment(store, vae, prior, cfg, vae_run)
    mine, ref = reenact.run(policy_controller(policy)), reenact.run(reference_controller)
    ratio = None if prior is None else mine["prior_samples"]["reward_per_step"] / max(mine["heldout"]["reward_per_step"], 1e-9)
    return {"reenact_heldout": mine["heldout"], "reenact_heldout_decoded": mine["heldout_decoded"],
            "reenact_prior_samples": mine.get("prior_samples"), "reenact_reference_controller": ref,
            "reenact": {**dataclasses.asdict(cfg), "policy_version": version, "vae_run": str(vae_run),
                        "prior_run": None if prior_run is None else str(prior_run),
                        "prior_over_heldout_reward": ratio, "paper": PAPER}}
