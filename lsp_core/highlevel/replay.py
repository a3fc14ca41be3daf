"""A uniform replay buffer of named numpy fields (SAC, App. C.4: 5M transitions).

Fields are declared once with their per-item shape; ``add(**batch)`` appends [B, ...] arrays in a ring,
``sample(batch_size, rng)`` draws uniformly with replacement and returns float32 torch tensors.
``state_dict()`` / ``load_state_dict()`` save and restore the filled part, the cursor and the count of
items ever added (the sample count that annealing schedules and warm-up read), as torch tensors so a
checkpoint loads with ``torch.load(weights_only=True)``. At the paper's 5M capacity a full replay of the
kinematic stand-in's 294-float GoToTargets observation (task, velocity, the decoder's 9 x 32 latent window;
docs/envs.md) is about 5M x (2 x 294 + 32 + 4) x 4 B ~ 12.5 GB, so services make saving it optional.
"""
from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer: ``fields`` maps a name to an item shape, e.g. {"obs": (38,), "rewards": ()}."""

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

    def state_dict(self) -> dict:
        """The filled items (in ring order), the cursor, the size and ``num_added``, as torch tensors."""
        return {"capacity": self.capacity, "fields": {k: list(v) for k, v in self.fields.items()},
                "size": self.size, "cursor": self.cursor, "num_added": self.num_added,
                "data": {k: torch.from_numpy(v[:self.size].copy()) for k, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict``. Field names and item shapes must match this buffer's and the saved
        items must fit its capacity; a ValueError names what does not. A full ring saved at another
        capacity is unrolled oldest-first."""
        missing_keys = [k for k in ("capacity", "size", "cursor", "num_added", "data") if k not in state]
        if missing_keys:
            raise ValueError(f"replay state is missing {missing_keys}")
        saved_capacity, size = int(state["capacity"]), int(state["size"])
        cursor, num_added, data = int(state["cursor"]), int(state["num_added"]), state["data"]
        missing, extra = sorted(set(self.fields) - set(data)), sorted(set(data) - set(self.fields))
        if missing or extra:
            raise ValueError(f"replay state: missing fields {missing}, unknown fields {extra}")
        if not 0 <= size <= min(saved_capacity, self.capacity):
            raise ValueError(f"replay state size {size} does not fit capacity {self.capacity} "
                             f"(saved capacity {saved_capacity})")
        if not 0 <= cursor < saved_capacity or num_added < size or (size < saved_capacity and cursor != size):
            raise ValueError(f"replay state cursor {cursor} / num_added {num_added} inconsistent with size {size}")
        arrays = {}
        for key, shape in self.fields.items():
            value = data[key].numpy() if isinstance(data[key], torch.Tensor) else np.asarray(data[key])
            if value.shape != (size, *shape):
                raise ValueError(f"replay state field {key!r} has shape {value.shape}, expected {(size, *shape)}")
            arrays[key] = value.astype(np.float32)
        if saved_capacity != self.capacity and size > 0:
            order = (cursor + np.arange(size)) % size  # oldest first
            arrays = {k: v[order] for k, v in arrays.items()}
            cursor = size % self.capacity
        for key, value in arrays.items():
            self.data[key][:] = 0.0
            self.data[key][:size] = value
        self.size, self.cursor, self.num_added = size, cursor, num_added
