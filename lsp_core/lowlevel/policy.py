"""The low-level policy pi_lo(a | s_proprio, z) as actors and the transfer tasks use it (paper Sec. 2.3, App. C.3).

pi_lo's input is ``proprio`` (218, App. C.3 proprioception), the latent ``z`` (32; in tracking z_{t+k} of
the reference, on transfer tasks the high-level action) and ``ref_offset_xy`` (2; zero on transfer tasks,
App. C), concatenated in :data:`POLICY_KEYS` order. Learner checkpoints (``<run>/checkpoints/learner_<version>.pt``,
written by ``lsp learner --algo vmpo``) carry the policy's architecture (``policy_arch``) and parameters.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsp_core.runio import learner_checkpoints

POLICY_KEYS = ("proprio", "latent", "ref_offset_xy")        # paper App. C.3: proprio + z_{t+k} + X/Y offset


def flatten_obs(obs: dict, keys: tuple[str, ...]) -> np.ndarray:
    """Concatenate ``obs[key]`` (each [n, ...]) in ``keys`` order to float32 [n, D]; KeyError names a missing key."""
    parts = []
    for key in keys:
        if key not in obs:
            raise KeyError(f"observation has no {key!r} (has {sorted(obs)})")
        value = np.asarray(obs[key], dtype=np.float32)
        parts.append(value.reshape(value.shape[0], -1))
    return np.concatenate(parts, axis=1)


def load_policy(weights: dict, reuse=None):
    """The policy a weights message (``{"version", "arch", "params"}``) describes, parameters loaded, eval mode;
    ``reuse`` is a previous policy that is updated in place when its architecture matches."""
    import torch

    from lsp_core.models.d2rl import policy_from_arch

    same = reuse is not None and reuse.arch() == dict(weights["arch"])
    policy = reuse if same else policy_from_arch(weights["arch"])
    policy.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights["params"].items()})
    return policy.eval()


def weights_from_checkpoint(path: Path) -> dict:
    """The policy weights message (version, arch, params) stored in a learner checkpoint."""
    from lsp_core.runio import load_torch

    state = load_torch(path)
    missing = [k for k in ("version", "policy_arch", "policy") if k not in state]
    if missing:
        raise ValueError(f"{path} is not a low-level learner checkpoint: it has no {missing} "
                         f"(written by `lsp learner --algo vmpo`?)")
    return {"version": int(state["version"]), "arch": dict(state["policy_arch"]),
            "params": {k: v.numpy() for k, v in state["policy"].items()}}


def newest_checkpoint(run: str | Path) -> Path:
    """``run`` itself if it is a file, else the newest ``learner_<version>.pt`` in ``run/checkpoints`` or ``run``."""
    run = Path(run)
    if run.is_file():
        return run
    for folder in (run / "checkpoints", run):
        found = learner_checkpoints(folder)
        if found:
            return found[0][1]
    raise FileNotFoundError(f"no low-level checkpoint learner_<version>.pt under {run} or {run / 'checkpoints'} "
                            f"(train one with `lsp train lowlevel` or `lsp up --algo vmpo`)")


def load_frozen_lowlevel(run: str | Path):
    """pi_lo from a learner checkpoint or run directory, frozen (eval mode, no gradients) -> (policy, version)."""
    weights = weights_from_checkpoint(newest_checkpoint(run))
    if weights["arch"].get("net") != "gaussian_d2rl":
        raise ValueError(f"checkpoint under {run} holds a {weights['arch'].get('net')!r} policy, not the V-MPO "
                         f"low level (gaussian_d2rl)")
    return load_policy(weights).requires_grad_(False), weights["version"]
