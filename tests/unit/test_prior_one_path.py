"""One training path for the prior (Sec. 2.2 L_Prior, App. C.2): the small models that demos and tests fit are trained
by the prior trainer, whose loss is ``prior_batch_loss`` (posterior-sampled inputs, tanh(mu) targets, the entropy
term; tests/unit/test_prior_loss_batch.py checks that loss on a real batch). Here the fit's own first update is
replayed from its seed: the loss it logged is that loss and not plain maximum likelihood, and its weights are one
prior-learner update on it."""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict

import torch

from lsp_core.highlevel.pretrained import SmallFitConfig, fit_small_models, small_prior_configs
from lsp_core.mocap import ClipStore
from lsp_core.models.prior import load_prior, prior_from_config
from lsp_core.runio import load_torch
from lsp_core.training.data import WindowSampler
from lsp_core.training.presets import get_preset
from lsp_core.training.prior_trainer import PriorLearner, latent_clips, prior_batch_loss

torch.set_num_threads(1)


def _rows(run) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_the_session_fit_trained_its_prior_with_the_prior_trainer(tiny_models):
    run, vae, _ = tiny_models
    steps = load_torch(run / "prior.pt")["num_steps"]
    logged = [r for r in _rows(run) if "prior/entropy" in r]           # rows written by the prior trainer
    assert logged and logged[-1]["step"] == steps and "prior_valid/nll" in logged[-1]
    meta = json.loads((run / "latents" / "meta.json").read_text())     # it trains on the latents `lsp encode` wrote
    assert meta["encoder_half_width"] == vae.cfg.encoder_half_width
    _, train_cfg = small_prior_configs(SmallFitConfig(), vae.latent_dim)
    assert train_cfg.entropy_weight == get_preset("tiny").prior_train.entropy_weight > 0


def test_fit_small_models_first_update_is_the_prior_loss(tiny_models, small_store, tmp_path):
    session_run, vae, _ = tiny_models
    shutil.copy(session_run / "vae.pt", tmp_path / "vae.pt")           # the VAE is resumed as finished; only the prior trains
    cfg = SmallFitConfig(vae_steps=load_torch(tmp_path / "vae.pt")["num_steps"], prior_steps=1)
    fit_small_models(small_store, tmp_path, cfg, log=lambda m: None)
    logged = [r for r in _rows(tmp_path) if r.get("step") == 1 and "prior/loss" in r]
    assert len(logged) == 1, "fit_small_models logged no prior-trainer update (a fit outside train_prior?)"
    first = logged[0]

    # replay: the same initial weights, first window batch and learner generator, the loss computed by prior_batch_loss
    model_cfg, train_cfg = small_prior_configs(cfg, vae.latent_dim)
    store = ClipStore(small_store.path).with_latents(tmp_path)
    batch = WindowSampler(latent_clips(store, "train", vae.latent_dim), train_cfg.window, train_cfg.batch_size,
                          train_cfg.seed).sample()
    torch.manual_seed(train_cfg.seed)
    learner = PriorLearner(prior_from_config("transformer", asdict(model_cfg)), "transformer", train_cfg)
    loss, metrics = prior_batch_loss(learner.model, batch, train_cfg.entropy_weight,
                                     torch.Generator().manual_seed(train_cfg.seed + 2))
    for key in ("prior/loss", "prior/nll", "prior/entropy"):
        assert abs(first[key] - float(metrics[key])) < 1e-5, (key, first[key], metrics[key])  # bit-identical here
    # what a fall-back would log instead (plain maximum likelihood of tanh(mu), mean inputs, no entropy term) differs by
    # far more than that (measured 1.1e-2, 2.6e-3 and 0.26 at these initial weights)
    with torch.no_grad():
        plain_ml = -learner.model.log_prob(torch.tanh(batch.data["mu"]).clamp(-0.999, 0.999)).mean().item()
        mean_inputs, _ = prior_batch_loss(learner.model, batch, train_cfg.entropy_weight, sample_inputs=False)
    assert abs(first["prior/nll"] - plain_ml) > 1e-3 and abs(first["prior/loss"] - float(mean_inputs)) > 5e-4
    assert abs(first["prior/loss"] - first["prior/nll"]) > 1e-2          # -0.02 H is part of the logged loss

    # and the fit's weights are one update of the prior learner on that loss
    torch.manual_seed(train_cfg.seed)
    replay = PriorLearner(prior_from_config("transformer", asdict(model_cfg)), "transformer", train_cfg)
    initial = {k: v.clone() for k, v in replay.model.state_dict().items()}
    replay.step(batch)
    fitted = load_prior(tmp_path).state_dict()
    assert all(torch.allclose(fitted[k], v, atol=1e-6) for k, v in replay.model.state_dict().items())
    assert any(not torch.allclose(fitted[k], v) for k, v in initial.items())
