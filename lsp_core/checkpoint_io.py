"""Checked checkpoint files: one commit point per save (docs/DESIGN.md "Trust", "Checkpoints").

A checked checkpoint is a single ``torch.save`` file whose SHA-256 is *inside* it: :func:`save_checked` adds
``DIGEST_KEY`` = :func:`state_digest` of the state (every key, and every tensor's dtype, shape and bytes) and
writes the whole file to a temp name that one ``os.replace`` commits. There is no second file to keep in step,
so there is no moment at which a sound checkpoint and its digest disagree: a kill before the rename leaves the
previous file, a kill after it leaves the new one, and a torn or damaged file fails its own digest or does not
load (:class:`CorruptCheckpoint`). The digest covers what the file means, not the zip container's bytes: a flip in
the container's padding leaves the state intact, and the state loads.

Files from before (a ``<file>.sha256`` beside them, written first) still load: their side file is checked when
the file holds no digest of its own; a save removes the side file after its commit, and a stale one beside a
file with a digest inside is ignored.

Temp files that a killed writer left (``.<name>.*.tmp``, :func:`lsp_core.runio.atomic_path`) are removed by
:func:`remove_temp_files`, which the directory's one writer calls at start.
"""
from __future__ import annotations

import hashlib
import io
import os
import shutil
from pathlib import Path
from typing import Any

DIGEST_KEY = "lsp_sha256"       # the SHA-256 of the rest of the state, inside the checkpoint


class CorruptCheckpoint(ValueError):
    """A checkpoint whose contents do not match its digest, that does not load, or that holds non-finite tensors."""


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


def _feed(digest, obj: Any) -> None:
    """Hash ``obj`` in a fixed order: maps in insertion order (pickle keeps it), tensors as dtype, shape, bytes."""
    import numpy as np
    import torch

    if isinstance(obj, dict):
        digest.update(b"{%d" % len(obj))
        for key, value in obj.items():
            _feed(digest, key)
            _feed(digest, value)
    elif isinstance(obj, (list, tuple)):
        digest.update(b"[%d" % len(obj))
        for value in obj:
            _feed(digest, value)
    elif isinstance(obj, torch.Tensor):
        # a fresh dense copy: contiguous() keeps stride 0 on expanded size-1 dims, which a byte view refuses
        flat = obj.detach().to("cpu").reshape(-1).clone(memory_format=torch.contiguous_format)
        digest.update(f"T{flat.dtype}{tuple(obj.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy())
    elif isinstance(obj, np.ndarray):
        flat = np.ascontiguousarray(obj)
        digest.update(f"A{flat.dtype.str}{flat.shape}".encode())
        digest.update(flat.reshape(-1).view(np.uint8))
    else:                                  # ints, floats (repr round-trips), strings, bools, None
        digest.update(f"{type(obj).__name__}:{obj!r};".encode())


def state_digest(state: Any) -> str:
    """SHA-256 (hex) of a checkpoint state: every key and value, tensors by dtype, shape and raw bytes."""
    digest = hashlib.sha256()
    _feed(digest, state)
    return digest.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def checksum_path(path: str | os.PathLike) -> Path:
    """The side file of the older format (``<path>.sha256``)."""
    return Path(f"{path}.sha256")


def save_checked(path: str | os.PathLike, state: dict) -> None:
    """``torch.save`` ``state`` plus its digest (:data:`DIGEST_KEY`) to ``path``: written to a temp file, flushed to
    disk, then one ``os.replace`` (the commit point). Refuses state with non-finite tensors (ValueError); an
    ``OSError`` (full disk, I/O error) leaves the previous file and no temp file behind."""
    import torch

    from lsp_core.runio import atomic_path

    if not isinstance(state, dict) or DIGEST_KEY in state:
        raise ValueError(f"a checked checkpoint is a dict without a {DIGEST_KEY!r} key")
    bad = nonfinite_tensors(state)
    if bad:
        raise ValueError(f"refusing to checkpoint non-finite tensors: {bad[:5]}")
    buffer = io.BytesIO()                  # serialised in memory: a failed write is a plain OSError (errno), not
    torch.save({**state, DIGEST_KEY: state_digest(state)}, buffer)     # torch's RuntimeError from its zip writer
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(buffer.getbuffer())
            f.flush()
            os.fsync(f.fileno())           # the bytes are on disk before the rename makes them the checkpoint
    checksum_path(path).unlink(missing_ok=True)      # an older format's side file: no longer part of this one


def load_checked(path: str | os.PathLike) -> dict:
    """Load a :func:`save_checked` file (digest removed); :class:`CorruptCheckpoint` when it does not load, its digest
    (inside, or the older side file's) does not match, or a tensor is not finite. A file without either digest
    (from before checksums) loads with only the finite check."""
    from lsp_core.runio import load_torch

    try:
        state = load_torch(path)
    except Exception as exc:  # torch raises many types for damaged zip archives
        raise CorruptCheckpoint(f"{path} does not load: {type(exc).__name__}: {exc}") from None
    if isinstance(state, dict) and DIGEST_KEY in state:
        want = state.pop(DIGEST_KEY)
        got = state_digest(state)
        if want != got:
            raise CorruptCheckpoint(f"{path}: SHA-256 {got[:12]}... of its contents does not match the "
                                    f"{str(want)[:12]}... inside it")
    elif checksum_path(path).exists():
        want, got = checksum_path(path).read_text().strip(), file_sha256(path)
        if want != got:
            raise CorruptCheckpoint(f"{path}: SHA-256 {got[:12]}... does not match the stored {want[:12]}...")
    bad = nonfinite_tensors(state)
    if bad:
        raise CorruptCheckpoint(f"{path} holds non-finite tensors: {bad[:5]}")
    return state


def remove_temp_files(folder: str | os.PathLike) -> list[Path]:
    """Delete the temp files (``.<name>.*.tmp``) that writers killed mid-write left in ``folder``; returns them.
    Only the folder's one writer calls it, at its start (a live writer's temp file would go too)."""
    folder = Path(folder)
    removed = [p for p in folder.glob(".*.tmp") if p.is_file()] if folder.is_dir() else []
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


def free_bytes(folder: str | os.PathLike) -> int | None:
    """Free bytes on the file system of ``folder`` (its nearest existing parent), or None when it cannot be read."""
    path = Path(folder)
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None
