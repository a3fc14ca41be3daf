"""PNG pictures of the demonstration models (paper Fig. "prior samples").

- :func:`plot_reconstruction`: decoded vs original motion of one held-out clip (root path, root
  height, toe heights);
- :func:`plot_prior_samples`: several prior continuations from a real clip's context, decoded and
  projected onto the X/Y plane, the demonstration in grey;
- :func:`plot_loss_curves`: training and held-out curves from ``metrics.jsonl``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lsp_core.body import features as feats
from lsp_core.runio import read_metrics, save_png


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    return save_png(fig, path, dpi=110, bbox_inches="tight")


@torch.no_grad()
def plot_reconstruction(vae, store, clip_id: str, path: Path) -> Path:
    """Original (grey) and reconstruction (colour) of a clip: X/Y path, root height, toe heights."""
    from lsp_core.training.eval import reconstruct

    plt = _pyplot()
    x = torch.as_tensor(store.features(clip_id), dtype=torch.float32)[None]
    ref_pos, _ = feats.features_to_pose_torch(x)
    rec_pos, _ = feats.features_to_pose_torch(reconstruct(vae, x))
    names = feats.kinematics().body_names
    t = np.arange(x.shape[1]) * feats.DT_S
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    axes[0].plot(ref_pos[0, :, 0, 0], ref_pos[0, :, 0, 1], color="0.6", lw=3, label="original")
    axes[0].plot(rec_pos[0, :, 0, 0], rec_pos[0, :, 0, 1], color="C3", label="reconstruction")
    axes[0].set(title=f"{clip_id}: root X/Y (m)", xlabel="x", ylabel="y")
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[0].legend()
    axes[1].plot(t, ref_pos[0, :, 0, 2], color="0.6", lw=3)
    axes[1].plot(t, rec_pos[0, :, 0, 2], color="C3")
    axes[1].set(title="root height (m)", xlabel="time (s)")
    for i, body in enumerate(("ltoes", "rtoes", "lwrist")):
        j = names.index(body)
        axes[2].plot(t, ref_pos[0, :, j, 2], color="0.6", lw=3)
        axes[2].plot(t, rec_pos[0, :, j, 2], color=f"C{i}", label=body)
    axes[2].set(title="body heights (m): original grey", xlabel="time (s)")
    axes[2].legend()
    return _save(fig, path)


@torch.no_grad()
def plot_prior_samples(prior, vae, store, clip_id: str, path: Path, context: int = 16, horizon: int = 200,
                       num_samples: int = 6, seed: int = 0) -> Path:
    """Prior continuations (colour) from the first ``context`` latents of a clip, decoded to X/Y."""
    plt = _pyplot()
    z = torch.tanh(torch.as_tensor(store.latents(clip_id)[0]))
    context = min(context, len(z) - 1)
    ctx = z[None, :context].expand(num_samples, -1, -1)
    samples = prior.sample(ctx, horizon, generator=torch.Generator().manual_seed(seed))
    paths = vae.decode_root_xy(torch.cat([ctx, samples], dim=1)).numpy()
    demo = vae.decode_root_xy(z[None]).numpy()[0]
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(demo[:, 0], demo[:, 1], color="0.7", lw=4, label=f"demonstration {clip_id}")
    for i, p in enumerate(paths):
        ax.plot(p[context - 1:, 0], p[context - 1:, 1], color=f"C{i}", lw=1.5)
    ax.plot(paths[0, :context, 0], paths[0, :context, 1], color="k", lw=2, label=f"context ({context} steps)")
    ax.set(title=f"prior continuations ({horizon * feats.DT_S:.1f} s), X/Y (m)", xlabel="x", ylabel="y")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    return _save(fig, path)


def plot_loss_curves(run_dir: Path, path: Path) -> Path:
    """Every ``*/loss``, ``*/nll`` and held-out curve in the run's metrics.jsonl, one panel per model."""
    plt = _pyplot()
    rows = read_metrics(Path(run_dir) / "metrics.jsonl")
    keys = sorted({k for r in rows for k in r if k.endswith(("/loss", "/nll", "_cm", "/recons"))})
    groups: dict[str, list[str]] = {}
    for key in keys:
        kind = "joint error (cm)" if key.endswith("_cm") else "loss"
        groups.setdefault(f"{key.split('/')[0].removesuffix('_valid')}: {kind}", []).append(key)
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(5 * max(1, len(groups)), 4), squeeze=False)
    for ax, (group, group_keys) in zip(axes[0], sorted(groups.items())):
        for key in group_keys:
            pts = [(r["step"], r[key]) for r in rows if key in r and "step" in r]
            if pts:
                ax.plot(*zip(*pts), label=key, marker="." if "valid" in key else None)
        ax.set(title=group, xlabel="update")
        ax.legend(fontsize=7)
    return _save(fig, path)
