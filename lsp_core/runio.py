"""Run directories and atomic files (docs/DESIGN.md "Stages and the artifacts between them").

A run directory holds ``config.json`` (the full typed config), checkpoints written
atomically (temp file + ``os.replace``; learner checkpoints with a SHA-256 beside them, :func:`save_checked`),
``metrics.jsonl`` (one flat dict per line, keys
namespaced like ``loss/recons``) and ``plots/*.png``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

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


class CorruptCheckpoint(ValueError):
    """A checkpoint whose bytes do not match its checksum, that does not load, or that holds non-finite tensors."""


def nonfinite_tensors(obj: Any, prefix: str = "") -> list[str]:
    """Names (``a.b.c``) of the floating-point tensors/arrays in a nested dict/list with NaN or inf values."""
    import numpy as np
    import torch

    if isinstance(obj, dict):
        return [n for k, v in obj.items() for n in nonfinite_tensors(v, f"{prefix}{k}.")]
    if isinstance(obj, (list, tuple)):
        return [n for i, v in enumerate(obj) for n in nonfinite_tensors(v, f"{prefix}{i}.")]
    if isinstance(obj, torch.Tensor) and obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
        return [prefix.rstrip(".")]
    if isinstance(obj, np.ndarray) and obj.dtype.kind == "f" and not np.isfinite(obj).all():
        return [prefix.rstrip(".")]
    return []


def file_sha256(path: str | os.PathLike) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def checksum_path(path: str | os.PathLike) -> Path:
    return Path(f"{path}.sha256")


def save_checked(path: str | os.PathLike, obj: Any) -> None:
    """``torch.save`` atomically with the file's SHA-256 beside it (``<path>.sha256``, written first), refusing
    state with non-finite tensors (ValueError): a checkpoint is sound when written."""
    import torch

    bad = nonfinite_tensors(obj)
    if bad:
        raise ValueError(f"refusing to checkpoint non-finite tensors: {bad[:5]}")
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
        with atomic_path(checksum_path(path)) as sum_tmp:
            sum_tmp.write_text(file_sha256(tmp) + "\n")


def load_checked(path: str | os.PathLike) -> Any:
    """Load a :func:`save_checked` file: the checksum must match (a file without one, from before checksums,
    loads with only the finite check) and every tensor must be finite; else :class:`CorruptCheckpoint`."""
    side = checksum_path(path)
    if side.exists():
        want, got = side.read_text().strip(), file_sha256(path)
        if want != got:
            raise CorruptCheckpoint(f"{path}: SHA-256 {got[:12]}... does not match the stored {want[:12]}...")
    try:
        state = load_torch(path)
    except Exception as exc:  # torch raises many types for damaged zip archives
        raise CorruptCheckpoint(f"{path} does not load: {type(exc).__name__}: {exc}") from None
    bad = nonfinite_tensors(state)
    if bad:
        raise CorruptCheckpoint(f"{path} holds non-finite tensors: {bad[:5]}")
    return state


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
    with atomic_path(path) as tmp:
        tmp.write_text(value + "\n")
    return value


def config_to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)


class MetricsWriter:
    """Appends flat metric dicts to ``metrics.jsonl`` (one JSON object per line)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", buffering=1)

    def write(self, metrics: dict) -> None:
        record = {"time": time.time(), **metrics}
        self._file.write(json.dumps(record, default=_json_default) + "\n")

    def close(self) -> None:
        self._file.close()


def read_metrics(path: str | os.PathLike) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            with contextlib.suppress(json.JSONDecodeError):
                rows.append(json.loads(line))
    return rows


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
