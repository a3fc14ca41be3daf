"""High-level presets: SAC, transfer runs and planning (App. C.4, App. "Planning"; a preset changes values,
never code paths).

``paper``: the paper's values (the config defaults). ``tiny``: CPU minutes (30k samples, schedules
scaled to the budget, a narrower SAC). Names come from :data:`lsp_core.preset_names.PRESET_NAMES`,
the list every stage shares; :func:`lsp_core.highlevel.harness.preset` builds a ``HighLevelConfig`` from
:func:`transfer_values`, ``services/learner/sac.py`` takes :func:`sac_preset`, ``lsp plan`` :data:`PLAN_PRESETS`.
"""
from __future__ import annotations

from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.sac import SACConfig
from lsp_core.preset_names import STAGE_PRESETS
from lsp_core.training.presets import check_preset

SAC_PRESETS = STAGE_PRESETS["highlevel"]
TINY_TOTAL_SAMPLES = 30_000

# lsp plan: goals (fixed-seed GoToSphere instances), candidate sequences and their horizon (App. "Planning")
PLAN_PRESETS = {"paper": {"goals": 50, "candidates": 1024, "horizon": 64},
                "tiny": {"goals": 10, "candidates": 128, "horizon": 32}}


def sac_preset(name: str) -> SACConfig:
    """The SACConfig of preset ``name`` (paper: App. C.4 table)."""
    check_preset(name, SAC_PRESETS, "high-level SAC")
    if name == "paper":
        return SACConfig()
    return SACConfig(lr=1e-3, gamma=0.95, batch_size=128, replay_size=200_000, samples_per_update=20, grad_steps=10,
                     warmup_samples=2_000, hidden=64, init_temperature=0.1)


def transfer_values(name: str, total_samples: int | None = None) -> dict:
    """``HighLevelConfig`` field values of preset ``name`` (paper: none, the defaults are the paper's);
    tiny scales evaluation and annealing to ``total_samples`` (default 30k): Explore's eps anneals over the first
    half of the budget (the paper: 10M of 20M+ samples, Sec. 3.1, App. C.4), Regularize's delta over all of it, and
    every evaluation plays 50 fixed instances (App. C.4's protocol)."""
    check_preset(name, SAC_PRESETS, "high-level SAC")
    if name == "paper":
        return {} if total_samples is None else {"total_samples": total_samples}
    total = TINY_TOTAL_SAMPLES if total_samples is None else total_samples
    return dict(total_samples=total, eval_every=max(1, total // 6), eval_episodes=50, num_envs=10, sac=sac_preset(name),
                explore=integ.ExploreConfig(eps_anneal_samples=max(1, total // 2)),
                regularize=integ.RegularizeConfig(delta_anneal_samples=total),
                task_overrides={"area_m": 4.0, "max_steps": 300, "radius_m": 2.0})
