"""Typed task configs; defaults are the paper's values (Sec. 2.3, 4, App. B, App. C, App. "Planning").

Lengths in Gaps and Stairs are Gehring et al. (2021)'s, multiplied by ``scale`` = 1.3
(App. B: "we scale stairs, gap and platform lengths by 130%").
"""
from __future__ import annotations

import dataclasses

CONTROL_DT_S = 0.03  # App. A: 33.3 Hz control
PHYSICS_DT_S = 0.005
SUBSTEPS = 6


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Fields shared by all tasks."""

    max_steps: int = 1000  # App. B: 1000 steps = 30 s

    name = "task"

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (int, float)) and not isinstance(value, bool) and value < 0:
                raise ValueError(f"{type(self).__name__}.{f.name} must be >= 0, got {value}")
        if self.max_steps < 1:
            raise ValueError(f"{type(self).__name__}.max_steps must be >= 1, got {self.max_steps}")


@dataclasses.dataclass(frozen=True)
class TrackingConfig(TaskConfig):
    """Mocap tracking for low-level pre-training (Sec. 2.3, App. C; CoMic)."""

    store: str = ""  # clip store directory (lsp data import)
    split: str = "train"  # "train", "valid" or "all"
    vae_run: str = ""  # the VAE run whose latents (`lsp encode --run-dir VAE_RUN`, <vae_run>/latents) feed z_{t+k}
    # k: the policy sees z_{t+k} (Sec. 2.3), k = the encoder's half width, read from the latents' meta.json
    # (None); a set value that differs from it is refused, naming both
    latent_offset: int | None = None
    use_latents: bool = True  # False: "latent" is all zeros (no `lsp encode` output needed)
    termination_error_threshold: float = 0.3  # CoMic early termination
    min_steps: int = 10  # latest start frame is T - 1 - min_steps (dm_control default)
    future_root_steps: tuple[int, ...] = (1, 2, 4, 8, 16)  # App. C: future relative root positions for V
    max_steps: int = 100_000  # episodes end at the clip's end or on early termination
    # long-horizon references (lsp_core.lowlevel.continuations; a deviation from App. C.3): a continuations.npz whose
    # entries extend their clips; "" = none. Past a clip's own end an episode ends on a fall, not the 0.3 error cut
    continuations: str = ""
    fall_root_height_m: float = 0.5  # a fall: the root (pelvis) below this; in the CMU clips it is 0.95-1.44 m (1st-99th pct)
    continuation_share: float = 0.5  # with continuations: the share of episodes that start on a continued clip

    name = "tracking"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.store:
            raise ValueError("TrackingConfig.store: a clip store directory is required (lsp data import)")
        if self.split not in ("train", "valid", "all"):
            raise ValueError(f"TrackingConfig.split must be 'train', 'valid' or 'all', got {self.split!r}")
        if self.termination_error_threshold <= 0:
            raise ValueError("TrackingConfig.termination_error_threshold must be > 0")
        if not self.future_root_steps or min(self.future_root_steps) < 1:
            raise ValueError(f"TrackingConfig.future_root_steps must be >= 1, got {self.future_root_steps}")
        if not (self.fall_root_height_m == self.fall_root_height_m and 0 < self.fall_root_height_m < 2):
            raise ValueError(f"TrackingConfig.fall_root_height_m must be in (0, 2) m, got {self.fall_root_height_m}")
        if not 0.0 <= self.continuation_share <= 1.0:
            raise ValueError(f"TrackingConfig.continuation_share must be in [0, 1], got {self.continuation_share}")


@dataclasses.dataclass(frozen=True)
class GoToTargetsConfig(TaskConfig):
    """App. B: goals uniform in an 8x8 m area, reward 1 within 0.5 m, next goal immediately."""

    area_m: float = 8.0
    reach_m: float = 0.5

    name = "gototargets"


@dataclasses.dataclass(frozen=True)
class GapsConfig(TaskConfig):
    """App. B / Gehring et al. 2021: platforms and gaps of random length, scaled by 1.3."""

    scale: float = 1.3
    min_gap_m: float = 0.2
    max_gap_m: float = 0.7
    min_platform_m: float = 1.0
    max_platform_m: float = 2.5
    start_platform_m: float = 4.0  # the start platform ends at scale * 4 m
    num_platforms: int = 30

    name = "gaps"


@dataclasses.dataclass(frozen=True)
class ButterfliesConfig(TaskConfig):
    """App. B: 10 spheres in a 4x4 m area at 1.43-2.73 m, net on the left hand, 10 degree raster."""

    num_spheres: int = 10
    area_m: float = 4.0
    min_height_m: float = 1.43
    max_height_m: float = 2.73
    cell_deg: int = 10

    name = "butterflies"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cell_deg < 1 or 180 % self.cell_deg:
            raise ValueError(f"ButterfliesConfig.cell_deg must divide 180, got {self.cell_deg}")


@dataclasses.dataclass(frozen=True)
class StairsConfig(TaskConfig):
    """App. B / Gehring et al. 2021: 10 stairs up, a top platform, 10 stairs down; lengths x 1.3."""

    scale: float = 1.3
    step_height_m: float = 0.2
    min_step_m: float = 0.5
    max_step_m: float = 1.0
    num_stairs: int = 20
    start_m: float = 3.0
    top_half_m: float = 3.0

    name = "stairs"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_stairs < 2 or self.num_stairs % 2:
            raise ValueError(f"StairsConfig.num_stairs must be even and >= 2, got {self.num_stairs}")


@dataclasses.dataclass(frozen=True)
class GoToSphereConfig(TaskConfig):
    """App. "Planning": goal on a 4 m circle; within 0.5 m ends the episode (success)."""

    radius_m: float = 4.0
    reach_m: float = 0.5

    name = "gotosphere"


CONFIGS: dict[str, type[TaskConfig]] = {
    cls.name: cls for cls in (TrackingConfig, GoToTargetsConfig, GapsConfig, ButterfliesConfig, StairsConfig,
                              GoToSphereConfig)
}


def make_config(task, **overrides) -> TaskConfig:
    """A config from a task name (see ``CONFIGS``) and field overrides, or a config passed through."""
    if isinstance(task, TaskConfig):
        return dataclasses.replace(task, **overrides) if overrides else task
    key = str(task).lower()
    if key not in CONFIGS:
        raise ValueError(f"unknown task {task!r}; choose one of {sorted(CONFIGS)}")
    cls = CONFIGS[key]
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown}; fields: {sorted(names)}")
    return cls(**overrides)
