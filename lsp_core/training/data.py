"""Windowed mini-batches over clip-store sequences (paper App. C.1: windows of 256, App. C.2: 64).

Windows are drawn with a fixed ``torch.Generator``: a clip with probability proportional to its
length, then a uniform start. Clips shorter than the window are padded by repeating their last
frame, and a mask marks the real frames (losses are averaged over masked frames only; causal and
cumulative computations never see the padding before a real frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class WindowBatch:
    """One mini-batch: ``data`` [B, W, ...] per named array, ``mask`` [B, W], and where it came from."""

    data: dict[str, torch.Tensor]
    mask: torch.Tensor
    clip_ids: list[str]
    starts: list[int]

    def describe(self) -> str:
        """Names the batch (for error messages): clip ids and start frames."""
        return ", ".join(f"{c}@{s}" for c, s in zip(self.clip_ids, self.starts))


class WindowSampler:
    """Random windows of ``window`` frames over clips given as {clip_id: {name: array [T, ...]}}."""

    def __init__(self, clips: dict[str, dict[str, np.ndarray]], window: int, batch_size: int, seed: int = 0) -> None:
        if not clips:
            raise ValueError("no clips to sample windows from (empty split?)")
        if window < 1 or batch_size < 1:
            raise ValueError(f"window ({window}) and batch_size ({batch_size}) must be >= 1")
        self.ids = sorted(clips)
        self.arrays = {cid: {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in clips[cid].items()}
                       for cid in self.ids}
        self.lengths = torch.tensor([len(next(iter(self.arrays[c].values()))) for c in self.ids], dtype=torch.float64)
        self.window, self.batch_size = window, batch_size
        self.generator = torch.Generator().manual_seed(seed)

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])

    def window_at(self, clip_id: str, start: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One window (padded by repeating the last frame) and its mask."""
        arrays = self.arrays[clip_id]
        length = len(next(iter(arrays.values())))
        stop = min(start + self.window, length)
        mask = torch.zeros(self.window, dtype=torch.bool)
        mask[: stop - start] = True
        out = {}
        for name, arr in arrays.items():
            piece = arr[start:stop]
            if len(piece) < self.window:
                piece = torch.cat([piece, piece[-1:].expand(self.window - len(piece), *piece.shape[1:])])
            out[name] = piece
        return out, mask

    def sample(self) -> WindowBatch:
        picks = torch.multinomial(self.lengths, self.batch_size, replacement=True, generator=self.generator)
        ids, starts, parts, masks = [], [], [], []
        for p in picks.tolist():
            length = int(self.lengths[p])
            start = int(torch.randint(0, max(1, length - self.window + 1), (1,), generator=self.generator))
            window, mask = self.window_at(self.ids[p], start)
            ids.append(self.ids[p])
            starts.append(start)
            parts.append(window)
            masks.append(mask)
        data = {name: torch.stack([w[name] for w in parts]) for name in parts[0]}
        return WindowBatch(data, torch.stack(masks), ids, starts)

    def fixed_windows(self) -> list[WindowBatch]:
        """Deterministic non-overlapping windows covering every clip (for held-out evaluation)."""
        batches, current = [], []
        for cid in self.ids:
            for start in range(0, max(1, int(self.lengths[self.ids.index(cid)]) - self.window // 4), self.window):
                current.append((cid, start))
        for i in range(0, len(current), self.batch_size):
            chunk = current[i:i + self.batch_size]
            parts = [self.window_at(c, s) for c, s in chunk]
            data = {name: torch.stack([w[name] for w, _ in parts]) for name in parts[0][0]}
            batches.append(WindowBatch(data, torch.stack([m for _, m in parts]), [c for c, _ in chunk], [s for _, s in chunk]))
        return batches


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of values [B, W] over the True entries of mask [B, W]."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def linear_warmup(step: int, warmup_steps: int) -> float:
    """Learning-rate factor with a linear warm-up over ``warmup_steps`` updates (App. C.1)."""
    return min(1.0, (step + 1) / max(1, warmup_steps))


class TrainingDiverged(RuntimeError):
    """A non-finite loss; the message names the step and the batch, the last good checkpoint is kept."""


def warmup_adam_update(optimizer, loss, step: int, base_lr: float, warmup_steps: int, what: str, batch,
                       check_finite: bool = True) -> None:
    """One optimiser update at the warmed-up learning rate (App. C.1 / C.2: Adam, linear warm-up
    over 100 updates); a non-finite ``loss`` raises TrainingDiverged naming ``what``, the step and the batch
    (checked when ``check_finite``: reading the loss is a host synchronisation on a GPU)."""
    for group in optimizer.param_groups:
        group["lr"] = base_lr * linear_warmup(step, warmup_steps)
    if check_finite and not torch.isfinite(loss):
        raise TrainingDiverged(f"{what} loss is {loss.item()} at step {step} on batch [{batch.describe()}]")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def batch_to(batch: WindowBatch, device) -> WindowBatch:
    """The batch's tensors on ``device`` (pinned, non-blocking copies to a GPU; lsp_core.hardware.to_device)."""
    from lsp_core.hardware import to_device

    return WindowBatch(to_device(batch.data, device), to_device(batch.mask, device), batch.clip_ids, batch.starts)


class WarmupAdamLearner:
    """Shared state of the VAE and prior learners: Adam with linear warm-up (App. C.1, C.2), an update
    counter and the sampling generator; subclasses add ``step(batch)`` and the model checkpoint fields.

    ``device`` holds the model and batches; ``precision`` "bf16" runs the model's forward pass under bf16
    autocast (:meth:`autocast`; losses in fp32). On a GPU the non-finite-loss check reads the loss every
    ``sync_every`` updates only (and :meth:`check_finite_weights` runs before each checkpoint)."""

    def __init__(self, model: torch.nn.Module, lr: float, warmup_steps: int, seed: int, device: str = "cpu",
                 precision: str = "fp32", sync_every: int = 1) -> None:
        from lsp_core.hardware import check_device, check_precision

        self.device, self.precision = check_device(device), check_precision("precision", precision)
        self.model, self.lr, self.warmup_steps = model.to(self.device), lr, warmup_steps
        self.optimizer = torch.optim.Adam(model.parameters(), lr=lr)
        self.num_steps = 0
        self.sync_every = 1 if self.device.type == "cpu" else max(1, sync_every)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def autocast(self):
        from lsp_core.hardware import autocast

        return autocast(self.device, self.precision)

    def update(self, loss: torch.Tensor, what: str, batch) -> None:
        warmup_adam_update(self.optimizer, loss, self.num_steps, self.lr, self.warmup_steps, what, batch,
                           check_finite=self.num_steps % self.sync_every == 0)
        self.num_steps += 1

    def check_finite_weights(self) -> None:
        """Raise TrainingDiverged if any parameter is non-finite (one host synchronisation)."""
        finite = torch.stack([torch.isfinite(p).all() for p in self.model.parameters()]).all()
        if not bool(finite):
            raise TrainingDiverged(f"non-finite weights after step {self.num_steps} (a loss between the checks "
                                   f"every {self.sync_every} updates was not finite); the last checkpoint is kept")

    def training_state(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "num_steps": self.num_steps, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_steps = int(state["num_steps"])
        self.generator.set_state(state["generator"])
