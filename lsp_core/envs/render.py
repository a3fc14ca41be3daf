"""Offscreen rendering of an env for people: a PNG strip, an animated GIF or an MP4.

MuJoCo's offscreen renderer needs OpenGL without a display: EGL (``MUJOCO_GL=egl``, Debian
``libegl1``) or OSMesa (``MUJOCO_GL=osmesa``, ``libosmesa6``). ``lsp_core.body.humanoid`` picks EGL
when no DISPLAY is set. Without GL, :func:`gl_available` says why and callers skip cleanly.
MP4 needs an ``ffmpeg`` binary on PATH (Debian ``ffmpeg``); GIF needs only Pillow.
"""
from __future__ import annotations

import functools
import os
import shutil
from pathlib import Path

from lsp_core.body import humanoid  # noqa: F401,I001  (sets MUJOCO_GL before mujoco picks its GL backend)
import mujoco
import numpy as np


class RenderUnavailable(RuntimeError):
    """No OpenGL backend (EGL / OSMesa) could create an offscreen context."""


@functools.lru_cache(maxsize=1)
def gl_available() -> tuple[bool, str]:
    """(ok, message): whether a 1x1 offscreen render works with the current MUJOCO_GL."""
    backend = os.environ.get("MUJOCO_GL", "default")
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        with mujoco.Renderer(model, 8, 8) as renderer:
            renderer.update_scene(mujoco.MjData(model))
            renderer.render()
    except Exception as exc:  # any GL failure means "no rendering here"
        return False, (f"no OpenGL for offscreen rendering (MUJOCO_GL={backend}): {type(exc).__name__}: {exc}; "
                       f"install EGL (apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri) "
                       f"or OSMesa (apt-get install -y libosmesa6) "
                       f"and set MUJOCO_GL=egl or osmesa before mujoco is imported")
    return True, f"offscreen rendering with MUJOCO_GL={backend}"


class Renderer:
    """Renders env i of a ``BatchEnv`` from a camera that follows the walker's root."""

    def __init__(self, env, width: int = 320, height: int = 240, distance_m: float = 6.0,
                 azimuth_deg: float = 60.0, elevation_deg: float = -20.0, ahead_m: float = 1.0) -> None:
        ok, message = gl_available()
        if not ok:
            raise RenderUnavailable(message)
        self.env, self.width, self.height, self.ahead_m = env, width, height, ahead_m
        self.camera = mujoco.MjvCamera()
        self.camera.distance, self.camera.azimuth, self.camera.elevation = distance_m, azimuth_deg, elevation_deg
        self._renderers: dict[int, mujoco.Renderer] = {}

    def frame(self, i: int = 0) -> np.ndarray:
        """RGB image [H, W, 3] uint8 of env i's current state."""
        if i not in self._renderers:
            self._renderers[i] = mujoco.Renderer(self.env.models[i], self.height, self.width)
        renderer, data = self._renderers[i], self.env.datas[i]
        self.camera.lookat[:] = data.xpos[self.env.idx.root]
        self.camera.lookat[0] += self.ahead_m  # tasks lead towards +X (gaps, stairs)
        self.camera.lookat[2] = max(self.camera.lookat[2], 0.8)
        renderer.update_scene(data, camera=self.camera)
        return renderer.render().copy()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def save_frames(frames: list[np.ndarray], out: str | Path, strip_frames: int = 8, fps: float = 33.3) -> Path:
    """Write frames as ``.png`` (a strip of ``strip_frames`` evenly spaced frames), ``.gif`` or ``.mp4``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = out.suffix.lower()
    if not frames:
        raise ValueError("save_frames: no frames")
    if suffix == ".png":
        picks = np.linspace(0, len(frames) - 1, min(strip_frames, len(frames))).round().astype(int)
        import matplotlib.image

        matplotlib.image.imsave(out, np.concatenate([frames[k] for k in picks], axis=1))
    elif suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif suffix == ".mp4":
        _save_mp4(frames, out, fps)
    else:
        raise ValueError(f"output {out}: use .png (strip), .gif or .mp4")
    return out


def _save_mp4(frames: list[np.ndarray], out: Path, fps: float) -> None:
    import subprocess

    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise RenderUnavailable(f"writing {out} needs ffmpeg on PATH (apt-get install -y ffmpeg); or write .gif / .png")
    h, w, _ = frames[0].shape
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{fps}",
           "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(out)]
    subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), check=True)


def zero_latent_policy(policy, obs_keys=("proprio", "latent", "ref_offset_xy"), latent_dim: int = 32):
    """Wrap a torch policy (``forward(x) -> (mean, std)``) as ``obs dict -> actions [n,56]`` (mean action).

    Keys missing from the obs (``latent`` on transfer tasks) are fed as zeros of ``latent_dim``.
    """
    import torch

    def act(obs: dict) -> np.ndarray:
        n = len(obs["proprio"])
        parts = [obs[k] if k in obs else np.zeros((n, latent_dim), np.float32) for k in obs_keys]
        with torch.no_grad():
            mean, _ = policy(torch.from_numpy(np.concatenate(parts, axis=1)))
        return np.clip(mean.numpy().astype(np.float64), -1.0, 1.0)

    return act


def record_episode(env, act, steps: int, every: int = 1, renderer: Renderer | None = None) -> dict:
    """Run env 0 of ``env`` for up to ``steps`` steps with ``act(obs) -> actions``; frames of env 0 if a renderer."""
    obs = env.reset()
    frames, total, events = [], 0.0, {}
    if renderer is not None:
        frames.append(renderer.frame(0))
    for t in range(steps):
        obs, reward, term, trunc, info = env.step(act(obs))
        total += float(reward[0])
        events = {k: float(v[0]) for k, v in info.items() if k != "final_obs"}
        if term[0] or trunc[0]:
            break  # the env has already auto-reset: its state is the next episode's
        if renderer is not None and t % every == 0:
            frames.append(renderer.frame(0))
    return {"steps": t + 1, "return": total, "terminated": bool(term[0]), "last_info": events, "frames": frames}
