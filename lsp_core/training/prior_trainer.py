"""Training latent space priors (paper Section 2.2 L_Prior, App. C.2).

Teacher forcing with posterior samples: the inputs are z~ = tanh(mu + std eps) ~ q(z|x), the targets
the means tanh(mu) (Section 2.2: "sampling past actions from q while predicting the mean"). The loss
per step is -log pi(target | z~_<t) - ``entropy_weight`` * H(pi(. | z~_<t)), H estimated with
reparameterised samples (:func:`lsp_core.models.gmm.entropy_estimate`; App. C.2 weight 0.2).
Windows of 64 latents, batches of 32, Adam 3e-4 with 100 warm-up updates, 1M updates (paper values).
The same trainer fits the Transformer (GMM-8 or single Gaussian head) and the LSTM baseline.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from lsp_core.hardware import floats
from lsp_core.models import gmm
from lsp_core.models.prior import SequencePrior, prior_checkpoint, prior_from_config
from lsp_core.runio import MetricsWriter, load_torch, save_torch
from lsp_core.training.data import WindowBatch, WindowSampler, batch_to, masked_mean, WarmupAdamLearner
from lsp_core.training.vae_trainer import _progress


@dataclass(frozen=True)
class PriorTrainConfig:
    """Prior optimisation (Section 2.2, App. C.2)."""

    window: int = 64  # App. C.2: "windowed trajectories of length 64"
    batch_size: int = 32  # App. C.2: "mini-batches of 32"
    lr: float = 3e-4  # App. C.2: "Optimization settings match VAE training"
    warmup_steps: int = 100  # App. C.2: warm-up over 100 updates
    steps: int = 1_000_000  # App. C.2: "1M gradient steps"
    entropy_weight: float = 0.2  # Section 2.2 epsilon / App. C.2 "a factor of 0.2"
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 500
    precision: str = "fp32"  # "bf16": the prior's network under bf16 autocast, the mixture loss fp32 (docs/CONTRACTS.md)
    device: str = "cpu"  # torch device of the model and batches ("cpu" or "cuda")

    def __post_init__(self) -> None:
        from lsp_core.hardware import check_precision

        check_precision("PriorTrainConfig.precision", self.precision)
        for name in ("window", "batch_size", "steps", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"PriorTrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.entropy_weight < 0:
            raise ValueError(f"PriorTrainConfig: lr must be > 0 and entropy_weight >= 0 "
                             f"(got {self.lr}, {self.entropy_weight})")


def prior_batch_loss(model: SequencePrior, batch: WindowBatch, entropy_weight: float,
                     generator: torch.Generator | None = None, sample_inputs: bool = True, autocast=contextlib.nullcontext):
    """L_Prior of one batch (``mu``, ``std`` [B,W,D] pre-tanh, mask [B,W]) -> (loss, metrics as device tensors);
    the network runs under ``autocast()`` (bf16 training), the mixture likelihood and entropy in fp32."""
    mu, std = batch.data["mu"], batch.data["std"]
    targets = torch.tanh(mu)
    if sample_inputs:
        inputs = torch.tanh(mu + std * torch.randn(mu.shape, generator=generator, device=mu.device))
    else:
        inputs = targets
    with autocast():
        mix = model.next_step_mixture(inputs)
    mix = gmm.Mixture(*(t.float() for t in mix))
    nll = masked_mean(-gmm.squashed_log_prob(mix, targets), batch.mask)
    entropy = masked_mean(gmm.entropy_estimate(mix, generator), batch.mask)
    loss = nll - entropy_weight * entropy
    return loss, {"prior/loss": loss.detach(), "prior/nll": nll.detach(), "prior/entropy": entropy.detach()}


@torch.no_grad()
def heldout_nll(model: SequencePrior, batches: list[WindowBatch]) -> float:
    """Mean negative log-likelihood per step of the posterior-mean latents tanh(mu) of held-out windows."""
    model.eval()
    total, count = 0.0, 0.0
    device = next(model.parameters()).device
    for batch in batches:
        batch = batch_to(batch, device)
        z = torch.tanh(batch.data["mu"])
        nll = -model.log_prob(z)
        total += (nll * batch.mask).sum().item()
        count += batch.mask.sum().item()
    return total / max(count, 1.0)


class PriorLearner(WarmupAdamLearner):
    """Adam updates of a sequence prior; ``step(batch) -> metrics``. No files, no logging."""

    def __init__(self, model: SequencePrior, kind: str, cfg: PriorTrainConfig) -> None:
        super().__init__(model, cfg.lr, cfg.warmup_steps, cfg.seed + 2, cfg.device, cfg.precision, cfg.log_every)
        self.kind, self.cfg = kind, cfg

    def step(self, batch: WindowBatch) -> dict:
        """One update; metrics as device tensors (read them with lsp_core.hardware.floats)."""
        self.model.train()
        batch = batch_to(batch, self.device)
        loss, metrics = prior_batch_loss(self.model, batch, self.cfg.entropy_weight, self.generator,
                                         autocast=self.autocast)
        self.update(loss, "prior", batch)
        return metrics

    def state_dict(self) -> dict:
        return {**prior_checkpoint(self.model, self.kind), **self.training_state()}


def latent_clips(store, split: str, latent_dim: int) -> dict[str, dict]:
    """{clip_id: {"mu", "std"}} of a split; refuses latents whose size differs from the prior's."""
    out = {}
    for cid in store.ids(split=split):
        mu, std = store.latents(cid)
        if mu.shape[-1] != latent_dim:
            raise ValueError(f"encoded latents of clip {cid!r} have size {mu.shape[-1]}, but the prior config has "
                             f"latent size {latent_dim}")
        out[cid] = {"mu": mu, "std": std}
    return out


def train_prior(run_dir: str | Path, store, kind: str, model_cfg, cfg: PriorTrainConfig, name: str = "prior",
                progress: bool = True, log=print) -> dict:
    """Train (or resume) prior ``<run_dir>/<name>.pt`` on the store's encoded train latents."""
    from dataclasses import asdict

    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    cfg_dict = {k: v for k, v in asdict(model_cfg).items() if k != "head"}
    learner = PriorLearner(prior_from_config(kind, cfg_dict), kind, cfg)
    sampler = WindowSampler(latent_clips(store, "train", model_cfg.latent_dim), cfg.window, cfg.batch_size, cfg.seed)
    valid = latent_clips(store, "valid", model_cfg.latent_dim)
    valid_batches = WindowSampler(valid, cfg.window, 64).fixed_windows() if valid else []
    ckpt_path = run_dir / f"{name}.pt"
    if ckpt_path.exists():
        state = load_torch(ckpt_path)
        if state["kind"] != kind or state["config"] != cfg_dict:
            raise ValueError(f"prior checkpoint {ckpt_path} is a {state['kind']} with config {state['config']}, "
                             f"but this run asks for a {kind} with config {cfg_dict}")
        learner.load_state_dict(state)
        sampler.load_state_dict(state["sampler"])
        log(f"resuming {name} from {ckpt_path} at step {learner.num_steps}")
    writer = MetricsWriter(run_dir / "metrics.jsonl")
    bar = _progress(cfg.steps, learner.num_steps, f"train {name}", progress)
    start, last, first = time.time(), {}, learner.num_steps
    try:
        while learner.num_steps < cfg.steps:
            metrics = learner.step(sampler.sample())
            bar.update(1)
            step = learner.num_steps
            if step % cfg.log_every == 0 or step == cfg.steps:
                metrics = floats(metrics)  # the only host read of the training metrics
                if valid_batches and (step % (cfg.log_every * 4) == 0 or step == cfg.steps):
                    metrics["prior_valid/nll"] = heldout_nll(learner.model, valid_batches)
                metrics = {f"{name}/{k.split('/', 1)[1]}" if not k.startswith("prior_valid") else
                           f"{name}_valid/nll": v for k, v in metrics.items()}
                metrics.update({"step": step, "time/elapsed_s": time.time() - start})
                writer.write(metrics)
                bar.set_postfix(nll=f"{metrics[f'{name}/nll']:.2f}")
                if not progress and f"{name}_valid/nll" in metrics:
                    log(f"{name} step {step}/{cfg.steps}: nll {metrics[f'{name}/nll']:.2f}, held-out nll "
                        f"{metrics[f'{name}_valid/nll']:.2f}, {(step - first) / max(time.time() - start, 1e-9):.1f} steps/s")
                last = metrics
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                learner.check_finite_weights()
                save_torch(ckpt_path, {**learner.state_dict(), "sampler": sampler.state_dict()})
    finally:
        bar.close()
        writer.close()
    return {"steps": learner.num_steps, "train_seconds": round(time.time() - start, 1), **last}
