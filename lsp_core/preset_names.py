"""Preset names, defined once and importable without torch (so ``lsp --help`` stays fast).

A preset changes values, never code paths (docs/DESIGN.md). ``paper``: the paper's values (every config
default); ``small``: one machine (only the V-MPO low level defines it so far); ``cpu``: the V-MPO low level's
warm-started 2-core recipe (:mod:`lsp_core.lowlevel.warmstart`); ``tiny``: CPU smoke runs in CI
minutes. Each stage's own table lives in its preset module (:mod:`lsp_core.training.presets` for the VAE and the
prior, :mod:`lsp_core.lowlevel.presets` for V-MPO, :mod:`lsp_core.highlevel.presets` for SAC, the transfer tasks
and planning); :data:`STAGE_PRESETS` says which names each stage offers, and a test checks it against the tables.
"""
from __future__ import annotations

PRESET_NAMES: tuple[str, ...] = ("paper", "small", "cpu", "tiny")
STAGE_PRESETS: dict[str, tuple[str, ...]] = {
    "models": ("paper", "tiny"),
    "lowlevel": ("paper", "small", "cpu", "tiny"),
    "highlevel": ("paper", "tiny"),
    "plan": ("paper", "tiny"),
}
