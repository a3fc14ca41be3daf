"""Checking a weights message against the network an actor runs, before anything is allocated (DESIGN.md "Trust").

The router's access rules say who may put ``weights/**``; an actor checks what arrives anyway, because a rule
can be misconfigured and a learner can be buggy. :func:`check_weights` refuses (``WeightsRefused`` naming the
field) a message whose ``arch`` does not describe the actor's network (input and action sizes from the env it
steps, sizes within :class:`ArchLimits`), whose ``params`` do not have exactly the keys and shapes that
architecture has (computed on torch's ``meta`` device: nothing is allocated, so ``hidden = 10**7`` costs
nothing), or whose values are not finite float32. :class:`services.bus.session.ZenohWeightsSource` runs it
before a message may supersede the held weights, so a refused message changes nothing and is counted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np


class WeightsRefused(ValueError):
    """A weights message that does not fit the actor's network; ``field`` names what was wrong."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"weights refused: '{field}': {reason}")
        self.field, self.reason = field, reason


@dataclass(frozen=True)
class ArchLimits:
    """Sizes an actor accepts in a weights message's ``arch`` (the paper's networks are 1024 x 4, App. C.3)."""

    max_hidden: int = 8192
    max_layers: int = 32
    max_params: int = 1 << 27          # float32 elements in all: 512 MB, the weights message cap


def _int_field(arch: dict, name: str, high: int) -> int:
    value = arch.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= high:
        raise WeightsRefused(f"arch.{name}", f"{value!r} is not an integer in [1, {high}]")
    return value


def check_weights(msg: dict, expect: dict, build: Callable[[dict], object], limits: ArchLimits = ArchLimits()) -> None:
    """Raise :class:`WeightsRefused` unless ``msg`` (a decoded weights message) fits.

    ``expect``: arch entries that must be equal (net name, input and action sizes of the actor's env);
    ``build(arch)``: the torch module that arch describes (called on the meta device).
    """
    import torch

    arch = msg["arch"]
    for name, value in expect.items():
        if arch.get(name) != value:
            raise WeightsRefused(f"arch.{name}", f"{arch.get(name)!r}, this actor runs {value!r}")
    for name, value in arch.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise WeightsRefused(f"arch.{name}", f"{value} is not finite")
    hidden, layers = _int_field(arch, "hidden", limits.max_hidden), _int_field(arch, "layers", limits.max_layers)
    if hidden * hidden * layers > limits.max_params:
        raise WeightsRefused("arch.hidden", f"{hidden} x {hidden} x {layers} layers exceeds {limits.max_params} parameters")
    try:
        with torch.device("meta"):
            module = build(dict(arch))
    except (ValueError, TypeError, KeyError) as exc:
        raise WeightsRefused("arch", f"does not build a network: {exc}") from None
    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    params = msg["params"]
    missing, extra = sorted(set(want) - set(params)), sorted(set(params) - set(want))
    if missing or extra:
        name = (missing or extra)[0]
        raise WeightsRefused(f"params.{name}", "missing" if missing else "not a parameter of this network")
    for name, shape in want.items():
        arr = params[name]
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float32 or tuple(arr.shape) != shape:
            got = (getattr(arr, "dtype", type(arr).__name__), getattr(arr, "shape", None))
            raise WeightsRefused(f"params.{name}", f"{got[0]} {got[1]}, the network needs float32 {shape}")
        if not np.isfinite(arr).all():
            raise WeightsRefused(f"params.{name}", "holds NaN or inf")
