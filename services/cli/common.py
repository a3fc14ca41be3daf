"""Small helpers shared by command modules: data location, JSON output, run directories."""
from __future__ import annotations

import json
import os
from pathlib import Path

DATA_ENV = "LSP_DATA"
EXIT_CONFIG = 78          # sysexits.h EX_CONFIG: the command cannot run as configured; launchers do not restart it


class ConfigError(Exception):
    """Bad flags, names or files: ``lsp`` prints ``lsp <command>: <message>`` on one line and exits
    :data:`EXIT_CONFIG`, and a launcher (``lsp up``, ``lsp actors``) stops instead of restarting the child."""


def add_data_flag(parser, help: str = "clip store or raw mocap folder (default: $LSP_DATA)") -> None:
    parser.add_argument("--data", default=None, help=help)


def resolve_data(value: str | None) -> Path:
    """``--data`` if given, else ``$LSP_DATA``; a clear error when neither is set."""
    value = value or os.environ.get(DATA_ENV)
    if not value:
        raise SystemExit(f"no data location: pass --data DIR or set {DATA_ENV}")
    path = Path(value).expanduser()
    if not path.exists():
        raise SystemExit(f"data location {path} does not exist (from --data or {DATA_ENV})")
    return path


def print_json(obj) -> None:
    """Print one JSON object on one line (the last line of a --json command)."""
    from lsp_core.runio import _json_default

    print(json.dumps(obj, sort_keys=True, default=_json_default), flush=True)
