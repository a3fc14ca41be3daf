"""The shipped bundle models/lowlevel_cpu: its files match the manifest, and its VAE, prior and pi_lo load and fit
together (the VAE's latent size is the prior's and the one pi_lo observes)."""
from __future__ import annotations

from pathlib import Path

import torch

from lsp_core.envs import PROPRIO_SIZE
from lsp_core.highlevel.pretrained import load_models
from lsp_core.lowlevel.bundle import check_bundle
from lsp_core.lowlevel.policy import load_frozen_lowlevel

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "lowlevel_cpu"


def test_shipped_bundle_matches_its_manifest_and_its_models_fit_together():
    manifest = check_bundle(BUNDLE)
    assert manifest["total_bytes"] <= 25 * 2**20
    for key in ("commands", "commit", "env_steps", "wall_s", "eval_lowlevel"):
        assert key in manifest, key
    vae, prior = load_models(BUNDLE)
    policy, version = load_frozen_lowlevel(BUNDLE)
    assert version == manifest["policy_version"] > 0
    assert policy.trunk.in_dim - PROPRIO_SIZE - 2 == vae.latent_dim == prior.latent_dim
    with torch.no_grad():
        mean, std = policy(torch.zeros(3, policy.trunk.in_dim))
    assert mean.shape == (3, 56) and torch.isfinite(mean).all() and (std > 0).all()
