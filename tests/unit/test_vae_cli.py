"""A short run of every model command, in order, on a small real clip store."""
import json

import pytest
import torch

from lsp_core.mocap import ClipStore
from lsp_core.mocap.importer import import_clips
from lsp_core.runio import read_json
from services.cli import main

torch.set_num_threads(1)
CLIPS = [f"07_{i:02d}" for i in range(1, 12)] + [f"08_{i:02d}" for i in range(1, 6)]
SMALL = ["--steps", "4", "--batch", "4", "--window", "16", "--no-progress"]


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory, amc_dir):
    root = tmp_path_factory.mktemp("cli_store")
    import_clips([amc_dir / f"{c}.amc" for c in CLIPS], root, log=lambda m: None, progress=False)
    return root


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_model_commands_end_to_end(store_dir, tmp_path, capsys):
    run, data = tmp_path / "run", str(store_dir)
    assert main(["train", "prior", "--preset", "tiny", "--data", data, "--run-dir", str(tmp_path / "early")] + SMALL) == 2
    err = capsys.readouterr().err
    assert "no encoded latents in" in err and "lsp encode --run-dir" in err

    assert main(["train", "vae", "--preset", "tiny", "--data", data, "--run-dir", str(run)] + SMALL) == 0
    assert _last_json(capsys)["steps"] == 4
    config = read_json(run / "config.json")
    assert config["preset"] == "tiny" and config["vae_train"]["steps"] == 4 and config["vae"]["latent_dim"] == 32
    assert config["data"] == str(store_dir.resolve())  # absolute, whatever the working directory

    assert main(["encode", "--run-dir", str(run), "--data", data, "--no-progress"]) == 0
    meta = _last_json(capsys)
    store = ClipStore(store_dir).with_latents(run)
    mu, std = store.latents(store.ids()[0])
    assert mu.shape == (store.info(store.ids()[0])["frames"], 32) and (std > 0).all()
    written = read_json(run / "latents" / "meta.json")
    assert meta["squash"] == "tanh" and written["vae_run"] == str(run.resolve()) and written["encoder_half_width"] == 6
    assert written["store"] == str(store_dir.resolve()) and not (store_dir / "latents").exists()
    assert main(["train", "prior", "--preset", "tiny", "--data", data, "--run-dir", str(run)] + SMALL) == 0
    assert _last_json(capsys)["steps"] == 4 and (run / "prior.pt").exists()

    assert main(["eval", "vae", "--run-dir", str(run), "--data", data, "--json"]) == 0
    vae_eval = _last_json(capsys)
    assert vae_eval["joint_error_ref_root_cm"] > 0 and vae_eval["root_drift_cm_10s"] >= 0

    assert main(["eval", "prior", "--run-dir", str(run), "--data", data, "--json", "--samples", "2"] + SMALL) == 0
    captured = capsys.readouterr()
    prior_eval = json.loads(captured.out.strip().splitlines()[-1])
    for key in ("nll_gmm8", "nll_gaussian", "nll_lstm", "sample_log_prob", "real_log_prob", "sample_foot_skating_cm_s"):
        assert isinstance(prior_eval[key], float), key
    assert (run / "gaussian_prior.pt").exists() and (run / "lstm_prior.pt").exists()
    # the baselines get the run's prior budget (4 updates, not eval's own --steps), and the verdict says so
    assert prior_eval["budget_updates"] == {"gmm8": 4, "gaussian": 4, "lstm": 4} and prior_eval["equal_budgets"]
    assert "updates gmm8 / gaussian / lstm: 4 / 4 / 4" in captured.err
    for name in ("vae_reconstruction", "prior_samples", "loss_curves"):
        assert (run / "plots" / f"{name}.png").stat().st_size > 1000
    # given checkpoints are evaluated as they are, not trained further
    assert main(["eval", "prior", "--run-dir", str(run), "--data", data, "--json", "--samples", "2",
                 "--baselines-from", str(run), "--steps", "5"]) == 0
    given = _last_json(capsys)
    assert given["nll_lstm"] == prior_eval["nll_lstm"] and given["budget_updates"]["lstm"] == 4
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"vae/loss", "prior/nll", "lstm_prior/nll", "gaussian_prior/nll"} <= {k for r in rows for k in r}


def test_two_vaes_latents_coexist_and_mismatches_are_refused(store_dir, tmp_path, capsys):
    """Latents live in their VAE run: two VAEs' latents of one store coexist; latents of another store, or of a
    vae.pt trained further after encoding, are refused with both sides named."""
    import shutil

    data, runs = str(store_dir), [tmp_path / "a", tmp_path / "b"]
    for i, run in enumerate(runs):
        assert main(["train", "vae", "--preset", "tiny", "--data", data, "--run-dir", str(run), "--seed", str(i)] + SMALL) == 0
        assert main(["encode", "--run-dir", str(run), "--data", data, "--no-progress"]) == 0
    capsys.readouterr()
    clip = ClipStore(store_dir).ids()[0]
    mu_a, mu_b = (ClipStore(store_dir).with_latents(run).latents(clip)[0] for run in runs)
    assert mu_a.shape == mu_b.shape and not (mu_a == mu_b).all()      # both encodings are there, each its own VAE's
    other = tmp_path / "other_store"
    shutil.copytree(store_dir, other)
    assert main(["train", "prior", "--preset", "tiny", "--data", str(other), "--run-dir", str(runs[0])] + SMALL) == 2
    assert f"encoded from the clip store {store_dir.resolve()}, not {other.resolve()}" in capsys.readouterr().err
    assert main(["train", "vae", "--preset", "tiny", "--data", data, "--run-dir", str(runs[1]), "--steps", "6",
                 "--batch", "4", "--window", "16", "--no-progress"]) == 0       # vae.pt changes after encoding
    capsys.readouterr()
    assert main(["train", "prior", "--preset", "tiny", "--data", data, "--run-dir", str(runs[1])] + SMALL) == 2
    assert "were encoded by an earlier vae.pt" in capsys.readouterr().err
    assert main(["train", "prior", "--preset", "tiny", "--data", data, "--run-dir", str(runs[0])] + SMALL) == 0


def test_train_vae_with_another_preset_on_an_existing_run_is_refused(store_dir, tmp_path, capsys):
    run, data = tmp_path / "run", str(store_dir)
    assert main(["train", "vae", "--preset", "tiny", "--data", data, "--run-dir", str(run)] + SMALL) == 0
    cfg = read_json(run / "config.json")
    cfg["vae"]["latent_dim"] = 16  # an edited config no longer matches the checkpoint
    (run / "config.json").write_text(json.dumps(cfg))
    assert main(["train", "vae", "--data", data, "--run-dir", str(run), "--steps", "6", "--no-progress"]) == 2
    assert "latent size 32, but the config asks for 16" in capsys.readouterr().err
