"""The clip store: one file per clip plus an index (paper App. A demonstration corpus).

Layout of a store directory::

    index.json          {"version", "dt_s", "clips": [{id, source, provenance, tag, frames, seconds,
                         split, duplicate_of}]}
    clips/<id>.npz      qpos float64 [T, 63] (33.3 Hz) and features float32 [T, F]
    feature_stats.npz   mean, std float32 [F] over the default training clips

Latents are not in the store: they belong to the VAE that encoded them, so ``lsp encode --run-dir VAE_RUN`` writes
``<VAE_RUN>/latents/<id>.npz`` (mu, std float32 [T, 32]) and ``<VAE_RUN>/latents/meta.json`` (absolute VAE run and
store paths, the VAE checkpoint's sha1, the encoder half width k). Two VAEs' latents of one store coexist; a
reader picks them with :meth:`ClipStore.with_latents` and :func:`check_latents_meta` refuses latents of another store
or of a VAE checkpoint that changed since encoding.

Every file is written to a temp file and renamed, so an interrupted import never leaves a
half-written clip or index. The train/valid split is a deterministic function of the clip id
(about 15% held out). By default ``ids()`` returns CMU clips only: DeepMimic clips
(``provenance="deepmimic"``) and exp-map files that repeat an AMC recording
(``duplicate_of``) are importable but left out unless asked for.
"""
from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

from lsp_core.body import features as feats
from lsp_core.runio import atomic_path, read_json, write_json

STORE_VERSION = 1
VALID_PERCENT = 15


class MissingLatentsError(FileNotFoundError):
    """The store has no encoded latents for a clip (run ``lsp encode``)."""


class StoreError(ValueError):
    """A store directory that is missing or malformed."""


class LatentsMismatch(ValueError):
    """Latents that were encoded from another store, or by another VAE checkpoint, than the one asked for."""


def file_sha1(path: str | Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def latents_dir_of(vae_run: str | Path) -> Path:
    """Where ``lsp encode --run-dir VAE_RUN`` writes the latents of that VAE: ``<VAE_RUN>/latents`` (absolute)."""
    return Path(vae_run).resolve() / "latents"


def read_latents_meta(latents_dir: str | Path) -> dict:
    """``meta.json`` of a latents directory; MissingLatentsError naming ``lsp encode`` when absent."""
    path = Path(latents_dir) / "meta.json"
    if not path.exists():
        run = Path(latents_dir).parent
        raise MissingLatentsError(f"no encoded latents in {latents_dir} (no meta.json); make them with "
                                  f"`lsp encode --run-dir {run} --data STORE`")
    return read_json(path)


def check_latents_meta(meta: dict, store_path: str | Path, vae_run: str | Path | None = None,
                       latents_dir: str | Path = "") -> dict:
    """Refuse latents encoded from another store than ``store_path`` or (given ``vae_run``) by another VAE run or a
    changed ``vae.pt`` (sha1 recorded at encoding time); every message names both sides. Returns ``meta``."""
    where = f"the latents in {latents_dir}" if latents_dir else "the latents"
    encoded_store = meta.get("store")
    if encoded_store and Path(encoded_store).resolve() != Path(store_path).resolve():
        run = Path(vae_run).resolve() if vae_run is not None else (Path(latents_dir).resolve().parent if latents_dir
                                                                    else meta.get("vae_run", "VAE_RUN"))
        raise LatentsMismatch(f"{where} were encoded from the clip store {encoded_store}, not {Path(store_path).resolve()}; "
                              f"run `lsp encode --run-dir {run} --data {Path(store_path).resolve()}` (or pass --data "
                              f"{encoded_store})")
    if vae_run is not None:
        vae_run = Path(vae_run).resolve()
        encoded_by = meta.get("vae_run")
        if encoded_by and Path(encoded_by).resolve() != vae_run:
            raise LatentsMismatch(f"{where} were encoded by the VAE of {encoded_by}, not by {vae_run}; "
                                  f"run `lsp encode --run-dir {vae_run} --data {store_path}` first")
        ckpt = vae_run / "vae.pt"
        if meta.get("vae_sha1") and ckpt.exists() and file_sha1(ckpt) != meta["vae_sha1"]:
            raise LatentsMismatch(f"{where} were encoded by an earlier vae.pt of {vae_run} (sha1 {meta['vae_sha1'][:12]}, "
                                  f"now {file_sha1(ckpt)[:12]}); re-run `lsp encode --run-dir {vae_run} --data {store_path}`")
    return meta


def split_of(clip_id: str, valid_percent: int = VALID_PERCENT) -> str:
    """Deterministic split by clip id: sha1(id) mod 100 < valid_percent -> "valid"."""
    bucket = int(hashlib.sha1(clip_id.encode()).hexdigest(), 16) % 100
    return "valid" if bucket < valid_percent else "train"


class ClipStore:
    """Read access to a clip store directory (see module docstring for the layout)."""

    def __init__(self, path: str | Path, latents_dir: str | Path | None = None) -> None:
        self.path = Path(path).resolve()
        self._latents_dir = None if latents_dir is None else Path(latents_dir).resolve()
        index_path = self.path / "index.json"
        if not index_path.exists():
            raise StoreError(f"{self.path} is not a clip store (no index.json); "
                             "create one with `lsp data import SRC --out DIR`")
        try:
            index = read_json(index_path)
        except (ValueError, OSError) as exc:            # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise StoreError(f"{index_path}: not a readable index ({type(exc).__name__}: {exc}); "
                             "re-import the store with `lsp data import`") from None
        if not isinstance(index, dict) or index.get("version") != STORE_VERSION:
            version = index.get("version") if isinstance(index, dict) else None
            raise StoreError(f"{index_path}: store version {version!r}, expected {STORE_VERSION}")
        try:
            self.dt_s = float(index["dt_s"])
            self.clips: list[dict] = list(index["clips"])
            self._by_id = {c["id"]: c for c in self.clips}
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{index_path}: malformed index ({type(exc).__name__}: {exc})") from None
        self._stats = None

    def __len__(self) -> int:
        return len(self.clips)

    @property
    def latents_dir(self) -> Path | None:
        """The chosen VAE run's latents directory (None until :meth:`with_latents`)."""
        return self._latents_dir

    def with_latents(self, vae_run: str | Path) -> "ClipStore":
        """This store reading (and :meth:`write_latents` writing) the latents of the VAE run ``vae_run``."""
        view = ClipStore.__new__(ClipStore)
        view.__dict__.update(self.__dict__)
        view._latents_dir = latents_dir_of(vae_run)
        return view

    def latents_meta(self, vae_run: str | Path | None = None) -> dict:
        """The chosen latents' meta.json, checked against this store (and ``vae_run``, see :func:`check_latents_meta`)."""
        return check_latents_meta(read_latents_meta(self._need_latents_dir()), self.path, vae_run, self._latents_dir)

    def _need_latents_dir(self) -> Path:
        if self._latents_dir is None:
            raise MissingLatentsError(f"clip store {self.path}: no VAE run chosen for latents; latents live in "
                                      f"<VAE_RUN>/latents (`lsp encode --run-dir VAE_RUN --data {self.path}`), pick them with "
                                      f"store.with_latents(VAE_RUN)")
        return self._latents_dir

    def ids(self, split: str | None = None, include_non_cmu: bool = False, include_duplicates: bool = False) -> list[str]:
        """Clip ids, optionally of one split ("train" / "valid"), CMU-only by default."""
        out = []
        for c in self.clips:
            if split is not None and c["split"] != split:
                continue
            if not include_non_cmu and c["provenance"] != "cmu":
                continue
            if not include_duplicates and c.get("duplicate_of"):
                continue
            out.append(c["id"])
        return out

    def info(self, clip_id: str) -> dict:
        try:
            return self._by_id[clip_id]
        except KeyError:
            raise KeyError(f"clip {clip_id!r} is not in the store {self.path}") from None

    def clip_path(self, clip_id: str) -> Path:
        self.info(clip_id)
        return self.path / "clips" / f"{clip_id}.npz"

    def _array(self, clip_id: str, key: str) -> np.ndarray:
        """One array of a clip file; StoreError naming the file when it is missing, truncated or damaged."""
        path = self.clip_path(clip_id)
        try:
            with np.load(path) as f:
                return f[key]
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            raise StoreError(f"{path}: unreadable clip file ({type(exc).__name__}: {exc}); re-import it with "
                             "`lsp data import`") from None

    def qpos(self, clip_id: str) -> np.ndarray:
        """qpos [T, 63] float64 at 33.3 Hz."""
        return self._array(clip_id, "qpos")

    def features(self, clip_id: str) -> np.ndarray:
        """Un-normalised features [T, F] float32 (``lsp_core.body.features`` layout)."""
        return self._array(clip_id, "features")

    def verify(self, ids: list[str] | None = None) -> None:
        """Read every clip file of ``ids`` (default: all) so that a damaged one fails before a run starts."""
        for clip_id in self.ids() if ids is None else ids:
            self.qpos(clip_id)
            self.features(clip_id)

    @property
    def feature_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) float32 [F] over the default training clips."""
        if self._stats is None:
            with np.load(self.path / "feature_stats.npz") as f:
                self._stats = (f["mean"], f["std"])
        return self._stats

    def has_latents(self, clip_id: str | None = None) -> bool:
        if self._latents_dir is None:
            return False
        ids = [clip_id] if clip_id else self.ids()
        return all((self._latents_dir / f"{i}.npz").exists() for i in ids)

    def latents(self, clip_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(mu, std) float32 [T, 32] of a clip, as written by ``lsp encode`` (in the chosen VAE run)."""
        path = self._need_latents_dir() / f"{clip_id}.npz"
        if not path.exists():
            raise MissingLatentsError(
                f"{self._latents_dir} has no latents for clip {clip_id!r} of the store {self.path}; "
                f"make them with `lsp encode --run-dir {self._latents_dir.parent} --data {self.path}`")
        with np.load(path) as f:
            return f["mu"], f["std"]

    def write_latents(self, clip_id: str, mu: np.ndarray, std: np.ndarray) -> None:
        self.info(clip_id)
        with atomic_path(self._need_latents_dir() / f"{clip_id}.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, mu=np.asarray(mu, np.float32), std=np.asarray(std, np.float32))

    def stats(self) -> dict:
        """Summary for ``lsp data stats`` (default training set: CMU, no duplicates)."""
        ids = self.ids()
        rows = [self.info(i) for i in ids]
        by_tag: dict[str, int] = {}
        for r in rows:
            by_tag[r["tag"]] = by_tag.get(r["tag"], 0) + 1
        return {
            "clips": len(rows),
            "minutes": round(sum(r["seconds"] for r in rows) / 60.0, 3),
            "train_clips": sum(r["split"] == "train" for r in rows),
            "valid_clips": sum(r["split"] == "valid" for r in rows),
            "by_tag": by_tag,
            "all_clips": len(self.clips),
            "non_default_clips": len(self.clips) - len(rows),
        }


def write_clip(store_dir: Path, clip_id: str, qpos: np.ndarray) -> np.ndarray:
    """Write one clip file atomically; returns its features."""
    features = feats.qpos_to_features(qpos).astype(np.float32)
    with atomic_path(Path(store_dir) / "clips" / f"{clip_id}.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, qpos=qpos.astype(np.float64), features=features)
    return features


def write_index(store_dir: Path, clips: list[dict], dt_s: float) -> None:
    clips = sorted(clips, key=lambda c: c["id"])
    write_json(Path(store_dir) / "index.json", {"version": STORE_VERSION, "dt_s": dt_s, "clips": clips})


def write_feature_stats(store_dir: Path, min_std: float = 1e-2) -> None:
    """Mean/std of the features over the default training clips (std floored at ``min_std``)."""
    store = ClipStore(store_dir)
    ids = store.ids(split="train") or store.ids()
    if not ids:
        ids = [c["id"] for c in store.clips]
    data = np.concatenate([store.features(i).astype(np.float64) for i in ids])
    mean, std = data.mean(0), np.maximum(data.std(0), min_std)
    with atomic_path(Path(store_dir) / "feature_stats.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, mean=mean.astype(np.float32), std=std.astype(np.float32))
