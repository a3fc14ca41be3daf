"""Device and precision plumbing (lsp_core.hardware): every trainer, the learner service's algorithms and the
prior sampler take ``device`` and ``precision``; an explicit "cpu" runs one real update each; asking for a GPU
that is not there is refused naming the device; bf16 changes the arithmetic but not the result's scale."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lsp_core.hardware import autocast, floats, to_device

torch.set_num_threads(1)
NO_CUDA = not torch.cuda.is_available()


def _window_batch(batch=4, window=16, dim=8, seed=0):
    from lsp_core.training.data import WindowBatch

    g = torch.Generator().manual_seed(seed)
    data = {"mu": torch.randn(batch, window, dim, generator=g), "std": 0.1 * torch.rand(batch, window, dim, generator=g)}
    return WindowBatch(data, torch.ones(batch, window, dtype=torch.bool), ["synthetic"] * batch, [0] * batch)


def _prior_learner(precision="fp32", device="cpu"):
    from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig
    from lsp_core.training.prior_trainer import PriorLearner, PriorTrainConfig

    torch.manual_seed(0)
    model = TransformerPrior(TransformerPriorConfig(latent_dim=8, embed_dim=32, mlp_hidden=32, num_blocks=1, max_len=16))
    return PriorLearner(model, "transformer", PriorTrainConfig(precision=precision, device=device, warmup_steps=1))


def _vmpo(precision="fp32", device="cpu"):
    from services.learner.service import ObsSpec, make_vmpo

    spec = ObsSpec(4, 6, 2, ("a", "b"))
    return make_vmpo(spec, "tiny", {"precision": precision, "hidden": 16, "layers": 2}, 10, 0, device)[0]


def _unroll(steps=3, batch=8, seed=0):
    from lsp_core.lowlevel.vmpo import Unroll

    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(steps + 1, batch, 4, generator=g)
    flags = torch.zeros(steps, batch, dtype=torch.bool)
    return Unroll(obs, torch.cat([obs, torch.randn(steps + 1, batch, 2, generator=g)], -1),
                  torch.randn(steps, batch, 2, generator=g), torch.randn(steps, batch, 2, generator=g), flags, flags)


def _sac_batch(n=32, seed=0):
    rng = np.random.default_rng(seed)
    return {"obs": torch.as_tensor(rng.normal(size=(n, 3)), dtype=torch.float32),
            "actions": torch.as_tensor(rng.uniform(-1, 1, (n, 2)), dtype=torch.float32),
            "rewards": torch.as_tensor(rng.normal(size=n), dtype=torch.float32),
            "next_obs": torch.as_tensor(rng.normal(size=(n, 3)), dtype=torch.float32), "terminated": torch.zeros(n)}


def _finite(metrics: dict) -> bool:
    return all(math.isfinite(v) for v in floats(metrics).values() if isinstance(v, float))


def test_explicit_cpu_runs_one_update_of_every_trainer(small_store):
    from lsp_core.highlevel.sac import SACConfig, SACLearner
    from lsp_core.models.vae import VAE, VAEConfig
    from lsp_core.training.data import WindowSampler
    from lsp_core.training.vae_trainer import VAELearner, VAETrainConfig, feature_clips

    mean, std = small_store.feature_stats
    vae = VAELearner(VAE(VAEConfig(channels=16, num_res_blocks=1), mean, std), VAETrainConfig(device="cpu", warmup_steps=1))
    metrics = vae.step(WindowSampler(feature_clips(small_store, "train"), 32, 2, 0).sample())
    assert all(isinstance(v, torch.Tensor) and v.device.type == "cpu" for v in metrics.values())  # read when logged
    assert _finite(metrics) and vae.num_steps == 1
    prior = _prior_learner(device="cpu")
    assert _finite(prior.step(_window_batch())) and next(prior.model.parameters()).device.type == "cpu"
    vmpo = _vmpo(device="cpu")
    assert _finite(vmpo.step(_unroll())) and vmpo.version == 1
    sac = SACLearner(SACConfig(hidden=16, layers=2), 3, 2, 0, device="cpu")
    assert _finite(sac.step(_sac_batch())) and sac.version == 1


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a CUDA device")
def test_asking_for_cuda_without_one_names_the_device():
    from lsp_core.highlevel.sac import SACConfig, SACLearner
    from lsp_core.models.prior_sampler import SamplerConfig
    from services.learner.service import LearnerConfig, LearnerCore, ObsSpec

    with pytest.raises(ValueError, match="'cuda'.*no CUDA device"):
        _prior_learner(device="cuda")
    with pytest.raises(ValueError, match="'cuda:0'.*no CUDA device"):
        _vmpo(device="cuda:0")
    with pytest.raises(ValueError, match="'cuda'.*no CUDA device"):
        SACLearner(SACConfig(hidden=16, layers=2), 3, 2, 0, device="cuda")
    with pytest.raises(ValueError, match="'cuda'.*no CUDA device"):
        SamplerConfig(device="cuda")
    with pytest.raises(ValueError, match="'cuda'.*no CUDA device"):
        LearnerCore(LearnerConfig(device="cuda", preset="tiny"), ObsSpec(4, 6, 2, ("a", "b")), "/nonexistent")


def test_precision_fields_refuse_unknown_values():
    from lsp_core.highlevel.sac import SACConfig
    from lsp_core.lowlevel.vmpo import VMPOConfig
    from lsp_core.training.prior_trainer import PriorTrainConfig
    from lsp_core.training.vae_trainer import VAETrainConfig

    for cfg in (VAETrainConfig, PriorTrainConfig, VMPOConfig, SACConfig):
        with pytest.raises(ValueError, match=f"{cfg.__name__}.precision"):
            cfg(precision="fp16")


def test_bf16_autocast_changes_the_arithmetic_but_not_the_loss_scale():
    fp32, bf16 = _prior_learner("fp32"), _prior_learner("bf16")
    batch = _window_batch()
    a, b = floats(fp32.step(batch)), floats(bf16.step(batch))
    assert a["prior/nll"] != b["prior/nll"]  # bf16 really ran
    assert abs(a["prior/nll"] - b["prior/nll"]) < 0.05 * abs(a["prior/nll"]) + 0.5
    x = torch.randn(4, 8)
    with autocast("cpu", "bf16"):
        assert torch.nn.functional.linear(x, torch.randn(3, 8)).dtype == torch.bfloat16
    with autocast("cpu", "fp32"):
        assert torch.nn.functional.linear(x, torch.randn(3, 8)).dtype == torch.float32
    va, vb = floats(_vmpo("fp32").step(_unroll())), floats(_vmpo("bf16").step(_unroll()))
    assert va["loss/value"] != vb["loss/value"]
    assert va["loss/value"] == pytest.approx(vb["loss/value"], rel=0.05)


def test_to_device_and_floats_keep_structure():
    batch = {"x": torch.ones(2), "n": 3}
    moved = to_device(batch, "cpu")
    assert moved["x"] is batch["x"] and moved["n"] == 3  # already there: no copy
    assert floats({"a": torch.tensor(1.5), "b": 2, "c": torch.tensor([3.0])}) == {"a": 1.5, "b": 2, "c": 3.0}
