"""Windowed, normalised feature dataset for VAE training (paper App. C.1: windows of 256).

``WindowDataset(store, split, window, stride)`` cuts every clip into windows of ``window``
frames every ``stride`` frames. Clips shorter than a window yield one window padded by
repeating the last frame; ``mask`` marks the real frames (1) and the padding (0), so losses can
ignore padding. Items are ``(features [W, F] float32 normalised with the store's statistics,
mask [W] float32)``. ``make_loader`` wraps it in a shuffling torch DataLoader.
"""
from __future__ import annotations

import numpy as np
import torch

from lsp_core.mocap.store import ClipStore


class WindowDataset(torch.utils.data.Dataset):
    def __init__(self, store: ClipStore, split: str | None = "train", window: int = 256, stride: int | None = None,
                 ids: list[str] | None = None, normalise: bool = True) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.stride = stride or max(1, window // 2)
        self.ids = ids if ids is not None else store.ids(split=split)
        if not self.ids:
            raise ValueError(f"no clips in split {split!r} of store {store.path}")
        mean, std = store.feature_stats
        self.mean, self.std = mean.astype(np.float32), std.astype(np.float32)
        self._clips = []
        for clip_id in self.ids:
            f = store.features(clip_id).astype(np.float32)
            self._clips.append((f - self.mean) / self.std if normalise else f)
        self._items = []  # (clip index, start)
        for c, f in enumerate(self._clips):
            last_start = max(0, len(f) - window)
            starts = list(range(0, last_start + 1, self.stride))
            if starts[-1] != last_start:
                starts.append(last_start)
            self._items += [(c, s) for s in starts]

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int):
        c, start = self._items[i]
        f = self._clips[c][start:start + self.window]
        mask = np.ones(self.window, np.float32)
        if len(f) < self.window:
            mask[len(f):] = 0.0
            f = np.concatenate([f, np.repeat(f[-1:], self.window - len(f), axis=0)])
        return torch.from_numpy(f), torch.from_numpy(mask)

    def denormalise(self, features: torch.Tensor) -> torch.Tensor:
        """Normalised features [..., F] -> physical units (m/s, m, 6D)."""
        return features * torch.as_tensor(self.std, dtype=features.dtype) + torch.as_tensor(self.mean, dtype=features.dtype)


def make_loader(dataset: WindowDataset, batch_size: int = 128, seed: int = 0, shuffle: bool = True,
                drop_last: bool = False) -> torch.utils.data.DataLoader:
    """A shuffling loader (data reshuffled every epoch, as in App. C.1)."""
    generator = torch.Generator().manual_seed(seed)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, generator=generator,
                                       drop_last=drop_last and len(dataset) >= batch_size)
