"""Pictures of clips for people: root path from above and a strip of stick figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsp_core.runio import save_png


def stick_segments(positions: np.ndarray, parents: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Body positions [B, 3] -> (child, parent) point pairs for drawing bones."""
    return [(positions[i], positions[p]) for i, p in enumerate(parents) if p >= 0]


def plot_clip(qpos: np.ndarray, out: str | Path, title: str = "", num_poses: int = 8,
              overlay_qpos: np.ndarray | None = None) -> Path:
    """Write a PNG: top view of the root path (left) and ``num_poses`` side-view stick figures.

    ``overlay_qpos`` (same length) is drawn in orange over the grey original, e.g. a VAE
    reconstruction.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from lsp_core.body.features import kinematics

    kin = kinematics()
    with torch.no_grad():
        pos = kin.positions(torch.as_tensor(qpos, dtype=torch.float64)).numpy()
        pos2 = None if overlay_qpos is None else kin.positions(torch.as_tensor(overlay_qpos, dtype=torch.float64)).numpy()
    fig = plt.figure(figsize=(3 + 1.6 * num_poses, 3.6))
    grid = fig.add_gridspec(1, num_poses + 2)
    top = fig.add_subplot(grid[0, :2])
    top.plot(qpos[:, 0], qpos[:, 1], color="0.5", label="root path")
    top.plot(qpos[0, 0], qpos[0, 1], "o", color="green", label="start")
    if overlay_qpos is not None:
        top.plot(overlay_qpos[:, 0], overlay_qpos[:, 1], color="tab:orange", label="reconstruction")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("root from above")
    top.legend(fontsize=7)
    frames = np.linspace(0, len(qpos) - 1, num_poses).astype(int)
    for k, t in enumerate(frames):
        ax = fig.add_subplot(grid[0, k + 2])
        _draw_pose(ax, pos[t], kin.parents, "0.4")
        if pos2 is not None:
            _draw_pose(ax, pos2[t], kin.parents, "tab:orange")
        ax.set_title(f"t={t * 0.03:.1f}s", fontsize=8)
        ax.set_xlim(pos[t, 0, 0] - 1, pos[t, 0, 0] + 1)
        ax.set_ylim(-0.05, 2.0)
        ax.set_aspect("equal")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, out, dpi=90)


def _draw_pose(ax, positions: np.ndarray, parents: list[int], color) -> None:
    for child, parent in stick_segments(positions, parents):
        ax.plot([child[0], parent[0]], [child[2], parent[2]], color=color, lw=1.5)
