"""How long pi_lo stays up when prior-sampled latents drive it (issue: "a physical low level that stays up for a whole
task episode"; the transfer tasks run 150 to 1000 control steps, App. B).

Each episode starts at the last frame of a held-out clip, in the clip's own state, on a continued reference
(:mod:`lsp_core.lowlevel.continuations`: the prior samples latents given the clip's last ones, the VAE decodes them);
pi_lo sees z_(t+k) of the sampled sequence, as a high-level policy's latents would reach it. The episode ends on a
fall (the walker's root below ``TrackingConfig.fall_root_height_m``, 0.5 m), on physics instability, or at the
continuation's end (``horizon_steps``). Reported:

- ``mean_steps_before_fall``: control steps until the episode ended (the cap counts as not fallen);
- ``upright_fraction_at_150``: episodes still running after 150 steps (4.5 s);
- ``fall_fraction``: episodes that ended on a fall before the cap.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from lsp_core.lowlevel.evaluate import Controller, rollout


@dataclasses.dataclass(frozen=True)
class HorizonConfig:
    episodes: int = 64
    horizon_steps: int = 300            # at most the continuations' length
    upright_at: int = 150               # the mark: upright at 150 steps
    seed: int = 12345
    split: str = "valid"                # held-out contexts

    def __post_init__(self) -> None:
        for name in ("episodes", "horizon_steps", "upright_at"):
            if getattr(self, name) < 1:
                raise ValueError(f"HorizonConfig.{name} must be >= 1, got {getattr(self, name)}")


class PriorLatentHorizon:
    """Fixed episodes of :class:`HorizonConfig` on one tracking env with continuations; ``run(controller)``."""

    def __init__(self, cfg: HorizonConfig, store: str, continuations: str, clip_store=None, **env_kwargs) -> None:
        from lsp_core.envs import BatchEnv, make_config

        self.cfg = cfg
        env_cfg = make_config("tracking", store=str(store), split=cfg.split, continuations=str(continuations),
                              continuation_share=1.0, **env_kwargs)
        probe = BatchEnv(env_cfg, 1, cfg.seed, clip_store=clip_store)
        task = probe.task
        continued = [k for k in range(len(task.clip_ids)) if task.seams[k] < task.frames[k]]
        if not continued:
            raise ValueError(f"{continuations}: no continuation of a {cfg.split!r} clip of {store}")
        rng = np.random.default_rng(cfg.seed)
        picks = rng.choice(continued, size=cfg.episodes, replace=len(continued) < cfg.episodes)
        self.starts = [(task.clip_ids[k], int(task.seams[k]) - 1) for k in picks]
        self.limits = np.array([min(cfg.horizon_steps, int(task.frames[k] - task.seams[k])) for k in picks])
        self.env = BatchEnv(env_cfg, cfg.episodes, cfg.seed, clip_store=task.store)

    def run(self, controller: Controller) -> dict:
        episodes = rollout(self.env, controller, self.starts, int(self.limits.max()), limits=self.limits)
        steps = episodes["steps"]
        fell = steps < self.limits
        return {"episodes": int(steps.size), "horizon_steps": int(self.limits.max()),
                "mean_steps_before_fall": float(steps.mean()), "median_steps_before_fall": float(np.median(steps)),
                f"upright_fraction_at_{self.cfg.upright_at}": float((steps >= self.cfg.upright_at).mean()),
                "fall_fraction": float(fell.mean())}
