"""Device and precision plumbing shared by the trainers, the learners and the prior sampler
(docs/CONTRACTS.md "Precision and devices").

- :func:`check_device`: a torch device that exists here, or a ValueError naming the device asked for;
- :func:`check_precision`: "fp32" or "bf16", or a ValueError naming the field;
- :func:`autocast`: bf16 autocast (matmuls and convolutions in bf16, fp32 accumulation; reductions, norms
  and losses stay fp32) on the device's type, or a no-op for fp32;
- :func:`to_device`: tensors (or a dict of them) onto the device; on a GPU through pinned host memory
  with ``non_blocking`` copies, so the host does not wait for the transfer;
- :func:`detached` / :func:`floats`: metrics stay device tensors inside the hot loop and become floats
  only when they are read (every ``log_every`` updates), so a GPU step needs no host synchronisation.
"""
from __future__ import annotations

import contextlib

import torch

PRECISIONS = ("fp32", "bf16")


def check_device(device: str | torch.device) -> torch.device:
    """A torch device that exists here; asking for cuda without one names the device and what was found."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {str(device)!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} was asked for, but torch finds no CUDA device on this machine "
                         f"(torch {torch.__version__}, cuda build {torch.version.cuda}); use --device cpu")
    return dev


def check_precision(field: str, precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"{field} must be one of {PRECISIONS}, got {precision!r}")
    return precision


def autocast(device: str | torch.device, precision: str):
    """Context manager: bf16 autocast on ``device``'s type when ``precision`` is "bf16", else nothing."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


def to_device(value, device: str | torch.device):
    """A tensor, or a dict of tensors (other values kept), on ``device``; CPU -> GPU copies go through pinned
    memory and do not block the host."""
    dev = torch.device(device)
    if isinstance(value, dict):
        return {k: to_device(v, dev) for k, v in value.items()}
    if not isinstance(value, torch.Tensor) or value.device == dev:
        return value
    if dev.type == "cuda" and value.device.type == "cpu":
        return value.pin_memory().to(dev, non_blocking=True)
    return value.to(dev)


def detached(value):
    """A metric value kept on its device (a 0-d tensor without history), no host synchronisation."""
    return value.detach() if isinstance(value, torch.Tensor) else value


def floats(metrics: dict) -> dict:
    """Metrics with every tensor read as a Python float (one host synchronisation for all of them)."""
    keys = [k for k, v in metrics.items() if isinstance(v, torch.Tensor)]
    if not keys:
        return dict(metrics)
    values = torch.stack([metrics[k].detach().float().reshape(()) for k in keys]).cpu().tolist()
    return {**metrics, **dict(zip(keys, values))}
