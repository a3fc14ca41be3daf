"""D2RL networks (Sinha et al. 2020) as the paper uses them (App. C.3 "Low-Level Policy").

"Policy and value networks use 4 hidden layers with skip connections to input features, each
containing 1024 units ... The value network predicts each reward term with a separate output
unit. All networks process their inputs with layer normalization." So: LayerNorm(x) -> h_1 =
act(W_1 x); h_i = act(W_i [h_{i-1}, x]) for i = 2..L; out = W_o [h_L, x].
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class D2RLMLP(nn.Module):
    """Layer-normalised input, ``layers`` hidden layers that each also see the input, linear output.

    Shapes: ``x`` [..., in_dim] -> [..., out_dim].
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 1024, layers: int = 4) -> None:
        super().__init__()
        if in_dim < 1 or out_dim < 1 or hidden < 1 or layers < 1:
            raise ValueError(f"D2RLMLP needs positive sizes, got in_dim={in_dim} out_dim={out_dim} "
                             f"hidden={hidden} layers={layers}")
        self.in_dim, self.out_dim, self.hidden, self.layers = in_dim, out_dim, hidden, layers
        self.input_norm = nn.LayerNorm(in_dim)
        self.hidden_layers = nn.ModuleList(
            [nn.Linear(in_dim if i == 0 else hidden + in_dim, hidden) for i in range(layers)])
        self.output = nn.Linear(hidden + in_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.input_norm(x)
        h = F.elu(self.hidden_layers[0](x))
        for layer in self.hidden_layers[1:]:
            h = F.elu(layer(torch.cat([h, x], dim=-1)))
        return self.output(torch.cat([h, x], dim=-1))


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy pi(a | s) on a D2RL trunk (paper App. C.3).

    ``forward(obs [..., in_dim]) -> (mean [..., act_dim], std [..., act_dim])``; the standard
    deviation is ``softplus(raw) + min_std``, initialised near ``init_std``.
    """

    def __init__(self, in_dim: int, act_dim: int, hidden: int = 1024, layers: int = 4,
                 init_std: float = 0.3, min_std: float = 1e-3) -> None:
        super().__init__()
        if not 0.0 < min_std < init_std:
            raise ValueError(f"GaussianPolicy needs 0 < min_std < init_std, got min_std={min_std} init_std={init_std}")
        self.act_dim, self.init_std, self.min_std = act_dim, init_std, min_std
        self.trunk = D2RLMLP(in_dim, 2 * act_dim, hidden, layers)
        self._std_offset = math.log(math.expm1(init_std - min_std))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw_std = self.trunk(obs).chunk(2, dim=-1)
        return mean, F.softplus(raw_std + self._std_offset) + self.min_std

    def arch(self) -> dict:
        """A flat map that rebuilds this network with :func:`policy_from_arch` (sent with weights)."""
        return {"net": "gaussian_d2rl", "in_dim": self.trunk.in_dim, "act_dim": self.act_dim,
                "hidden": self.trunk.hidden, "layers": self.trunk.layers,
                "init_std": self.init_std, "min_std": self.min_std}


def policy_from_arch(arch: dict) -> GaussianPolicy:
    """Rebuild a :class:`GaussianPolicy` from :meth:`GaussianPolicy.arch`; ValueError names a bad key."""
    if arch.get("net") != "gaussian_d2rl":
        raise ValueError(f"arch.net is {arch.get('net')!r}, expected 'gaussian_d2rl'")
    try:
        return GaussianPolicy(int(arch["in_dim"]), int(arch["act_dim"]), int(arch["hidden"]), int(arch["layers"]),
                              float(arch["init_std"]), float(arch["min_std"]))
    except KeyError as exc:
        raise ValueError(f"arch is missing {exc.args[0]!r}") from None


class MultiHeadValue(nn.Module):
    """Value network with one output per reward term (paper App. C.3): [..., in_dim] -> [..., num_terms]."""

    def __init__(self, in_dim: int, num_terms: int, hidden: int = 1024, layers: int = 4) -> None:
        super().__init__()
        self.num_terms = num_terms
        self.trunk = D2RLMLP(in_dim, num_terms, hidden, layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.trunk(obs)
