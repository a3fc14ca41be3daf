"""Watching pi_lo: one episode of a low-level controller rendered frame by frame (``lsp render --lowlevel-run-dir``).

Two sources of latents (paper Sec. 2.3, Sec. 4): ``heldout`` starts at the first frame of the longest held-out clip
of a tag and feeds its encoded latents (tracking, as in training); ``prior`` starts at the last frame of a held-out
clip and feeds the prior's continuation of its latents (:mod:`lsp_core.lowlevel.horizon`'s episodes), ending on a
fall. Frames come from MuJoCo's offscreen renderer with a camera that follows the walker
(:class:`lsp_core.envs.render.Renderer`).
"""
from __future__ import annotations

import numpy as np

from lsp_core.lowlevel.evaluate import Controller

SOURCES = ("heldout", "prior")


def play(env, controller: Controller, start: tuple[str, int], steps: int, renderer=None, every: int = 1) -> dict:
    """Env 0 from ``start`` for up to ``steps`` steps or until its episode ends; frames of env 0 (with a renderer)
    every ``every`` steps. Returns {frames, steps, reward_per_step, terminated, continued_steps}."""
    env.start_episode(0, *start)
    obs = env.observe()
    frames = [renderer.frame(0)] if renderer is not None else []
    rewards, terminated, continued = [], False, 0
    for t in range(steps):
        obs, reward, term, trunc, info = env.step(np.clip(controller(env, obs), -1.0, 1.0))
        rewards.append(float(reward[0]))
        continued += int(info.get("continued", np.zeros(1))[0] > 0)
        if term[0] or trunc[0]:               # auto-reset: the state is already the next episode's
            terminated = bool(term[0])
            break
        if renderer is not None and (t + 1) % every == 0:
            frames.append(renderer.frame(0))
    return {"frames": frames, "steps": len(rewards), "reward_per_step": float(np.mean(rewards)) if rewards else 0.0,
            "terminated": terminated, "continued_steps": continued}


def longest_clip(task, tag: str) -> str:
    """The clip of ``task`` with ``tag`` (real clips only) that has the most frames."""
    real = [k for k, c in enumerate(task.clip_ids) if task.seams[k] == task.frames[k]
            and task.store.info(c).get("tag") == tag]
    if not real:
        raise ValueError(f"no clip tagged {tag!r} among the task's {len(task.clip_ids)} clips")
    return task.clip_ids[max(real, key=lambda k: int(task.frames[k]))]
