"""Model bundles (lsp_core.lowlevel.bundle): written with a manifest, checked file by file, resumed into a new run."""
from __future__ import annotations

from pathlib import Path

import pytest

from lsp_core.lowlevel.bundle import BundleError, check_bundle, resume_into, write_bundle
import torch

from lsp_core.runio import learner_checkpoint_name, learner_checkpoints, load_checked, save_checked


def _state(version: int) -> dict:
    return {"algo": "vmpo", "version": version, "config": {}, "policy_arch": {"net": "gaussian_d2rl"},
            "policy": {"w": torch.full((2,), float(version))}, "critic": {"w": torch.zeros(3)},
            "optimizer": {"state": {}}}


def _runs(tmp_path: Path) -> tuple[Path, Path]:
    model, low = tmp_path / "model", tmp_path / "low"
    for name, body in (("vae.pt", b"vae"), ("prior.pt", b"prior"), ("config.json", b"{}")):
        (model / name).parent.mkdir(parents=True, exist_ok=True)
        (model / name).write_bytes(body)
    for version in (0, 7, 12):
        path = low / "checkpoints" / learner_checkpoint_name(version)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_checked(path, _state(version))
    (low / "metrics.jsonl").write_text('{"learner/updates": 12}\n')
    return model, low


def test_bundle_holds_the_baseline_and_the_newest_and_checks_each_file(tmp_path):
    model, low = _runs(tmp_path)
    out = tmp_path / "models" / "b"
    manifest = write_bundle(out, model, low, {"commands": ["lsp train lowlevel ..."], "env_steps": 123})
    paths = {f["path"] for f in manifest["files"]}
    assert {"vae.pt", "prior.pt", "config.json", "metrics.jsonl"} <= paths
    assert f"checkpoints/{learner_checkpoint_name(0)}" in paths and f"checkpoints/{learner_checkpoint_name(12)}" in paths
    assert f"checkpoints/{learner_checkpoint_name(7)}" not in paths               # only the baseline and the newest
    assert manifest["policy_version"] == 12 and manifest["env_steps"] == 123
    baseline = load_checked(out / "checkpoints" / learner_checkpoint_name(0))
    assert set(baseline) == {"algo", "version", "config", "policy_arch", "policy"}      # the policy is all eval reads
    assert set(load_checked(out / "checkpoints" / learner_checkpoint_name(12))) == set(_state(12))   # newest whole
    assert check_bundle(out)["name"] == "b"
    (out / "latents").mkdir()
    (out / "latents" / "02_01.npz").write_bytes(b"x")                              # store-specific: ignored
    check_bundle(out)
    (out / "prior.pt").write_bytes(b"changed")
    with pytest.raises(BundleError, match="prior.pt does not match"):
        check_bundle(out)
    (out / "prior.pt").write_bytes(b"prior")
    (out / "stray.txt").write_text("?")
    with pytest.raises(BundleError, match="stray.txt is not in the manifest"):
        check_bundle(out)
    with pytest.raises(BundleError, match="no manifest.json"):
        check_bundle(tmp_path)


def test_resume_seeds_a_new_run_and_a_rewrite_drops_old_versions(tmp_path):
    model, low = _runs(tmp_path)
    out = tmp_path / "models" / "b"
    write_bundle(out, model, low, {})
    run = tmp_path / "next"
    resume_into(out, run)
    assert [v for v, _ in learner_checkpoints(run / "checkpoints")] == [12, 0]
    assert (run / "metrics.jsonl").read_text() == '{"learner/updates": 12}\n'
    with pytest.raises(BundleError, match="already has checkpoints"):
        resume_into(out, run)
    save_checked(run / "checkpoints" / learner_checkpoint_name(20), _state(20))        # the next period trains on
    manifest = write_bundle(out, model, run, {})
    assert manifest["policy_version"] == 20
    assert not (out / "checkpoints" / learner_checkpoint_name(12)).exists()       # one version per bundle
    check_bundle(out)


def test_metrics_are_thinned_evenly_keeping_the_last_row(tmp_path):
    model, low = _runs(tmp_path)
    rows = [f'{{"learner/updates": {i}}}' for i in range(4001)]
    (low / "metrics.jsonl").write_text("\n".join(rows) + "\n")
    out = tmp_path / "models" / "b"
    write_bundle(out, model, low, {})
    kept = (out / "metrics.jsonl").read_text().splitlines()
    assert kept[0] == rows[0] and kept[-1] == rows[-1] and len(kept) <= 2001      # every 3rd of 4001, and the last
    assert kept[1] == rows[3]
    assert not (out / ".metrics.thinned").exists()
    check_bundle(out)
