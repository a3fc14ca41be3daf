"""Prior training (Section 2.2 L_Prior, App. C.2): learning, GMM vs Gaussian, resume, bad input.

Latents are written into a real clip store through its own API; they are synthetic sequences with a
known two-way branching structure, so a mixture head has something a single Gaussian cannot fit.
"""
import numpy as np
import pytest
import torch

from lsp_core.mocap import ClipStore
from lsp_core.mocap.importer import import_clips
from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig, load_prior
from lsp_core.runio import load_torch
from lsp_core.training.data import WindowSampler
from lsp_core.training.prior_trainer import PriorTrainConfig, heldout_nll, latent_clips, train_prior
from lsp_core.training.vae_trainer import TrainingDiverged

torch.set_num_threads(1)
CLIPS = [f"07_{i:02d}" for i in range(1, 12)] + [f"08_{i:02d}" for i in range(1, 12)]
D = 4


def _branching_latents(length: int, rng: np.random.Generator) -> np.ndarray:
    """u_{t+1} = 0.7 u_t + s_t * 0.6 (all dims together), s_t = +-1 at random: a bimodal next step."""
    u = np.zeros((length, D))
    u[0] = rng.normal(size=D) * 0.5
    for t in range(1, length):
        u[t] = 0.7 * u[t - 1] + rng.choice([-0.6, 0.6]) + rng.normal(size=D) * 0.02
    return u.astype(np.float32)


@pytest.fixture(scope="module")
def store(tmp_path_factory, amc_dir):
    root = tmp_path_factory.mktemp("prior_store")
    import_clips([amc_dir / f"{c}.amc" for c in CLIPS], root, log=lambda m: None, progress=False)
    s = ClipStore(root).with_latents(root.parent / "vae_run")  # latents live in a VAE run, as `lsp encode` writes them
    rng = np.random.default_rng(0)
    for cid in s.ids():
        mu = _branching_latents(s.info(cid)["frames"], rng)
        s.write_latents(cid, mu, np.full_like(mu, 0.02))
    return s


def _model_cfg(components=4):
    return TransformerPriorConfig(latent_dim=D, embed_dim=32, num_blocks=2, mlp_hidden=32, max_len=16,
                                  num_components=components)


def _cfg(**kw):
    base = dict(window=16, batch_size=16, steps=10, lr=3e-3, warmup_steps=10, log_every=5, checkpoint_every=5)
    base.update(kw)
    return PriorTrainConfig(**base)


def _valid(store):
    return WindowSampler(latent_clips(store, "valid", D), 16, 64).fixed_windows()


def _train(path, store, components, steps):
    return train_prior(path, store, "transformer", _model_cfg(components), _cfg(steps=steps), progress=False,
                       log=lambda m: None)


def test_short_training_lowers_heldout_nll_and_gmm_beats_gaussian(store, tmp_path):
    torch.manual_seed(0)
    untrained = heldout_nll(TransformerPrior(_model_cfg()), _valid(store))
    _train(tmp_path / "gmm", store, 4, 150)
    _train(tmp_path / "gauss", store, 1, 150)
    gmm_nll = heldout_nll(load_prior(tmp_path / "gmm"), _valid(store))
    gauss_nll = heldout_nll(load_prior(tmp_path / "gauss"), _valid(store))
    assert gmm_nll < untrained - 1.0, (untrained, gmm_nll)
    assert gmm_nll < gauss_nll - 0.5, (gmm_nll, gauss_nll)


def test_trained_prior_samples_follow_the_branching_rule(store, tmp_path):
    """Continuations step by about +-0.6 in u on all dims at once, as the data do.

    Measured mean | |step| - 0.6 | after 150 updates, training seeds 0-5: 0.12-0.165 with 4 components; a single
    Gaussian trained alike gives 0.34-0.35 (seeds 0-2), since it puts its mean between the two branches.
    """
    _train(tmp_path, store, 4, 150)
    prior = load_prior(tmp_path)
    context = torch.tanh(torch.as_tensor(store.latents(store.ids()[0])[0][:6]))[None].expand(64, -1, -1)
    z = prior.sample(context, 1, generator=torch.Generator().manual_seed(0))
    step = torch.atanh(z[:, 0].clamp(-0.999, 0.999)) - 0.7 * torch.atanh(context[:, -1])
    assert (step.mean(-1).abs() - 0.6).abs().mean() < 0.22  # between the mixture's 0.165 and the Gaussian's 0.34
    assert 0.2 < (step.mean(-1) > 0).float().mean() < 0.8  # both branches are sampled


def test_resume_reproduces_an_uninterrupted_run(store, tmp_path):
    _train(tmp_path / "a", store, 4, 10)
    _train(tmp_path / "b", store, 4, 5)
    _train(tmp_path / "b", store, 4, 10)
    a, b = load_torch(tmp_path / "a" / "prior.pt"), load_torch(tmp_path / "b" / "prior.pt")
    assert b["num_steps"] == 10 and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_nan_latents_stop_training_naming_step_and_batch(store, tmp_path):
    _train(tmp_path, store, 4, 5)
    for cid in store.ids(split="train"):
        mu, std = store.latents(cid)
        store.write_latents(cid, np.full_like(mu, np.nan), std)
    try:
        with pytest.raises(TrainingDiverged, match=r"at step 5 on batch \[.+@\d+"):
            _train(tmp_path, store, 4, 10)
        assert load_torch(tmp_path / "prior.pt")["num_steps"] == 5
    finally:
        rng = np.random.default_rng(0)
        for cid in store.ids():
            mu = _branching_latents(store.info(cid)["frames"], rng)
            store.write_latents(cid, mu, np.full_like(mu, 0.02))


def test_latent_size_mismatch_is_refused(store, tmp_path):
    cfg = TransformerPriorConfig(latent_dim=32, embed_dim=32, num_blocks=1, mlp_hidden=32, max_len=16)
    with pytest.raises(ValueError, match=r"have size 4, but the prior config has latent size 32"):
        train_prior(tmp_path, store, "transformer", cfg, _cfg(steps=1), progress=False, log=lambda m: None)
    _train(tmp_path, store, 4, 1)
    with pytest.raises(ValueError, match="is a transformer with config .* but this run asks for"):
        _train(tmp_path, store, 2, 2)


def test_lstm_prior_trains_with_the_same_loop(store, tmp_path):
    from lsp_core.models.lstm_prior import LSTMPrior, LSTMPriorConfig

    cfg = LSTMPriorConfig(latent_dim=D, embed_dim=32, hidden_dim=32, num_layers=1, num_components=4)
    torch.manual_seed(0)
    untrained = heldout_nll(LSTMPrior(cfg), _valid(store))
    train_prior(tmp_path, store, "lstm", cfg, _cfg(steps=100), name="lstm_prior", progress=False, log=lambda m: None)
    assert heldout_nll(load_prior(tmp_path, "lstm_prior"), _valid(store)) < untrained - 1.0
