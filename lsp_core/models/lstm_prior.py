"""LSTM latent space prior, the paper's recurrent baseline (App. "LSTM and non-parametric prior").

"LSTMs (in a comparable configuration to our Transformer model)": the same 256-d input embedding,
learned start token and tanh-squashed 8-component GMM head as :class:`~lsp_core.models.prior.TransformerPrior`,
with a stacked LSTM in place of the attention blocks. Its state is carried while sampling, so there is
no window limit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn

from lsp_core.models import gmm
from lsp_core.models.prior import SequencePrior


@dataclass(frozen=True)
class LSTMPriorConfig:
    """Recurrent prior sized like the Transformer (App. baselines: "comparable configuration")."""

    latent_dim: int = 32  # App. C.1
    embed_dim: int = 256  # as the Transformer's embeddings (App. C.2)
    hidden_dim: int = 256  # LSTM width, as the Transformer's embedding width
    num_layers: int = 2  # 2 LSTM layers ~ the Transformer's 4 blocks in parameters (~1.1M vs ~1.6M)
    num_components: int = 8  # App. C.2 head
    head: gmm.GMMHeadConfig = field(init=False)

    def __post_init__(self) -> None:
        for name in ("latent_dim", "embed_dim", "hidden_dim", "num_layers", "num_components"):
            if getattr(self, name) < 1:
                raise ValueError(f"LSTMPriorConfig.{name} must be >= 1, got {getattr(self, name)}")
        object.__setattr__(self, "head", gmm.GMMHeadConfig(self.num_components, self.latent_dim))


class LSTMPrior(SequencePrior):
    """pi_0(z_t | z_<t) with a stacked LSTM and a tanh-squashed GMM head."""

    def __init__(self, cfg: LSTMPriorConfig = LSTMPriorConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.head_cfg = cfg.head
        self.embed = nn.Linear(cfg.latent_dim, cfg.embed_dim)
        self.start_token = nn.Parameter(torch.zeros(cfg.embed_dim))
        self.lstm = nn.LSTM(cfg.embed_dim, cfg.hidden_dim, num_layers=cfg.num_layers, batch_first=True)
        self.out = nn.Linear(cfg.hidden_dim, cfg.head.raw_size)

    def _inputs(self, z: torch.Tensor) -> torch.Tensor:
        """[start, z_1..z_{T-1}] embedded: z [B,T,D] -> [B,T,E]."""
        start = self.start_token.expand(z.shape[0], 1, -1)
        return torch.cat([start, self.embed(z[:, :-1])], dim=1)

    def next_step_mixture(self, z: torch.Tensor) -> gmm.Mixture:
        h, _ = self.lstm(self._inputs(z))
        return gmm.split_raw(self.out(h), self.head_cfg)

    def _start(self, context: torch.Tensor):
        start = self.start_token.expand(context.shape[0], 1, -1)
        h, state = self.lstm(torch.cat([start, self.embed(context)], dim=1))
        return gmm.split_raw(self.out(h[:, -1]), self.head_cfg), state

    def _advance(self, z_new: torch.Tensor, state):
        h, state = self.lstm(self.embed(z_new[:, None]), state)
        return gmm.split_raw(self.out(h[:, -1]), self.head_cfg), state
