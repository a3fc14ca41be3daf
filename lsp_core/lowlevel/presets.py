"""V-MPO presets (paper App. C.3; a preset changes values, never code paths).

``paper``: the :class:`~lsp_core.lowlevel.vmpo.VMPOConfig` defaults (App. C.3 values); ``small`` and
``tiny``: narrower networks and smaller batches for one machine and for CI; ``cpu``: the ``small`` network
fine-tuned after a supervised warm start (:mod:`lsp_core.lowlevel.warmstart`; a documented deviation). Names come from
:data:`lsp_core.preset_names.PRESET_NAMES`, the list every stage shares.
"""
from __future__ import annotations

from lsp_core.training.presets import check_preset

VMPO_PRESETS: dict[str, dict] = {
    "paper": {},
    "small": {"hidden": 256, "layers": 4, "batch_trajectories": 32, "lr": 3e-4, "dual_lr": 1e-3,
              "target_update_interval": 20},
    # Not the paper's recipe (docs/CONTRACTS.md "Low-level evaluation and the cpu preset"): a 4 x 256 D2RL network a
    # CPU can step, warm-started by lsp_core.lowlevel.warmstart before V-MPO fine-tunes it (`lsp train lowlevel --preset cpu`).
    # Its lr falls linearly to a fifth over 18,000 updates (about 54 min of a quiet 2-core host): at a constant 1e-4 the
    # held-out walk peaked near update 10,000 and slid back, and a resume at 3e-5 recovered it (docs/results.md).
    "cpu": {"hidden": 256, "layers": 4, "batch_trajectories": 32, "lr": 1e-4, "dual_lr": 1e-3,
            "target_update_interval": 20, "eps_alpha_sigma": 1e-4, "lr_decay_updates": 18000, "lr_final_fraction": 0.2},
    "tiny": {"hidden": 64, "layers": 4, "batch_trajectories": 16, "lr": 1e-3, "dual_lr": 1e-2,
             "target_update_interval": 10, "eps_alpha_sigma": 1e-3},
}

# ``lsp run lowlevel`` sizes per preset: envs per actor process and how long a run lasts (None: until stopped)
LOWLEVEL_RUN_SIZES: dict[str, dict] = {"tiny": {"envs_per_actor": 8, "seconds": 150.0},
                                       "small": {"envs_per_actor": 16, "seconds": 1800.0},
                                       "cpu": {"envs_per_actor": 16, "seconds": 1800.0},
                                       "paper": {"envs_per_actor": 160, "seconds": None}}


def vmpo_overrides(name: str) -> dict:
    """The VMPOConfig fields preset ``name`` changes (ValueError naming the choices)."""
    check_preset(name, tuple(VMPO_PRESETS), "V-MPO")
    return dict(VMPO_PRESETS[name])
