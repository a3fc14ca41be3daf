"""The non-parametric "dataset prior" baseline (App. "LSTM and non-parametric prior").

"Selecting random sequences from the demonstration data rather than sampling from a sequence model":
``sample`` replays random snippets of the encoded demonstrations (latents z = tanh(mu) of each clip).
With ``temperature=0`` (deterministic mode) it continues from the demonstration frame nearest to the
last context latent instead, so options-style callers get a repeatable answer. The appendix notes
that this prior "cannot be utilized for z-prior Options and z-prior Regularize": it has no density,
so ``log_prob`` raises :class:`~lsp_core.models.prior.PriorCapabilityError`.
"""
from __future__ import annotations

import numpy as np
import torch

from lsp_core.models.prior import LatentPrior, PriorCapabilityError, check_latents


class DatasetPrior(LatentPrior):
    """Replays encoded demonstration snippets; ``clips`` is a list of latent arrays [T_i, D] in (-1, 1)."""

    def __init__(self, clips: list[np.ndarray | torch.Tensor]) -> None:
        if not clips:
            raise ValueError("DatasetPrior needs at least one encoded clip")
        tensors = [torch.as_tensor(np.asarray(c), dtype=torch.float32) for c in clips]
        dims = {t.shape[-1] for t in tensors}
        if len(dims) != 1 or any(t.dim() != 2 or t.shape[0] < 1 for t in tensors):
            raise ValueError(f"DatasetPrior clips must be [T, D] with one D, got shapes {[tuple(t.shape) for t in tensors]}")
        self.latent_dim = dims.pop()
        self._flat = torch.cat(tensors)  # all frames, clip after clip
        lengths = torch.tensor([t.shape[0] for t in tensors])
        self._clip_end = torch.cumsum(lengths, 0)  # exclusive end index of each clip in _flat
        self._clip_of = torch.repeat_interleave(torch.arange(len(tensors)), lengths)

    @classmethod
    def from_store(cls, store, split: str = "train") -> "DatasetPrior":
        """Build from a clip store's encoded latents (``lsp encode`` output), z = tanh(mu)."""
        return cls([np.tanh(store.latents(clip_id)[0]) for clip_id in store.ids(split=split)])

    def _snippet(self, frame: int, horizon: int) -> torch.Tensor:
        """horizon latents from frame onward, continuing to the next clip (cyclically) at a clip end."""
        index = (frame + torch.arange(horizon)) % self._flat.shape[0]
        return self._flat[index]

    def _random_starts(self, batch: int, horizon: int, generator: torch.Generator | None) -> list[int]:
        """Uniform frames from which a whole snippet of ``horizon`` frames stays inside one clip (any frame,
        continuing into the next clip, when no clip is that long)."""
        remaining = self._clip_end[self._clip_of] - torch.arange(self._flat.shape[0])
        candidates = torch.nonzero(remaining >= horizon).flatten()
        if len(candidates) == 0:
            candidates = torch.arange(self._flat.shape[0])
        picks = torch.randint(0, len(candidates), (batch,), generator=generator)
        return candidates[picks].tolist()

    def sample(self, context: torch.Tensor, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Random demonstration snippets [B,horizon,D] (context ignored, as the paper's baseline);
        temperature 0: continue from the frame nearest the last context latent."""
        check_latents("context", context, self.latent_dim)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        batch = context.shape[0]
        if temperature == 0 and context.shape[1] > 0:
            dist = torch.cdist(context[:, -1].float(), self._flat)  # [B, N]
            nearest = dist.argmin(-1)
            starts = [int(i) + 1 if int(i) + 1 < int(self._clip_end[self._clip_of[i]]) else int(i) for i in nearest]
        else:
            starts = self._random_starts(batch, horizon, generator)
        out = torch.stack([self._snippet(s, horizon) for s in starts])
        return out.to(dtype=context.dtype, device=context.device)

    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        raise PriorCapabilityError("the dataset prior replays demonstrations and has no density; "
                                   "use a Transformer or LSTM prior for log_prob (Regularize, scoring)")
