"""One training path for the prior (Sec. 2.2 L_Prior, App. C.2): the small models that demos and tests fit go through
the real prior trainer, and its loss, instrumented on a real batch of encoded mocap latents, feeds the Transformer
posterior samples tanh(mu + std eps), scores the targets tanh(mu), and its entropy term moves the weights."""
from __future__ import annotations

import json

import torch

from lsp_core.models import gmm
from lsp_core.mocap import ClipStore
from lsp_core.highlevel.pretrained import SmallFitConfig, small_prior_configs
from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig
from lsp_core.training.data import WindowSampler, masked_mean
from lsp_core.training.prior_trainer import latent_clips, prior_batch_loss
from lsp_core.training.presets import get_preset

torch.set_num_threads(1)


def test_small_fit_trains_the_prior_with_the_prior_trainer(tiny_models, small_store):
    run, vae, _ = tiny_models
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    entropy_rows = [r for r in rows if "prior/entropy" in r]          # written by train_prior, not a plain MLE loop
    assert entropy_rows and entropy_rows[-1]["step"] == 200
    meta = json.loads((run / "latents" / "meta.json").read_text())   # the fit encodes into its own run (lsp encode)
    assert meta["encoder_half_width"] == vae.cfg.encoder_half_width == 4
    tiny = get_preset("tiny").prior_train                             # the tiny preset's weights (entropy 0.02)
    _, train_cfg = small_prior_configs(SmallFitConfig(prior_steps=200), 32)
    assert train_cfg.entropy_weight == tiny.entropy_weight


def test_prior_loss_inputs_targets_and_entropy_gradient_on_a_real_batch(tiny_models, small_store):
    run, vae, _ = tiny_models
    store = ClipStore(small_store.path).with_latents(run)
    batch = WindowSampler(latent_clips(store, "train", vae.latent_dim), 16, 4, seed=0).sample()
    mu, std = batch.data["mu"], batch.data["std"]
    torch.manual_seed(0)
    prior = TransformerPrior(TransformerPriorConfig(latent_dim=32, embed_dim=32, num_blocks=1, mlp_hidden=32, max_len=16))
    seen = []
    prior.embed.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))

    loss, metrics = prior_batch_loss(prior, batch, 0.02, torch.Generator().manual_seed(7))
    # inputs: posterior samples tanh(mu + std eps), eps the generator's first draw (the last step is never an input)
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(7))
    sampled = torch.tanh(mu + std * eps)
    assert torch.allclose(seen[0], sampled[:, :-1], atol=1e-6)
    assert not torch.allclose(seen[0], torch.tanh(mu)[:, :-1], atol=1e-4)    # not the means
    # targets: the means tanh(mu), scored under the mixture predicted from those inputs
    with torch.no_grad():
        mix = prior.next_step_mixture(sampled)
        nll_means = masked_mean(-gmm.squashed_log_prob(mix, torch.tanh(mu)), batch.mask).item()
        nll_samples = masked_mean(-gmm.squashed_log_prob(mix, sampled), batch.mask).item()
    assert abs(metrics["prior/nll"] - nll_means) < 1e-4 * max(1.0, abs(nll_means))
    assert abs(nll_samples - nll_means) > 1e-3
    # the entropy term: same draws, weight 0.02 vs 0; the gradients differ, so -0.02 H has a non-zero gradient
    grads = []
    for weight in (0.02, 0.0):
        prior.zero_grad()
        loss, _ = prior_batch_loss(prior, batch, weight, torch.Generator().manual_seed(7))
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in prior.parameters() if p.grad is not None]))
    entropy_grad = (grads[0] - grads[1]).norm().item()
    assert entropy_grad > 1e-6 * grads[1].norm().item() and entropy_grad > 0
    assert abs(metrics["prior/loss"] - (metrics["prior/nll"] - 0.02 * metrics["prior/entropy"])) < 1e-4
