"""``lsp data import``: raw mocap files -> clip store (see :mod:`lsp_core.mocap.store`).

Sources are files or folders (searched recursively): CMU ``*.amc`` (dm_control's parser),
CMU exponential-map ``*.txt`` (:mod:`lsp_core.mocap.expmap`) and DeepMimic ``*.json``
(:mod:`lsp_core.mocap.deepmimic`, non-CMU provenance). A clip that cannot be imported is
skipped with a message naming the file and the reason; the rest continues. Clips are written
one by one (atomically) and the index last, so an interrupted import leaves a valid store.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from lsp_core.mocap import tags
from lsp_core.mocap.amc import CONTROL_DT_S, ClipImportError, load_amc
from lsp_core.mocap.store import ClipStore, StoreError, split_of, write_clip, write_feature_stats, write_index

# Exp-map files that repeat a recording also in cmu_amc/ (mocap README, section 2).
EXPMAP_DUPLICATES = {
    "train/walking/walking_1": "02_01", "train/walking/walking_2": "05_01", "train/walking/walking_3": "06_01",
    "train/walking/walking_4": "07_01", "train/walking/walking_5": "07_02", "test/walking/walking_1": "35_01",
    "train/walking_extra/walking_13": "08_02", "train/walking_extra/walking_14": "08_03",
    "train/walking_extra/walking_15": "08_08", "train/walking_extra/walking_16": "08_09",
    "train/walking_extra/walking_17": "08_10", "train/walking_extra/walking_18": "10_04",
    "train/walking_extra/walking_24": "29_01", "train/walking_extra/walking_25": "32_01",
    "train/walking_extra/walking_26": "32_02",
    **{f"train/walking_extra/walking_{27 + i}": c for i, c in enumerate(
        ["16_15", "16_16", "16_21", "16_22", "16_31", "16_32", "16_47", "16_58"])},
    "train/walking_extra/walking_35": "38_01", "train/walking_extra/walking_36": "38_02",
    **{f"train/walking_extra/walking_{37 + i}": c for i, c in enumerate(
        ["39_03", "39_04", "39_06", "39_07", "39_08", "39_09"])},
    **{f"train/walking_extra/walking_{44 + i}": c for i, c in enumerate(["39_12", "39_13", "39_14", "43_01"])},
    "train/walking_extra/walking_51": "49_01", "train/walking_extra/walking_52": "55_04",
    **{f"test/walking_extra/walking_{7 + i}": c for i, c in enumerate(
        ["35_07", "35_08", "35_09", "35_10", "35_11", "35_12", "35_13", "35_14", "35_15", "35_16",
         "35_28", "35_29", "35_30", "35_31", "35_32", "35_33", "35_34"])},
    "test/running/running_1": "16_35", "train/running/running_2": "16_36",
    "test/jumping/jumping_1": "49_02", "train/jumping/jumping_2": "49_03",
}


@dataclasses.dataclass
class ImportReport:
    imported: list[str] = dataclasses.field(default_factory=list)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (file, reason)

    def to_dict(self) -> dict:
        return {"imported": len(self.imported), "skipped": [{"file": f, "reason": r} for f, r in self.skipped]}


@dataclasses.dataclass(frozen=True)
class RawClip:
    """One source file and how to read it."""

    path: Path
    kind: str  # "amc" | "expmap" | "deepmimic"

    def clip_id(self) -> str:
        if self.kind == "amc":
            return self.path.stem
        if self.kind == "expmap":
            return "expmap_" + "_".join(self.path.with_suffix("").parts[-3:])
        return "deepmimic_" + self.path.stem

    def entry(self) -> dict:
        """Index fields other than frames/seconds/split."""
        if self.kind == "amc":
            return {"source": "cmu_amc", "provenance": "cmu", "tag": tags.cmu_tag(self.path.stem), "duplicate_of": None}
        if self.kind == "expmap":
            key = "/".join(self.path.with_suffix("").parts[-3:])
            dup = EXPMAP_DUPLICATES.get(key)
            tag = tags.cmu_tag(dup) if dup else tags.name_tag(key)
            return {"source": "cmu_expmap", "provenance": "cmu", "tag": tag, "duplicate_of": dup}
        return {"source": "deepmimic", "provenance": "deepmimic", "tag": tags.name_tag(self.path.stem), "duplicate_of": None}


def _loader(kind: str) -> Callable[[Path], np.ndarray]:
    if kind == "amc":
        return load_amc
    if kind == "expmap":
        from lsp_core.mocap.expmap import load_expmap

        return load_expmap
    from lsp_core.mocap.deepmimic import load_deepmimic

    return load_deepmimic


def discover(sources: Iterable[str | Path]) -> tuple[list[RawClip], list[tuple[str, str]]]:
    """Find importable files under ``sources``; returns (clips, unusable (path, reason))."""
    found, problems = [], []
    for src in sources:
        src = Path(src)
        if not src.exists():
            problems.append((str(src), "does not exist"))
            continue
        files = sorted(src.rglob("*")) if src.is_dir() else [src]
        for f in files:
            kind = _kind_of(f)
            if kind:
                found.append(RawClip(f, kind))
            elif src == f:
                problems.append((str(f), "unknown clip format (expected .amc, exp-map .txt or DeepMimic JSON)"))
    return found, problems


def _kind_of(path: Path) -> str | None:
    if not path.is_file():
        return None
    suffix = path.suffix.lower()
    if suffix == ".amc":
        return "amc"
    if suffix in (".json", ".txt") and ("deepmimic" in str(path).lower() or path.stem.startswith("humanoid3d")):
        return "deepmimic"  # DeepMimic motion files are JSON, often named .txt
    if suffix == ".txt" and ("expmap" in str(path).lower() or _looks_like_expmap(path)):
        return "expmap"
    return None


def _looks_like_expmap(path: Path) -> bool:
    try:
        with open(path) as fh:
            return len(fh.readline().split(",")) == 117
    except (OSError, UnicodeDecodeError):
        return False


def import_clips(sources: Iterable[str | Path], out_dir: str | Path, log: Callable[[str], None] = print,
                 progress: bool = True) -> ImportReport:
    """Import every clip found under ``sources`` into the store at ``out_dir`` (merging).

    StoreError naming the sources when not one clip could be imported; nothing is written then."""
    sources = list(sources)
    out_dir = Path(out_dir)                 # clips/ appears with the first clip written (nothing on failure)
    entries: dict[str, dict] = {}
    if (out_dir / "index.json").exists():
        try:
            entries = {c["id"]: c for c in ClipStore(out_dir).clips}
        except StoreError as exc:
            raise StoreError(f"cannot merge into {out_dir}: {exc}") from exc
    raw, problems = discover(sources)
    report = ImportReport()
    for path, reason in problems:
        report.skipped.append((path, reason))
        log(f"skipped {path}: {reason}")
    iterator = raw
    if progress:
        from tqdm import tqdm

        iterator = tqdm(raw, desc="import", unit="clip")
    for clip in iterator:
        try:
            qpos = _loader(clip.kind)(clip.path)
            _check_qpos(clip.path, qpos)
        except ClipImportError as exc:
            report.skipped.append((str(clip.path), exc.reason))
            log(f"skipped {clip.path}: {exc.reason}")
            continue
        clip_id = clip.clip_id()
        write_clip(out_dir, clip_id, qpos)
        entries[clip_id] = {"id": clip_id, **clip.entry(), "file": str(clip.path.name), "frames": int(len(qpos)),
                            "seconds": round(len(qpos) * CONTROL_DT_S, 3), "split": split_of(clip_id)}
        report.imported.append(clip_id)
    if not report.imported:                 # also when merging: an empty or all-bad source is a mistake to report
        where = ", ".join(str(s) for s in sources) or "(no sources)"
        why = f"{len(report.skipped)} skipped, e.g. {report.skipped[0][0]}: {report.skipped[0][1]}" if report.skipped \
            else "no .amc, exp-map .txt or DeepMimic JSON files there"
        raise StoreError(f"no clips imported from {where} ({why}); {out_dir} left unchanged")
    write_index(out_dir, list(entries.values()), CONTROL_DT_S)
    write_feature_stats(out_dir)
    return report


def _check_qpos(path: Path, qpos: np.ndarray) -> None:
    if qpos.ndim != 2 or qpos.shape[1] != 63:
        raise ClipImportError(path, f"converted to shape {qpos.shape}, expected [T, 63]")
    if not np.isfinite(qpos).all():
        raise ClipImportError(path, "non-finite values after conversion")


def store_dir_for(path: str | Path, cache_dir: str | Path | None = None, log: Callable[[str], None] = print) -> Path:
    """The clip store for a data location (``--data`` / ``$LSP_DATA``): ``path`` itself when it is a store,
    else raw clips imported once into ``cache_dir`` (default ``runs/data/<name>``) and reused after."""
    path = Path(path).expanduser()
    if (path / "index.json").exists():
        return path
    cache = Path(cache_dir) if cache_dir else Path("runs") / "data" / path.name
    if not (cache / "index.json").exists():
        log(f"{path} holds raw clips: importing them into {cache} (once)")
        import_clips([path], cache, log=log)
    return cache
