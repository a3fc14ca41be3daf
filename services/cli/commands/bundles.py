"""``lsp models check`` and ``lsp models pack``: the shipped model bundles in ``models/`` (lsp_core.lowlevel.bundle)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from services.cli.common import ConfigError, print_json

DEFAULT_BUNDLE = Path(__file__).resolve().parents[3] / "models" / "lowlevel_cpu"


def default_bundle() -> Path | None:
    """The shipped bundle that commands needing a low level use when none is given (None when it is absent)."""
    return DEFAULT_BUNDLE if (DEFAULT_BUNDLE / "manifest.json").exists() else None


def register(cli) -> None:
    p = cli.command("models", "check", cmd_check, group_help="shipped model bundles (models/<name>)",
                    help="verify a bundle's files against its manifest (size and sha256) and print the manifest",
                    example="lsp models check models/lowlevel_cpu --json")
    p.add_argument("bundle", nargs="?", default=str(DEFAULT_BUNDLE), help=f"bundle folder (default: {DEFAULT_BUNDLE})")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")

    p = cli.command("models", "pack", cmd_pack,
                    help="write a bundle: the VAE and prior of --model-run-dir, pi_lo of --lowlevel-run-dir, a manifest",
                    example="lsp models pack --out models/lowlevel_cpu --model-run-dir runs/tiny "
                            "--lowlevel-run-dir runs/cpu_lh --info runs/cpu_lh/bundle_info.json")
    p.add_argument("--out", required=True, metavar="DIR", help="bundle folder (replaced file by file)")
    p.add_argument("--model-run-dir", "--model-run", dest="model_run_dir", required=True, metavar="DIR",
                   help="run with vae.pt, prior.pt, config.json")
    p.add_argument("--prior-run-dir", "--prior-run", dest="prior_run_dir", default=None, metavar="DIR",
                   help="run with prior.pt (default: --model-run-dir)")
    p.add_argument("--lowlevel-run-dir", "--lowlevel-run", dest="lowlevel_run_dir", required=True, metavar="DIR",
                   help="low-level run (checkpoints/learner_*.pt)")
    p.add_argument("--info", default=None, metavar="JSON",
                   help="a JSON object merged into the manifest: commands, env steps, wall time, host load, figures "
                        "(default: none; the commit and the load average are always added)")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")


def cmd_check(args) -> int:
    from lsp_core.lowlevel.bundle import BundleError, check_bundle

    try:
        manifest = check_bundle(args.bundle)
    except BundleError as exc:
        raise ConfigError(str(exc)) from None
    print_json(manifest) if args.json else print(json.dumps(manifest, indent=2))
    return 0


def cmd_pack(args) -> int:
    from lsp_core.lowlevel.bundle import BundleError, git_commit, write_bundle
    from lsp_core.runio import read_json

    info = read_json(args.info) if args.info else {}
    if not isinstance(info, dict):
        raise ConfigError(f"--info {args.info}: must hold a JSON object")
    info.setdefault("commit", git_commit(Path(__file__).resolve().parents[3]))
    info.setdefault("load_avg_1min_at_pack", os.getloadavg()[0])
    try:
        manifest = write_bundle(args.out, args.model_run_dir, args.lowlevel_run_dir, info, prior_run=args.prior_run_dir)
    except (BundleError, FileNotFoundError) as exc:
        raise ConfigError(str(exc)) from None
    print_json(manifest) if args.json else print(json.dumps(manifest, indent=2))
    return 0
