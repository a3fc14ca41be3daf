"""Run directories and atomic files (docs/DESIGN.md "Stages and the artifacts between them").

A run directory holds ``config.json`` (the full typed config), checkpoints written
atomically (temp file + ``os.replace``; learner checkpoints with their SHA-256 inside,
:mod:`lsp_core.checkpoint_io`),
``metrics.jsonl`` (one flat dict per line, keys
namespaced like ``loss/recons``) and ``plots/*.png``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

from lsp_core.checkpoint_io import (CorruptCheckpoint, load_checked, nonfinite_tensors,  # noqa: F401 (re-exported)
                                    free_bytes, remove_temp_files, save_checked)

# Learner checkpoints: ``learner_<version>.pt``, version zero-padded to 9 digits (the one naming rule)
LEARNER_CHECKPOINT = re.compile(r"^learner_(\d+)\.pt$")


def learner_checkpoint_name(version: int) -> str:
    return f"learner_{int(version):09d}.pt"


def learner_checkpoints(folder: str | os.PathLike) -> list[tuple[int, Path]]:
    """(version, path) of every ``learner_<version>.pt`` in ``folder``, newest first."""
    found = [(int(m.group(1)), p) for p in Path(folder).glob("learner_*.pt") if (m := LEARNER_CHECKPOINT.match(p.name))]
    return sorted(found, reverse=True)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path next to ``path``; on success it is renamed onto ``path``.

    A crash or exception leaves the previous file untouched and no partial file behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def new_run_dir(path: str | os.PathLike) -> Iterator[Path]:
    """``with new_run_dir(path):`` -- when ``path`` did not exist and the block raises before any checkpoint
    (``*.pt``) was written, the directory is removed again: a run that could not start leaves nothing
    half-written (no lone config.json). A resumed run, or one with a checkpoint, is never removed."""
    path = Path(path)
    fresh = not path.exists()
    try:
        yield path
    except Exception:
        if fresh and path.is_dir() and not any(path.rglob("*.pt")):
            shutil.rmtree(path, ignore_errors=True)
        raise


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default))


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text())


def save_torch(path: str | os.PathLike, obj: Any) -> None:
    """``torch.save`` atomically (loadable with ``torch.load(weights_only=True)``)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_torch(path: str | os.PathLike) -> Any:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def load_optimizer_state(optimizer, state: dict, lr: float) -> None:
    """Restore an optimiser from a checkpoint's ``state_dict`` but step at ``lr``, the learner's configured rate:
    the moments are the run's, the step size is the config's (a run resumed with ``--set lr=...`` uses it)."""
    optimizer.load_state_dict(state)
    for group in optimizer.param_groups:
        group["lr"] = lr


def save_png(fig, path: str | os.PathLike, dpi: int = 100, **savefig_kwargs) -> Path:
    """Write a matplotlib figure as PNG atomically (parents created) and close it; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, **savefig_kwargs)
    plt.close(fig)
    return path


def run_identity(run_dir: str | os.PathLike, name: str = "learner_id") -> str:
    """The identity a service of this run announces (e.g. the learner's id in its weights, DESIGN.md "Trust"):
    ``<run_dir>/<name>``, a random hex id written once (atomically) and read back on every restart."""
    import uuid

    path = Path(run_dir) / name
    if path.exists():
        value = path.read_text().strip()
        if value and all(c in "0123456789abcdef" for c in value):
            return value
    value = uuid.uuid4().hex
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(value + "\n")
    except OSError as exc:      # a full disk: this process still has an identity, a restart will draw another
        log.error("could not write %s (%s; %s free); this identity lasts until the process ends", path, exc,
                  format_bytes(free_bytes(path.parent)))
    return value


def config_to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)


STEP_KEYS = ("step", "samples", "learner/updates")      # the x axis of a metrics row, first one present
CURVE_WORDS = ("loss", "nll", "return", "reward", "success", "episode_length", "_per_s", "kl")   # drawn at close
log = logging.getLogger("lsp.runio")


class MetricsWriter:
    """The one place a run's metric dicts go: ``metrics.jsonl`` (one JSON object per line) and TensorBoard
    event files in ``<run_dir>/tensorboard/`` (keys are already ``group/name`` tags; ``tensorboard --logdir
    runs/``). ``close()`` draws ``plots/learning_curve.png`` from metrics.jsonl.

    A file whose last line was cut off by a crash gets a newline first, so the first new row starts a
    fresh line. Without the ``tensorboard`` package only metrics.jsonl is written (one warning). A row that
    cannot be written (full disk, I/O error) is dropped and counted (``failed_rows``), with one warning per run
    of failures naming the free space: a metrics file never stops a run."""

    def __init__(self, path: str | os.PathLike, tensorboard: bool = True,
                 curve_png: str | None = "learning_curve.png") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.exists() and self.path.stat().st_size > 0 and _last_byte(self.path) != b"\n"
        self._file = open(self.path, "a", buffering=1)
        if partial:
            with contextlib.suppress(OSError):    # a full disk: the first row that fits starts after the half line
                self._file.write("\n")             # the crashed writer's half line stays one bad line, skipped on read
        self.curve_png = curve_png
        self._rows = self.failed_rows = 0
        self._failing = False
        self._tb = _summary_writer(self.path.parent / "tensorboard") if tensorboard else None
        self._tb_dir = self.path.parent / "tensorboard" if self._tb is not None else None   # None: no tensorboard

    def write(self, metrics: dict) -> None:
        record = {"time": time.time(), **metrics}
        try:
            self._file.write(json.dumps(record, default=_json_default) + "\n")
        except OSError as exc:
            self.failed_rows += 1
            if not self._failing:
                log.warning("could not write %s (%s; %s free); dropping rows until it works again", self.path,
                            exc, format_bytes(free_bytes(self.path.parent)))
            self._failing = True
            return
        if self._failing:
            log.info("%s is written again (%d rows dropped)", self.path, self.failed_rows)
            self._failing = False
        self._rows += 1
        if self._tb is None and self._tb_dir is not None:
            with contextlib.suppress(OSError):             # after a failure: a fresh event file, once one fits
                self._tb = _summary_writer(self._tb_dir)
        if self._tb is not None:
            step = next((int(metrics[k]) for k in STEP_KEYS if isinstance(metrics.get(k), (int, float))), self._rows)
            try:
                for key, value in metrics.items():
                    if key not in STEP_KEYS and isinstance(value, (int, float)) and not isinstance(value, bool):
                        self._tb.add_scalar(key, value, step, walltime=record["time"])
            except Exception as exc:   # its writer thread died (a full disk): reopened when a row is written again
                log.warning("TensorBoard events in %s stopped (%s); reopened once rows are written again",
                            self._tb_dir, exc)
                with contextlib.suppress(Exception):
                    self._tb.close()
                self._tb = None

    def close(self) -> None:
        try:
            self._file.close()
        except OSError as exc:       # the last buffered row on a full disk
            log.warning("could not finish %s: %s", self.path, exc)
        if self._tb is not None:
            try:
                self._tb.close()
            except Exception as exc:   # its writer thread died on a full disk
                log.warning("could not finish the TensorBoard events in %s: %s", self._tb_dir, exc)
        if self.curve_png:
            try:
                plot_learning_curve(self.path, self.path.parent / "plots" / self.curve_png)
            except Exception as exc:   # a picture must never fail a finished run
                log.warning("could not draw %s: %s", self.curve_png, exc)


def format_bytes(count: int | None) -> str:
    """``1.5 MB``-style size for messages (``?`` when unknown)."""
    if count is None:
        return "?"
    for unit in ("B", "KB", "MB", "GB"):
        if abs(count) < 1000:
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1000
    return f"{count:.1f} TB"


def _last_byte(path: Path) -> bytes:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1)


_TB_WARNED = False


def _summary_writer(log_dir: Path):
    """``torch.utils.tensorboard.SummaryWriter`` on ``log_dir``, or None (one warning) without tensorboard."""
    global _TB_WARNED
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        if not _TB_WARNED:
            _TB_WARNED = True
            log.warning("no TensorBoard event files (%s); `pip install tensorboard` to get them", exc)
        return None
    return SummaryWriter(log_dir=str(log_dir), flush_secs=10)


def read_metrics_counted(path: str | os.PathLike) -> tuple[list[dict], int]:
    """(rows, number of bad lines) of a metrics.jsonl: lines that are not UTF-8, not JSON, or not a JSON
    object (a half line from a crash, a stray value) are skipped and counted."""
    path = Path(path)
    if not path.exists():
        return [], 0
    rows, bad = [], 0
    for raw in path.read_bytes().splitlines():
        if not raw.strip():
            continue
        try:
            row = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            bad += 1
            continue
        if isinstance(row, dict):
            rows.append(row)
        else:
            bad += 1
    return rows, bad


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The rows of a metrics.jsonl; bad lines are skipped, and their count logged as one warning."""
    rows, bad = read_metrics_counted(path)
    if bad:
        log.warning("%s: skipped %d unreadable line(s)", path, bad)
    return rows


def curve_keys(rows: list[dict], limit: int = 9) -> list[str]:
    """The numeric keys worth a learning-curve panel (losses, returns, rewards, rates), in first-seen order."""
    keys: dict[str, None] = {}
    for row in rows:
        for key, value in row.items():
            if key in STEP_KEYS or key == "time" or key.startswith("time/"):
                continue
            if isinstance(value, (int, float)) and not isinstance(value, bool) and any(w in key for w in CURVE_WORDS):
                keys.setdefault(key)
    return list(keys)[:limit]


def plot_learning_curve(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path | None:
    """One panel per :func:`curve_keys` key against the row's step (:data:`STEP_KEYS`); None without rows."""
    rows = read_metrics(metrics_path)
    keys = curve_keys(rows)
    if not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(keys))
    nrows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4.5 * cols, 3.2 * nrows), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        with_key = [(i, r) for i, r in enumerate(rows) if key in r]
        xlabel = next((k for k in STEP_KEYS if k in with_key[0][1]), "row")
        pts = [(r.get(xlabel, i), r[key]) for i, r in with_key]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], lw=1.2)
        ax.set(title=key, xlabel=xlabel)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle(Path(metrics_path).parent.name)
    fig.tight_layout()
    return save_png(fig, png_path)


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")
