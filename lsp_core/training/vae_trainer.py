"""Training the convolutional VAE (paper Section 2.2, App. C.1).

Loss per window: the App. C.1 kinematic reconstruction loss (:mod:`lsp_core.training.vae_loss`, per frame) plus
``kl_weight`` x KL(q(u|x) || N(0, 1)) per frame, averaged over frames. The KL of the factorised posterior of a
frame is the *sum* over its latent dimensions (the ELBO's D_KL, Sec. 2.2); the paper only says "the KL term is
weighted with a factor of 0.2" (App. C.1) and does not spell out the reduction, so ``kl_reduction`` makes it a
config choice: "sum" (default, the ELBO's reading) or "mean" over the 32 dimensions (32 x weaker per nat; what
this code did before). Adam 3e-4 with a
100-update linear warm-up, windows of 256 frames, batches of 128, 100k updates (paper values; the
``tiny`` preset shrinks window, batch and updates only). :class:`VAELearner` is handed batches and
returns metrics; :func:`train_vae` owns the run directory (config, atomic checkpoints, metrics,
resume, progress).
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from lsp_core.hardware import floats
from lsp_core.models.vae import VAE, VAEConfig, check_vae_checkpoint, kl_to_standard_normal, vae_checkpoint
from lsp_core.runio import MetricsWriter, load_torch, save_torch
from lsp_core.training import vae_loss
from lsp_core.training.data import (TrainingDiverged, WindowBatch, WindowSampler, batch_to, masked_mean,  # noqa: F401
                                    WarmupAdamLearner)


KL_REDUCTIONS = ("sum", "mean")


def kl_per_frame(mu: torch.Tensor, std: torch.Tensor, reduction: str = "sum") -> torch.Tensor:
    """KL(q(u|x) || N(0, 1)) of each frame [..., D] -> [...]: summed (the ELBO) or averaged over the D latent dims."""
    kl = kl_to_standard_normal(mu, std)
    if reduction == "sum":
        return kl.sum(-1)
    if reduction == "mean":
        return kl.mean(-1)
    raise ValueError(f"KL reduction must be one of {KL_REDUCTIONS}, got {reduction!r}")


@dataclass(frozen=True)
class VAETrainConfig:
    """VAE optimisation (App. C.1)."""

    kl_weight: float = 0.2  # App. C.1: "The KL term is weighted with a factor of 0.2"
    # KL per frame over latent dims: "sum" (the ELBO's KL of the factorised posterior, Sec. 2.2; default) or "mean"
    # (32 x weaker per nat); App. C.1 does not state the reduction
    kl_reduction: str = "sum"
    window: int = 256  # App. C.1: "window length of 256"
    batch_size: int = 128  # App. C.1: "mini-batches of 128 trajectories"
    lr: float = 3e-4  # App. C.1: Adam, learning rate 0.0003
    warmup_steps: int = 100  # App. C.1: "linear warmup over 100 updates"
    steps: int = 100_000  # App. C.1: "100000 gradient steps"
    seed: int = 0
    log_every: int = 50  # metrics line every N updates
    checkpoint_every: int = 500  # atomic checkpoint every N updates (and at the end)
    precision: str = "fp32"  # "bf16": encoder/decoder under bf16 autocast, losses fp32 (docs/CONTRACTS.md)
    device: str = "cpu"  # torch device of the model and batches ("cpu" or "cuda")

    def __post_init__(self) -> None:
        from lsp_core.hardware import check_precision

        check_precision("VAETrainConfig.precision", self.precision)
        for name in ("window", "batch_size", "steps", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"VAETrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.kl_reduction not in KL_REDUCTIONS:
            raise ValueError(f"VAETrainConfig.kl_reduction must be one of {KL_REDUCTIONS}, got {self.kl_reduction!r}")
        if self.lr <= 0 or self.kl_weight < 0 or self.warmup_steps < 0:
            raise ValueError(f"VAETrainConfig: lr must be > 0 and kl_weight, warmup_steps >= 0 (got {self.lr}, "
                             f"{self.kl_weight}, {self.warmup_steps})")


def vae_batch_loss(model: VAE, batch: WindowBatch, kl_weight: float, generator: torch.Generator | None = None,
                   autocast=contextlib.nullcontext, kl_reduction: str = "sum"):
    """Loss and metrics of one batch (``batch.data['x']`` features [B,W,F], mask [B,W]): masked frame means of the
    reconstruction loss and of ``kl_weight`` x the per-frame KL (:func:`kl_per_frame` with ``kl_reduction``); the
    model's forward pass runs under ``autocast()`` (bf16 training), the kinematic loss in fp32. Metrics are device
    tensors."""
    x, mask = batch.data["x"], batch.mask
    with autocast():
        recon, mu, std = model(x, generator)
    recon, mu, std = recon.float(), mu.float(), std.float()
    pos, rot = vae_loss.pose_from_features(recon)
    with torch.no_grad():
        ref_pos, ref_rot = vae_loss.pose_from_features(x)
    terms = vae_loss.reconstruction_terms(pos, rot, ref_pos, ref_rot)
    recons = masked_mean(terms["loss"], mask)
    kl = masked_mean(kl_per_frame(mu, std, kl_reduction), mask)
    loss = recons + kl_weight * kl
    metrics = {"vae/loss": loss.detach(), "vae/recons": recons.detach(), "vae/kl": kl.detach(),
               "vae/joint_error_cm": 100 * masked_mean(vae_loss.joint_position_error(pos, ref_pos), mask).detach()}
    for key in ("d_jpos", "r_bq", "r_app"):
        metrics[f"vae/{key}"] = masked_mean(terms[key], mask).detach()
    return loss, metrics


class VAELearner(WarmupAdamLearner):
    """Adam updates of a VAE; ``step(batch) -> metrics``. Never logs, never touches files."""

    def __init__(self, model: VAE, cfg: VAETrainConfig) -> None:
        super().__init__(model, cfg.lr, cfg.warmup_steps, cfg.seed + 1, cfg.device, cfg.precision, cfg.log_every)
        self.cfg = cfg

    def step(self, batch: WindowBatch) -> dict:
        """One update; metrics as device tensors (read them with lsp_core.hardware.floats)."""
        self.model.train()
        batch = batch_to(batch, self.device)
        loss, metrics = vae_batch_loss(self.model, batch, self.cfg.kl_weight, self.generator, self.autocast,
                                       self.cfg.kl_reduction)
        self.update(loss, "VAE", batch)
        return metrics

    def state_dict(self) -> dict:
        return {**vae_checkpoint(self.model), **self.training_state()}


@torch.no_grad()
def evaluate_vae_windows(model: VAE, batches: list[WindowBatch], kl_weight: float,
                         kl_reduction: str = "sum") -> dict[str, float]:
    """Mean loss and joint error over fixed held-out windows (posterior means, no sampling noise)."""
    model.eval()
    totals: dict[str, float] = {}
    count = 0.0
    device = next(model.parameters()).device
    for batch in batches:
        batch = batch_to(batch, device)
        mu, std = model.encode(batch.data["x"])
        pos, rot = vae_loss.pose_from_features(model.decode(torch.tanh(mu)))
        ref_pos, ref_rot = vae_loss.pose_from_features(batch.data["x"])
        frames = batch.mask.sum().item()
        recons = masked_mean(vae_loss.reconstruction_terms(pos, rot, ref_pos, ref_rot)["loss"], batch.mask).item()
        err = masked_mean(vae_loss.joint_position_error(pos, ref_pos), batch.mask).item()
        kl = masked_mean(kl_per_frame(mu, std, kl_reduction), batch.mask).item()
        for key, value in (("recons", recons), ("joint_error_cm", 100 * err), ("loss", recons + kl_weight * kl)):
            totals[key] = totals.get(key, 0.0) + value * frames
        count += frames
    return {f"vae_valid/{k}": v / max(count, 1.0) for k, v in totals.items()}


def feature_clips(store, split: str) -> dict[str, dict]:
    return {cid: {"x": store.features(cid)} for cid in store.ids(split=split)}


def train_vae(run_dir: str | Path, store, model_cfg: VAEConfig, cfg: VAETrainConfig, progress: bool = True,
              log=print) -> dict:
    """Train (or resume) the VAE of ``run_dir`` on ``store``'s train split; returns a summary dict."""
    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    mean, std = store.feature_stats
    if len(mean) != model_cfg.num_features:
        raise ValueError(f"the store's features have {len(mean)} columns, but the VAE config expects {model_cfg.num_features}")
    learner = VAELearner(VAE(model_cfg, mean, std), cfg)
    sampler = WindowSampler(feature_clips(store, "train"), cfg.window, cfg.batch_size, cfg.seed)
    valid = store.ids(split="valid")
    valid_batches = WindowSampler(feature_clips(store, "valid"), cfg.window, cfg.batch_size).fixed_windows() if valid else []
    ckpt_path = run_dir / "vae.pt"
    if ckpt_path.exists():
        state = load_torch(ckpt_path)
        check_vae_checkpoint(state, str(ckpt_path), model_cfg.latent_dim, model_cfg.num_features)
        if state["config"] != asdict(model_cfg):
            raise ValueError(f"VAE checkpoint {ckpt_path} has config {state['config']}, "
                             f"but this run asks for {asdict(model_cfg)}")
        learner.load_state_dict(state)
        sampler.load_state_dict(state["sampler"])
        log(f"resuming VAE from {ckpt_path} at step {learner.num_steps}")
    return _vae_loop(run_dir, learner, sampler, valid_batches, cfg, progress, log)


def _vae_loop(run_dir: Path, learner: VAELearner, sampler: WindowSampler, valid_batches, cfg: VAETrainConfig,
              progress: bool, log) -> dict:
    writer = MetricsWriter(run_dir / "metrics.jsonl")
    bar = _progress(cfg.steps, learner.num_steps, "train vae", progress)
    start, last, first = time.time(), {}, learner.num_steps

    def checkpoint():
        learner.check_finite_weights()
        save_torch(run_dir / "vae.pt", {**learner.state_dict(), "sampler": sampler.state_dict()})

    try:
        while learner.num_steps < cfg.steps:
            metrics = learner.step(sampler.sample())
            bar.update(1)
            step = learner.num_steps
            if step % cfg.log_every == 0 or step == cfg.steps:
                metrics = floats(metrics)  # the only host read of the training metrics
                if valid_batches and (step % (cfg.log_every * 4) == 0 or step == cfg.steps):
                    metrics.update(evaluate_vae_windows(learner.model, valid_batches, cfg.kl_weight, cfg.kl_reduction))
                metrics.update({"step": step, "time/elapsed_s": time.time() - start})
                writer.write(metrics)
                bar.set_postfix(loss=f"{metrics['vae/loss']:.3f}", err_cm=f"{metrics['vae/joint_error_cm']:.1f}")
                if not progress and "vae_valid/loss" in metrics:
                    rate = (step - first) / max(time.time() - start, 1e-9)
                    log(f"vae step {step}/{cfg.steps}: loss {metrics['vae/loss']:.3f}, held-out joint error "
                        f"{metrics['vae_valid/joint_error_cm']:.1f} cm, {rate:.1f} steps/s")
                last = metrics
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                checkpoint()
    finally:
        bar.close()
        writer.close()
    return {"steps": learner.num_steps, "train_seconds": round(time.time() - start, 1), **last}


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", disable=not enabled, mininterval=2.0)
