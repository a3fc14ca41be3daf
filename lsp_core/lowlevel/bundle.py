"""Shipped model bundles: a VAE, its prior and a pi_lo in one folder of the repository (``models/<name>``), with a
manifest, so that every run can start from trained models and every training period can add to them.

A bundle is at once a VAE/prior run directory (``vae.pt``, ``prior.pt``, ``config.json`` as ``lsp train vae`` /
``lsp train prior`` write them; ``--vae-run-dir models/<name>``) and a low-level run directory
(``checkpoints/learner_<version>.pt``: the untrained version 0, the baseline of ``lsp eval lowlevel``, and the newest
pi_lo; ``metrics.jsonl``, the learner's whole curve; ``--lowlevel-run-dir models/<name>``). ``manifest.json`` lists
every file with its size and sha256, and says how the bundle was made: the commands, the commit, env steps, updates,
wall time, host and load, and the ``lsp eval lowlevel`` figures. :func:`check_bundle` verifies it;
:func:`resume_into` seeds a new low-level run directory from it (checkpoints and curve), so ``lsp train lowlevel
--resume-from models/<name>`` continues training and :func:`write_bundle` then writes the next bundle.

Latents are not shipped: they belong to a store (``lsp encode --run-dir models/<name> --data STORE`` writes them
into ``models/<name>/latents``, which git ignores).
"""
from __future__ import annotations

import json
import platform
import shutil
import subprocess
from pathlib import Path

from lsp_core.runio import atomic_path, learner_checkpoints, read_json, write_json

MANIFEST = "manifest.json"
FORMAT = "lsp-bundle-1"
MODEL_FILES = ("vae.pt", "prior.pt", "config.json")
MAX_BUNDLE_BYTES = 25 * 1024 * 1024     # the bound for models/ in all
MAX_METRIC_ROWS = 2000                  # metrics.jsonl is thinned to about this many rows (evenly, the last kept)


def file_sha256(path: str | Path) -> str:
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


class BundleError(ValueError):
    """A bundle whose files do not match its manifest, or that lacks one."""


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _checkpoint_files(folder: Path, version_path: Path) -> list[Path]:
    """A learner checkpoint and its sidecar files (``<name>.sha256`` and the like)."""
    return [version_path] + sorted(p for p in folder.glob(version_path.name + ".*") if not p.name.endswith(".corrupt"))


POLICY_KEYS = ("algo", "version", "config", "policy_arch", "policy")


def _policy_only(src: Path, dst: Path) -> Path:
    """``src`` (a learner checkpoint) reduced to its policy (``POLICY_KEYS``), written to ``dst`` with its checksum."""
    from lsp_core.runio import load_checked, save_checked

    state = load_checked(src)
    if isinstance(state, dict) and set(state) - set(POLICY_KEYS):
        save_checked(dst, {k: state[k] for k in POLICY_KEYS if k in state})
    elif src.resolve() != dst.resolve():
        _copy(src, dst)
    return dst


def _thinned_metrics(src: Path, dst: Path, max_rows: int = MAX_METRIC_ROWS) -> Path:
    """Every k-th line of ``src`` (and its last) so that at most about ``max_rows`` remain, written to ``dst``."""
    lines = [line for line in src.read_text().splitlines() if line.strip()]
    step = max(1, -(-len(lines) // max_rows))
    kept = lines[::step] + ([lines[-1]] if lines and (len(lines) - 1) % step else [])
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("".join(line + "\n" for line in kept))
    return dst


def git_commit(repo: Path | None = None) -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def write_bundle(out_dir: str | Path, model_run: str | Path, lowlevel_run: str | Path, info: dict,
                 prior_run: str | Path | None = None) -> dict:
    """Copy the VAE / prior of ``model_run`` (the prior of ``prior_run`` when given) and pi_lo of ``lowlevel_run``
    (version 0 and the newest checkpoint, metrics.jsonl, eval_lowlevel.json, the learning-curve PNGs) into
    ``out_dir``; write its manifest with ``info`` (commands, env steps, wall time, host, load, figures). Returns the
    manifest. Files already in ``out_dir`` that the new bundle does not hold are removed (one version per bundle;
    git keeps the history)."""
    out_dir, model_run, lowlevel_run = Path(out_dir), Path(model_run), Path(lowlevel_run)
    prior_run = Path(prior_run) if prior_run else model_run
    wanted: dict[str, Path] = {}
    for name in MODEL_FILES:
        src = (prior_run if name == "prior.pt" else model_run) / name
        if not src.exists():
            raise FileNotFoundError(f"bundle: {src} does not exist")
        wanted[name] = src
    ckpt_dir = lowlevel_run / "checkpoints"
    found = learner_checkpoints(ckpt_dir)            # newest first
    if not found:
        raise FileNotFoundError(f"bundle: no learner_<version>.pt under {ckpt_dir}")
    newest = found[0][1]
    for f in _checkpoint_files(ckpt_dir, newest):
        wanted[f"checkpoints/{f.name}"] = f
    baseline = [p for v, p in found if v == 0 and p != newest]
    for extra in ("eval_lowlevel.json", "warmstart.json", "plots/eval_lowlevel.png", "plots/lowlevel_learning_curve.png"):
        if (lowlevel_run / extra).exists():
            wanted[extra] = lowlevel_run / extra
    if (lowlevel_run / "metrics.jsonl").exists():      # the whole history's curve, thinned so bundles stay small
        wanted["metrics.jsonl"] = _thinned_metrics(lowlevel_run / "metrics.jsonl", out_dir / ".metrics.thinned")
    if baseline:          # version 0, the untrained baseline of `lsp eval lowlevel`: its policy is all that is read
        stripped = _policy_only(baseline[0], out_dir / "checkpoints" / baseline[0].name)
        for f in _checkpoint_files(stripped.parent, stripped):
            wanted[f"checkpoints/{f.name}"] = f
    total = sum(p.stat().st_size for p in wanted.values())
    if total > MAX_BUNDLE_BYTES:
        raise BundleError(f"bundle {out_dir}: {total / 2**20:.1f} MiB is over the {MAX_BUNDLE_BYTES / 2**20:.0f} MiB bound")
    for rel, src in wanted.items():
        if src.resolve() != (out_dir / rel).resolve():
            _copy(src, out_dir / rel)
    (out_dir / ".metrics.thinned").unlink(missing_ok=True)
    for old in [p for p in out_dir.rglob("*") if p.is_file() and p.name != MANIFEST and not _ignored(out_dir, p)]:
        if old.relative_to(out_dir).as_posix() not in wanted:
            old.unlink()
    files = [{"path": rel, "bytes": (out_dir / rel).stat().st_size, "sha256": file_sha256(out_dir / rel)}
             for rel in sorted(wanted)]
    manifest = {"format": FORMAT, "name": out_dir.name, "files": files, "total_bytes": sum(f["bytes"] for f in files),
                "policy_version": found[0][0], "host": {"platform": platform.platform(), "python": platform.python_version()},
                **info}
    write_json(out_dir / MANIFEST, manifest)
    return manifest


def _ignored(root: Path, path: Path) -> bool:
    """Files a bundle never lists: the store-specific latents and evaluation by-products."""
    rel = path.relative_to(root).parts
    return rel[0] == "latents" or path.name in ("eval_continuations.npz", "continuations.npz")


def check_bundle(bundle_dir: str | Path) -> dict:
    """The manifest of ``bundle_dir`` after checking every listed file's size and sha256 (BundleError naming the first
    file that differs or is missing, and any file the manifest does not list)."""
    bundle_dir = Path(bundle_dir)
    path = bundle_dir / MANIFEST
    if not path.exists():
        raise BundleError(f"{bundle_dir} has no {MANIFEST}: not a model bundle")
    try:
        manifest = read_json(path)
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path} is not readable JSON: {exc}") from None
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    listed = set()
    for entry in manifest.get("files", []):
        f = bundle_dir / entry["path"]
        listed.add(entry["path"])
        if not f.exists():
            raise BundleError(f"bundle {bundle_dir}: {entry['path']} is listed in the manifest but missing")
        if f.stat().st_size != entry["bytes"] or file_sha256(f) != entry["sha256"]:
            raise BundleError(f"bundle {bundle_dir}: {entry['path']} does not match its manifest sha256 "
                              f"(changed or corrupt)")
    extra = [p.relative_to(bundle_dir).as_posix() for p in bundle_dir.rglob("*")
             if p.is_file() and p.name != MANIFEST and not _ignored(bundle_dir, p)
             and p.relative_to(bundle_dir).as_posix() not in listed]
    if extra:
        raise BundleError(f"bundle {bundle_dir}: {extra[0]} is not in the manifest")
    return manifest


def resume_into(bundle_dir: str | Path, run_dir: str | Path) -> dict:
    """Seed the low-level run ``run_dir`` from a checked bundle: its checkpoints (so the learner resumes from the
    newest, and version 0 stays the baseline) and its metrics.jsonl (the curve then covers the whole history).
    Refuses a run directory that already has checkpoints. Returns the bundle's manifest."""
    bundle_dir, run_dir = Path(bundle_dir), Path(run_dir)
    manifest = check_bundle(bundle_dir)
    if learner_checkpoints(run_dir / "checkpoints"):
        raise BundleError(f"--resume-from {bundle_dir}: {run_dir / 'checkpoints'} already has checkpoints; "
                          f"resume that run instead, or give a new --run-dir")
    for entry in manifest["files"]:
        rel = entry["path"]
        if rel.startswith("checkpoints/") or rel in ("metrics.jsonl", "warmstart.json"):
            _copy(bundle_dir / rel, run_dir / rel)
    write_json(run_dir / "resumed_from.json", {"bundle": str(bundle_dir.resolve()), "manifest": manifest})
    return manifest
