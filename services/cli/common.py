"""Small helpers shared by command modules: data location, presets, JSON output, run directories."""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from lsp_core.preset_names import PRESET_NAMES, STAGE_PRESETS  # noqa: F401  (STAGE_PRESETS re-exported)

DATA_ENV = "LSP_DATA"
EXIT_CONFIG = 78          # sysexits.h EX_CONFIG: the command cannot run as configured; launchers do not restart it


class ConfigError(Exception):
    """Bad flags, names or files: ``lsp`` prints ``lsp <command>: <message>`` on one line and exits
    :data:`EXIT_CONFIG`, and a launcher (``lsp up``, ``lsp actors``) stops instead of restarting the child."""


def add_data_flag(parser, help: str = "clip store or raw mocap folder (default: $LSP_DATA)") -> None:
    parser.add_argument("--data", default=None, help=help)


PRESETS = PRESET_NAMES
"""The preset names every ``--preset`` takes (:mod:`lsp_core.preset_names`); a stage without a value set for a
name refuses it at parse time, naming its own (:data:`STAGE_PRESETS`)."""


class _PresetAction(argparse.Action):
    def __init__(self, option_strings, dest, supported=PRESETS, stage="this command", **kwargs):
        self.supported, self.stage = tuple(supported), stage
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, value, option_string=None):
        if value not in self.supported:
            parser.error(f"--preset {value!r} is not defined for {self.stage} (its presets: {', '.join(self.supported)})")
        setattr(namespace, self.dest, value)


def add_preset_flag(parser, default: str | None, help: str, supported=PRESETS, stage: str = "this command") -> None:
    """``--preset`` with the shared choices :data:`PRESETS`; names outside ``supported`` are refused."""
    if default is not None and default not in supported:
        raise ValueError(f"preset default {default!r} is not among {supported}")
    parser.add_argument("--preset", default=default, choices=PRESETS, action=_PresetAction, supported=supported,
                        stage=stage, help=help)


def resolve_data(value: str | None) -> Path:
    """``--data`` if given, else ``$LSP_DATA``; a clear error when neither is set."""
    value = value or os.environ.get(DATA_ENV)
    if not value:
        raise SystemExit(f"no data location: pass --data DIR or set {DATA_ENV}")
    path = Path(value).expanduser()
    if not path.exists():
        raise SystemExit(f"data location {path} does not exist (from --data or {DATA_ENV})")
    return path


QUICK_DEMO_SCALE = 0.25  # `lsp demo --quick`: every training budget at a quarter (the CI smoke run)


def demo_budget(args, full: float) -> float:
    """A demo step's training budget: ``full``, or ``QUICK_DEMO_SCALE`` of it under ``lsp demo --quick``."""
    if getattr(args, "quick", False):
        scaled = full * QUICK_DEMO_SCALE
        return max(1, int(scaled)) if isinstance(full, int) else scaled
    return full


def print_json(obj) -> None:
    """Print one JSON object on one line (the last line of a --json command)."""
    from lsp_core.runio import _json_default

    print(json.dumps(obj, sort_keys=True, default=_json_default), flush=True)


def add_sampler_flags(parser) -> None:
    """``--precision``, ``--compile``, ``--device``, ``--sampler`` for commands that sample from the prior
    (lsp_core.models.prior_sampler.SamplerConfig; docs/CONTRACTS.md "Prior sampling precision")."""
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                        help="prior sampling arithmetic: fp32 (reference) or bf16 matmuls (default fp32)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the prior's per-token step, eager if compiling fails (default off)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                        help="device of the prior's sampler (default cpu)")
    parser.add_argument("--sampler", default="fast", choices=("fast", "reference"),
                        help="prior sampling code: fast (fused single-token step; fp32 bit-identical to the "
                             "reference) or reference (the model's own modules) (default fast)")
