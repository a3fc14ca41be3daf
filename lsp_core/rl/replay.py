"""A uniform replay buffer of named numpy fields (SAC, App. C.4: 5M transitions).

Fields are declared once with their per-item shape; ``add(**batch)`` appends [B, ...] arrays in a ring,
``sample(batch_size, rng)`` draws uniformly with replacement and returns float32 torch tensors.
"""
from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer: ``fields`` maps a name to an item shape, e.g. {"obs": (38,), "reward": ()}."""

    def __init__(self, capacity: int, fields: dict[str, tuple[int, ...]]) -> None:
        if capacity < 1:
            raise ValueError(f"ReplayBuffer capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.fields = {k: tuple(v) for k, v in fields.items()}
        self.data = {k: np.zeros((self.capacity, *shape), np.float32) for k, shape in self.fields.items()}
        self.size = 0
        self.cursor = 0
        self.num_added = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **batch) -> None:
        """Append B items; every declared field must be given with shape [B, *item_shape]."""
        missing = sorted(set(self.fields) - set(batch))
        extra = sorted(set(batch) - set(self.fields))
        if missing or extra:
            raise ValueError(f"replay add: missing fields {missing}, unknown fields {extra}")
        sizes = {k: np.shape(v)[0] if np.ndim(v) else None for k, v in batch.items()}
        count = next(iter(sizes.values()))
        for key, value in batch.items():
            value = np.asarray(value, np.float32)
            if value.shape != (count, *self.fields[key]):
                raise ValueError(f"replay field {key!r} has shape {value.shape}, expected {(count, *self.fields[key])}")
        index = (self.cursor + np.arange(count)) % self.capacity
        for key, value in batch.items():
            self.data[key][index] = value
        self.cursor = int((self.cursor + count) % self.capacity)
        self.size = int(min(self.capacity, self.size + count))
        self.num_added += int(count)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        index = rng.integers(0, self.size, size=batch_size)
        return {k: torch.from_numpy(v[index]) for k, v in self.data.items()}
