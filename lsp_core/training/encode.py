"""``lsp encode``: per-clip latent sequences of one VAE run (paper Section 2.2, 2.3).

Each clip's features go through the VAE encoder in one pass (the conv net is fully convolutional;
frame t's latent sees frames t-k..t+k, k = ``encoder_half_width``). Written per clip into the VAE run:
``<vae_run>/latents/<id>.npz`` with ``mu``, ``std`` float32 [T, 32], the pre-tanh posterior
q(u|x) = N(mu, std^2); the latent state of a frame is ``tanh(mu)``. ``latents/meta.json`` names the
VAE run and the clip store (absolute paths), the sha1 of the ``vae.pt`` that encoded them, the squashing
and the encoder half width k, so the prior, the low-level policy and the tracking env (which feeds
z_(t+k), Sec. 2.3, with this k) know how to read them and refuse latents of another store or VAE.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lsp_core.mocap.store import file_sha1
from lsp_core.runio import write_json


@torch.no_grad()
def encode_store(vae, store, vae_run: str | Path, progress: bool = True) -> dict:
    """Encode every clip of the store (all splits, all provenances) into ``<vae_run>/latents``; returns the meta."""
    from tqdm import tqdm

    vae.eval()
    vae_run = Path(vae_run).resolve()
    store = store.with_latents(vae_run)
    (store.latents_dir / "meta.json").unlink(missing_ok=True)  # a half-rewritten directory has no meta: readers refuse it
    mean, _ = store.feature_stats
    if len(mean) != vae.cfg.num_features:
        raise ValueError(f"the store {store.path} has {len(mean)} features, but the VAE of {vae_run} expects "
                         f"{vae.cfg.num_features}")
    ids = [c["id"] for c in store.clips]
    frames = 0
    for cid in tqdm(ids, desc="encode", unit="clip", disable=not progress):
        x = torch.as_tensor(store.features(cid), dtype=torch.float32)[None]
        mu, std = vae.encode(x)
        store.write_latents(cid, mu[0].numpy(), std[0].numpy())
        frames += x.shape[1]
    ckpt = vae_run / "vae.pt"
    meta = {"vae_run": str(vae_run), "store": str(store.path), "vae_sha1": file_sha1(ckpt) if ckpt.exists() else None,
            "latent_dim": vae.latent_dim, "squash": "tanh",
            "latent": "z = tanh(mu); posterior sample tanh(mu + std * eps)",
            "encoder_half_width": vae.cfg.encoder_half_width, "clips": len(ids), "frames": frames,
            "mean_abs_latent": float(np.mean([np.abs(np.tanh(store.latents(i)[0])).mean() for i in ids[:20]]))}
    write_json(store.latents_dir / "meta.json", meta)
    return meta
