"""Long-horizon tracking references: mocap clips continued past their end by the prior (docs/CONTRACTS.md
"Long-horizon tracking", a deviation from App. C.3).

App. C.3 trains pi_lo on episodes that end with their clip; the CMU clips last 3 s at the median, while a transfer
episode is 150 to 1000 control steps. So each clip is continued: the prior samples ``horizon_steps`` latents given
the clip's last ``context`` latents (Sec. 2.2 pi_0(z_t | z_<t)), the VAE decodes the clip's latents and the sampled
ones as one sequence (so the seam is decoded with its real context), and the decoded frames after the clip's end
become the reference from there on.

Seam rule: the decoded continuation is moved so that it starts where the clip ends. Its root X/Y path is shifted by
the difference between the real and the decoded root at the clip's last frame; the root height and hinge angles are
offset by that frame's difference, faded out linearly over ``blend_steps`` frames (the VAE's reconstruction error at
the seam; a few cm on the tiny preset).

Written once per training run into ``continuations.npz``: per entry the source clip id, the continuation's qpos
[H, 63] and latents z [H, 32] (tanh space, what the policy observes), plus the sampling config. The tracking task
(:class:`lsp_core.envs.tracking.Tracking`, ``TrackingConfig.continuations``) appends each entry to its clip as one
longer reference whose frames past the seam end episodes on a fall instead of the tracking-error cut.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from lsp_core.body import features as feats
from lsp_core.runio import atomic_path

FORMAT = "lsp-continuations-1"


@dataclass(frozen=True)
class ContinuationConfig:
    """How the clips are continued (a documented deviation from App. C.3)."""

    per_clip: int = 1  # continuations sampled for each clip (each costs its frames' reference memory in every actor)
    horizon_steps: int = 300  # frames appended after each clip's end (10 s at 33.3 Hz; a task episode's length)
    context: int = 8  # the clip's last latents given to the prior as context
    temperature: float = 1.0  # prior sampling temperature (1: the prior as trained)
    blend_steps: int = 10  # frames over which the seam offset fades out
    seed: int = 0
    split: str = "all"  # the store split whose clips are continued ("all": held-out clips too, for evaluation)

    def __post_init__(self) -> None:
        for name in ("per_clip", "horizon_steps", "context", "blend_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ContinuationConfig.{name} must be an integer >= 1, got {value!r}")
        if not (np.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"ContinuationConfig.temperature must be a finite number > 0, got {self.temperature!r}")
        if self.split not in ("train", "valid", "all"):
            raise ValueError(f"ContinuationConfig.split must be 'train', 'valid' or 'all', got {self.split!r}")


@dataclass
class Continuations:
    """Continuation entries: ``sources[i]`` is the clip that entry i continues; qpos[i] [H,63], z[i] [H,32]."""

    sources: list[str]
    qpos: list[np.ndarray]
    z: list[np.ndarray]
    config: dict

    def __len__(self) -> int:
        return len(self.sources)


def _seam_aligned(decoded_qpos: np.ndarray, real_last: np.ndarray, seam: int, blend_steps: int) -> np.ndarray:
    """The decoded frames from ``seam`` on [H,63], moved to start at the real clip's last frame (module docstring)."""
    cont = decoded_qpos[seam:].copy()
    last = decoded_qpos[seam - 1]
    cont[:, :2] += real_last[:2] - last[:2]
    fade = np.clip(1.0 - np.arange(len(cont)) / blend_steps, 0.0, 1.0)[:, None]
    cont[:, 2:3] += fade * (real_last[2:3] - last[2:3])
    hinge_gap = (real_last[7:] - last[7:] + np.pi) % (2 * np.pi) - np.pi      # hinge angles are known modulo 2 pi
    cont[:, 7:] += fade * hinge_gap
    return cont


@torch.no_grad()
def generate_continuations(vae, prior, store, cfg: ContinuationConfig = ContinuationConfig(), log=print) -> Continuations:
    """Sample ``cfg.per_clip`` continuations of every clip of ``cfg.split`` (its latents from ``store``, which must
    carry the VAE's latents: ``store.with_latents(vae_run)``)."""
    ids = store.ids(None if cfg.split == "all" else cfg.split)
    if not ids:
        raise ValueError(f"continuations: the store has no clips in split {cfg.split!r}")
    gen = torch.Generator().manual_seed(cfg.seed)
    clip_z = {cid: torch.tanh(torch.as_tensor(store.latents(cid)[0], dtype=torch.float32)) for cid in ids}
    contexts = []
    for cid in ids:
        z = clip_z[cid][-cfg.context:]
        if len(z) < cfg.context:                            # repeat the first latent to fill a short context
            z = torch.cat([z[:1].expand(cfg.context - len(z), -1), z])
        contexts.append(z)
    ctx = torch.stack(contexts).repeat_interleave(cfg.per_clip, dim=0)      # [N * per_clip, c, D]
    sampled = prior.sample(ctx, cfg.horizon_steps, temperature=cfg.temperature, generator=gen)
    out = Continuations([], [], [], {**asdict(cfg), "format": FORMAT})
    for row, cid in enumerate(np.repeat(ids, cfg.per_clip)):
        z_all = torch.cat([clip_z[cid], sampled[row]])[None]
        decoded = feats.features_to_qpos(vae.decode(z_all)[0].numpy().astype(np.float64))
        real = store.qpos(cid)
        cont = _seam_aligned(decoded, real[-1], len(real), cfg.blend_steps)
        out.sources.append(str(cid))
        out.qpos.append(cont.astype(np.float32))
        out.z.append(sampled[row].numpy().astype(np.float32))
    log(f"continuations: {len(out)} of {len(ids)} clips, {cfg.horizon_steps} frames each")
    return out


def save_continuations(path: str | Path, cont: Continuations) -> Path:
    """One npz (written to a temp file and renamed): sources, lengths, concatenated qpos and z, the config."""
    path = Path(path)
    lengths = np.array([len(q) for q in cont.qpos], np.int64)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, sources=np.array(cont.sources), lengths=lengths, qpos=np.concatenate(cont.qpos),
                     z=np.concatenate(cont.z), config=np.array(json.dumps(cont.config)))
    return path


def load_continuations(path: str | Path) -> Continuations:
    """Read :func:`save_continuations`' file; a malformed one is refused, naming the path and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"continuations file {path} does not exist (lsp train lowlevel --long-horizon writes it)")
    try:
        with np.load(path, allow_pickle=False) as data:
            sources, lengths = [str(s) for s in data["sources"]], data["lengths"]
            qpos, z, config = data["qpos"], data["z"], json.loads(str(data["config"]))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"continuations file {path} is not readable: {exc}") from None
    if config.get("format") != FORMAT:
        raise ValueError(f"continuations file {path} has format {config.get('format')!r}, expected {FORMAT!r}")
    if len(sources) != len(lengths) or qpos.shape != (int(lengths.sum()), 63) or z.shape[0] != qpos.shape[0]:
        raise ValueError(f"continuations file {path}: {len(sources)} sources, {len(lengths)} lengths, qpos {qpos.shape}, "
                         f"z {z.shape} do not agree")
    if not (np.isfinite(qpos).all() and np.isfinite(z).all()):
        raise ValueError(f"continuations file {path} holds non-finite qpos or latents")
    cuts = np.cumsum(lengths)[:-1]
    return Continuations(sources, np.split(qpos.astype(np.float64), cuts), np.split(z, cuts), config)
