"""Evaluation of the demonstration models (paper Section 4.1 prior samples, App. coverage).

VAE, on held-out clips, latents = tanh(mu) of the encoder:
- ``joint_error_ref_root_cm``: mean per-joint position error with the reference root X/Y path (pose only);
- ``joint_error_decoded_root_cm``: the same with the decoded X/Y velocities integrated over windows of
  ``window`` frames from the reference position at each window start (the App. C.1 training setting);
- ``root_drift_cm_10s``: root X/Y distance after 10 s of integrating decoded velocities from a common start;
- ``kl_per_frame``: KL(q(u|x) || N(0, 1)) per frame summed over the latent dims (nats); ``active_dims``: dims
  whose mean KL exceeds 0.01 nats per frame; ``mean_abs_latent``: mean |tanh mu| (the latent space's use).

Prior: held-out negative log-likelihood per step of tanh(mu) windows; for sampled 10 s continuations,
the mean log-probability of the *re-encoded* decoded motion under the prior and a foot-skating
measure, each against the same measures on real clips: ``real_log_prob`` scores the encoded real
motion (App. "coverage"), ``real_round_trip_log_prob`` the real latents sent through the same
decode -> re-encode round trip as the samples (the like-for-like reference: the round trip itself
moves latents).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from lsp_core.body import features as feats
from lsp_core.models.vae import kl_to_standard_normal
from lsp_core.training import vae_loss
from lsp_core.training.vae_trainer import ACTIVE_DIM_NATS

TEN_SECONDS = int(round(10.0 / feats.DT_S))  # 333 frames at 33.3 Hz
FEET = ("ltoes", "rtoes")


def _with_reference_xy(features: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    out = features.clone()
    out[..., feats.ROOT_VEL] = reference[..., feats.ROOT_VEL]
    return out


@torch.no_grad()
def reconstruct(vae, x: torch.Tensor) -> torch.Tensor:
    """Features [B,T,F] -> decoded features of the posterior-mean latents tanh(mu)."""
    mu, _ = vae.encode(x)
    return vae.decode(torch.tanh(mu))


@torch.no_grad()
def evaluate_vae(vae, store, window: int = 256) -> dict:
    """Held-out reconstruction figures (see module docstring) over the store's valid split."""
    vae.eval()
    ids = store.ids(split="valid") or store.ids()
    err_sum = glob_sum = frames = abs_sum = 0.0
    kl_dims = 0.0
    drifts = []
    for cid in ids:
        x = torch.as_tensor(store.features(cid), dtype=torch.float32)[None]
        mu, std = vae.encode(x)
        rec = vae.decode(torch.tanh(mu))
        kl_dims = kl_dims + kl_to_standard_normal(mu[0], std[0]).sum(0)
        abs_sum += torch.tanh(mu).abs().sum().item()
        ref_pos, _ = feats.features_to_pose_torch(x)
        pos, _ = feats.features_to_pose_torch(_with_reference_xy(rec, x))
        err_sum += vae_loss.joint_position_error(pos, ref_pos).sum().item()
        for start in range(0, x.shape[1], window):
            xs, rs = x[:, start:start + window], rec[:, start:start + window]
            rp, _ = feats.features_to_pose_torch(xs)
            gp, _ = feats.features_to_pose_torch(rs)
            glob_sum += vae_loss.joint_position_error(gp, rp).sum().item()
        frames += x.shape[1]
        drifts.append(_root_drift(x[0], rec[0]))
    full = [d for d, n in drifts if n == TEN_SECONDS]
    kl_mean = kl_dims / frames
    return {"joint_error_ref_root_cm": 100 * err_sum / frames, "joint_error_decoded_root_cm": 100 * glob_sum / frames,
            "kl_per_frame": float(kl_mean.sum()), "active_dims": int((kl_mean > ACTIVE_DIM_NATS).sum()),
            "latent_dims": int(kl_mean.numel()), "mean_abs_latent": abs_sum / frames / kl_mean.numel(),
            "root_drift_cm_10s": 100 * float(np.mean(full if full else [d * TEN_SECONDS / n for d, n in drifts])),
            "root_drift_basis": f"{len(full)} clips of >= 10 s" if full else
            f"no held-out clip lasts 10 s: whole-clip drift of {len(drifts)} clips scaled linearly to 10 s",
            "valid_clips": len(ids), "valid_frames": int(frames)}


def _root_drift(x: torch.Tensor, rec: torch.Tensor) -> tuple[float, int]:
    """Root X/Y distance (m) after integrating reference and decoded velocities over the first
    min(T, 10 s) frames of one clip [T,F]; returns (distance, frames used)."""
    span = min(x.shape[0], TEN_SECONDS)
    ref_xy = (x[:span, feats.ROOT_VEL] * feats.DT_S).sum(0)
    dec_xy = (rec[:span, feats.ROOT_VEL] * feats.DT_S).sum(0)
    return (ref_xy - dec_xy).norm().item(), span


def foot_skating(positions: torch.Tensor, contact_margin_m: float = 0.03) -> float:
    """Mean horizontal toe speed (cm/s) over frames where a toe is within ``contact_margin_m`` of the
    sequence's lowest toe height; positions [B,T,32,3] -> scalar (lower is better)."""
    names = feats.kinematics().body_names
    toes = positions[..., [names.index(n) for n in FEET], :]  # [B,T,2,3]
    floor = toes[..., 2].amin(dim=(1, 2), keepdim=True)
    contact = (toes[:, :-1, :, 2] - floor) < contact_margin_m
    speed = (toes[:, 1:, :, :2] - toes[:, :-1, :, :2]).norm(dim=-1) / feats.DT_S
    return 100 * (speed * contact).sum().item() / max(contact.sum().item(), 1)


@torch.no_grad()
def evaluate_samples(prior, vae, store, num_samples: int = 100, context: int = 8, horizon: int = TEN_SECONDS,
                     seed: int = 0, temperature: float = 1.0) -> dict:
    """Sampled continuations vs real clips: re-encoded prior log-probability and foot skating."""
    gen = torch.Generator().manual_seed(seed)
    ids = store.ids(split="valid") or store.ids()
    real_z = [torch.tanh(torch.as_tensor(store.latents(cid)[0])) for cid in ids]
    picks = torch.randint(0, len(ids), (num_samples,), generator=gen).tolist()
    contexts = []
    for p in picks:
        z = real_z[p]
        start = int(torch.randint(0, max(1, len(z) - context + 1), (1,), generator=gen))
        ctx = z[start:start + context]
        contexts.append(torch.cat([ctx, ctx[-1:].expand(context - len(ctx), -1)]) if len(ctx) < context else ctx)
    ctx = torch.stack(contexts)
    sampled = prior.sample(ctx, horizon, temperature=temperature, generator=gen)
    spread = latent_spread(sampled, real_z)
    decoded = vae.decode(sampled)
    re_mu, _ = vae.encode(decoded)
    sample_lp = _mean_log_prob(prior, torch.tanh(re_mu))
    sample_pos, _ = feats.features_to_pose_torch(decoded)
    real_lp, real_round_trip_lp, real_skate, real_frames = 0.0, 0.0, 0.0, 0
    for cid, z in zip(ids, real_z):
        real_lp += _mean_log_prob(prior, z[None]) * len(z)
        real_round_trip_lp += _mean_log_prob(prior, torch.tanh(vae.encode(vae.decode(z[None]))[0])) * len(z)
        pos, _ = feats.features_to_pose_torch(torch.as_tensor(store.features(cid), dtype=torch.float32)[None])
        real_skate += foot_skating(pos) * len(z)
        real_frames += len(z)
    return {"samples": num_samples, "sample_seconds": round(horizon * feats.DT_S, 2),
            "sample_log_prob": sample_lp, "real_log_prob": real_lp / real_frames,
            "real_round_trip_log_prob": real_round_trip_lp / real_frames,
            "sample_foot_skating_cm_s": foot_skating(sample_pos), "real_foot_skating_cm_s": real_skate / real_frames,
            **spread}


def latent_spread(sampled: torch.Tensor, real_z: list[torch.Tensor]) -> dict:
    """Per-dim standard deviation of prior samples [B,H,D] against that of the encoded held-out latents (a list of
    [T,D]): a prior that collapses (or a latent space whose dims carry nothing) shows ratios far from 1."""
    sample_std = sampled.reshape(-1, sampled.shape[-1]).std(0)
    real_std = torch.cat(real_z).std(0)
    ratio = sample_std / real_std.clamp_min(1e-6)
    return {"sample_std_per_dim": [round(float(v), 4) for v in sample_std],
            "real_std_per_dim": [round(float(v), 4) for v in real_std],
            "spread_ratio_median": float(ratio.median()), "spread_ratio_min": float(ratio.min()),
            "spread_ratio_max": float(ratio.max())}


def _mean_log_prob(prior, z: torch.Tensor) -> float:
    value = prior.log_prob(z).mean().item()
    return value if math.isfinite(value) else float("nan")
