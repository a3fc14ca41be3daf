"""A strip of frames of pi_lo beside its reference on a held-out clip, for people (paper Sec. 2.3, Sec. 4).

The episode starts at the first frame of the held-out clip of ``tag`` with the most frames (state from the
reference, as every evaluation start) and runs until early termination or the clip's end. Evenly spaced
steps are drawn in two rows: the simulated walker under the controller (top) and the reference pose at the
same time index (bottom), both from one camera that follows the reference's root, so drift shows as an
offset. Rendering is MuJoCo's offscreen renderer (``lsp_core.envs.render``, EGL or OSMesa); without an
OpenGL backend the same frames are drawn as stick figures from MuJoCo's body positions (side view, X-Z),
and the returned ``renderer`` says which was used.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from lsp_core.lowlevel.evaluate import Controller, EvalConfig, TrackingEvaluation


def record(env, controller: Controller, start: tuple[str, int]) -> dict:
    """Env 0 of ``env`` from ``start`` until termination or the clip's end: walker qpos [S+1, nq], the reference
    frame index of each [S+1], the rewards [S] and whether the episode terminated early."""
    env.start_episode(0, *start)
    obs = env.observe()
    qpos, frames, rewards = [env.datas[0].qpos.copy()], [int(env.task.t[0])], []
    terminated = False
    while True:
        obs, reward, term, trunc, _ = env.step(np.clip(controller(env, obs), -1.0, 1.0))
        rewards.append(float(reward[0]))
        if term[0] or trunc[0]:          # the env has auto-reset: the state is the next episode's
            terminated = bool(term[0])
            break
        qpos.append(env.datas[0].qpos.copy())
        frames.append(int(env.task.t[0]))
    return {"qpos": np.array(qpos), "frames": np.array(frames), "rewards": np.array(rewards), "terminated": terminated}


def _render_mujoco(model, poses: list[np.ndarray], lookats: list[np.ndarray], width: int, height: int):
    import mujoco

    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.distance, camera.azimuth, camera.elevation = 4.0, 90.0, -10.0
    images = []
    with mujoco.Renderer(model, height, width) as renderer:
        for qpos, lookat in zip(poses, lookats):
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            camera.lookat[:] = [lookat[0], lookat[1], 0.9]
            renderer.update_scene(data, camera=camera)
            images.append(renderer.render().copy())
    return images


def _stick_segments(model, qpos: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return [(data.xpos[model.body_parentid[b]], data.xpos[b]) for b in range(2, model.nbody)]


def policy_strip(store: str | Path, controller: Controller, out_png: str | Path, cfg: EvalConfig = EvalConfig(),
                 env_kwargs: dict | None = None, tag: str = "walk", num_frames: int = 8, width: int = 240,
                 height: int = 240, label: str = "pi_lo") -> dict:
    """Write the PNG strip (module doc) and return {png, clip, steps, clip_frames, reward_per_step, terminated,
    renderer}. ``cfg`` gives the split and termination threshold; ``env_kwargs`` the tracking options."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lsp_core.envs.render import gl_available
    from lsp_core.runio import save_png

    ev = TrackingEvaluation(dataclasses.replace(cfg, tags=(tag,)), str(store), first_frames=True, **(env_kwargs or {}))
    task = ev.env.task
    clip_id = max((c for c, _ in ev.starts[tag]), key=lambda c: int(task.frames[task.clip_ids.index(c)]))
    run = record(ev.env, controller, (clip_id, 0))
    ref = task.clip(clip_id)
    picks = np.unique(np.linspace(0, len(run["qpos"]) - 1, min(num_frames, len(run["qpos"]))).round().astype(int))
    walker = [run["qpos"][p] for p in picks]
    reference = [ref.qpos[run["frames"][p]] for p in picks]
    lookats = [ref.qpos[run["frames"][p], :2] for p in picks]
    model = ev.env.models[0]
    ok, _ = gl_available()
    rows = None
    if ok:
        try:
            rows = [_render_mujoco(model, walker, lookats, width, height),
                    _render_mujoco(model, reference, lookats, width, height)]
        except Exception:               # a GL context that opens for 8x8 but not at this size: draw sticks instead
            rows = None
    fig, axes = plt.subplots(2, len(picks), figsize=(1.6 * len(picks), 3.9), squeeze=False)
    for col, p in enumerate(picks):
        for row, (name, poses) in enumerate(((label, walker), ("reference", reference))):
            ax = axes[row][col]
            if rows is not None:
                ax.imshow(rows[row][col])
            else:
                for a, b in _stick_segments(model, poses[col]):
                    ax.plot([a[0] - lookats[col][0], b[0] - lookats[col][0]], [a[2], b[2]], "-", lw=1.5,
                            color="tab:blue" if row == 0 else "gray")
                ax.set(xlim=(-1.0, 1.0), ylim=(0.0, 2.0), aspect="equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"t = {p * 0.03:.2f} s", fontsize=7)
            if col == 0:
                ax.set_ylabel(name, fontsize=8)
    steps = len(run["rewards"])
    reward = float(run["rewards"].mean()) if steps else 0.0
    end = "terminated (error > 0.3)" if run["terminated"] else "reached the clip's end"
    fig.suptitle(f"{label} (top) beside its reference (bottom): held-out {tag} clip {clip_id}, {steps} of "
                 f"{ref.frames - 1} steps, {end}, reward/step {reward:.3f}", fontsize=8)
    fig.tight_layout()
    png = save_png(fig, Path(out_png))
    return {"png": str(png), "clip": clip_id, "steps": steps, "clip_frames": int(ref.frames), "reward_per_step": reward,
            "terminated": run["terminated"], "renderer": "mujoco offscreen" if rows is not None else "stick figures"}
