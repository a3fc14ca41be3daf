"""Shared fixtures: the mocap data location (env LSP_DATA) and a small clip store."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


def mocap_root() -> Path | None:
    value = os.environ.get("LSP_DATA")
    return Path(value) if value else None


@pytest.fixture(scope="session")
def mocap_dir() -> Path:
    root = mocap_root()
    if root is None or not root.exists():
        pytest.skip("LSP_DATA is not set to the mocap folder (e.g. ../shared/data/mocap)")
    return root


@pytest.fixture(scope="session")
def amc_dir(mocap_dir) -> Path:
    path = mocap_dir / "cmu_amc" if (mocap_dir / "cmu_amc").exists() else mocap_dir
    if not any(path.glob("*.amc")):
        pytest.skip(f"no .amc files under {path}")
    return path


SMALL_CLIPS = ("02_01", "09_10", "16_17", "16_35", "118_01", "07_01", "08_02", "16_19")


@pytest.fixture(scope="session")
def small_store(tmp_path_factory, amc_dir):
    """A clip store of a few real AMC clips (walk, run, jump, turn), imported once per session."""
    from lsp_core.mocap import ClipStore
    from lsp_core.mocap.importer import import_clips

    out = tmp_path_factory.mktemp("store")
    import_clips([amc_dir / f"{c}.amc" for c in SMALL_CLIPS], out, log=lambda m: None, progress=False)
    return ClipStore(out)


@pytest.fixture(scope="session")
def tiny_models(small_store, tmp_path_factory):
    """A small VAE + Transformer prior fitted once per session on ``small_store`` (seconds);
    returns (run_dir, vae, prior) for the transfer-learning tests."""
    from lsp_core.highlevel.pretrained import SmallFitConfig, fit_small_models

    run = tmp_path_factory.getbasetemp() / "transfer_models"
    # 150 prior-trainer updates (q-sampled inputs and the entropy term cost about 1.3 x a plain maximum-likelihood
    # update): the fit costs what the former 200 ML updates did, and its held-out / train NLL over 3 seeds is within
    # 2-3 nats of 200 updates (docs/results.md, "One prior training path")
    vae, prior = fit_small_models(small_store, run, SmallFitConfig(vae_steps=80, prior_steps=150), log=lambda m: None)
    return run, vae, prior


def pytest_collection_modifyitems(config, items):
    """Long learning checks are marked ``slow``; they run only with LSP_SLOW=1 (CI runs the
    short versions that every slow test has beside it)."""
    if os.environ.get("LSP_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow learning check: set LSP_SLOW=1 to run")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
