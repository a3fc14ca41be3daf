"""Training the convolutional VAE (paper Section 2.2, App. C.1).

Loss per window: the App. C.1 kinematic reconstruction loss (:mod:`lsp_core.training.vae_loss`, per frame, in
``recon_form``) plus ``kl_weight`` x KL(q(u|x) || N(0, 1)) per frame, averaged over frames. The paper only says
"the KL term is weighted with a factor of 0.2" (App. C.1) and does not spell out the reductions; the defaults are
the balance of the authors' released VAE: element means in the pose distances (``recon_form="element_mean"``, the
CoMic form of the reward) and the KL as a mean over the 32 latent elements (``kl_reduction="mean"``). The
``body_sum`` / ``sum`` pair is what lsp trained before (per unit of mean element error it weighs the KL about 10x
stronger, and left 6 of 32 dims active on the tiny preset; docs/results.md); both stay selectable for ablation
(docs/CONTRACTS.md writes the equations out). Adam 3e-4 with a
100-update linear warm-up, windows of 256 frames, batches of 128, 100k updates (paper values; the
``tiny`` preset shrinks window, batch and updates only). :class:`VAELearner` is handed batches and
returns metrics; :func:`train_vae` owns the run directory (config, atomic checkpoints, metrics,
resume, progress).

Two joint errors are reported, named by their root: ``joint_error_decoded_root_cm`` integrates the decoded root
X/Y velocities from each window's start (what the loss sees), ``joint_error_ref_root_cm`` puts the reference
root X/Y path under the decoded pose (what ``lsp eval vae`` calls the pose error).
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
    # KL per frame over latent dims: "mean" (default: the authors' released VAE) or "sum" (the ELBO's KL of the
    # factorised posterior, Sec. 2.2; 32 x stronger per nat); App. C.1 does not state the reduction
    kl_reduction: str = "mean"
    # pose distances of the reconstruction loss (vae_loss.RECON_FORMS): "element_mean" (default; the CoMic form
    # and the released VAE's) or "body_sum" (lsp's earlier sums over xyz / 6D per body, full-angle r_bq)
    recon_form: str = "element_mean"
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
        if self.recon_form not in vae_loss.RECON_FORMS:
            raise ValueError(f"VAETrainConfig.recon_form must be one of {vae_loss.RECON_FORMS}, got {self.recon_form!r}")
        if self.kl_reduction not in KL_REDUCTIONS:
            raise ValueError(f"VAETrainConfig.kl_reduction must be one of {KL_REDUCTIONS}, got {self.kl_reduction!r}")
        if self.lr <= 0 or self.kl_weight < 0 or self.warmup_steps < 0:
            raise ValueError(f"VAETrainConfig: lr must be > 0 and kl_weight, warmup_steps >= 0 (got {self.lr}, "
                             f"{self.kl_weight}, {self.warmup_steps})")


def _with_reference_xy(features: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``features`` with the root X/Y velocity columns of ``reference`` (the reference root path)."""
    from lsp_core.body import features as feats

    return torch.cat([reference[..., feats.ROOT_VEL], features[..., feats.ROOT_VEL.stop:]], dim=-1)


def recon_terms_of_features(recon: torch.Tensor, x: torch.Tensor, form: str = "element_mean"):
    """App. C.1 terms of decoded features ``recon`` against reference features ``x`` [B,T,F], and the decoded and
    reference world positions (root X/Y integrated from the window start)."""
    pos, rot = vae_loss.pose_from_features(recon)
    with torch.no_grad():
        ref_pos, ref_rot = vae_loss.pose_from_features(x)
    terms = vae_loss.reconstruction_terms(pos, rot, ref_pos, ref_rot, form=form, six=vae_loss.rotation_columns(recon),
                                          ref_six=vae_loss.rotation_columns(x))
    return terms, pos, ref_pos


def vae_batch_loss(model: VAE, batch: WindowBatch, kl_weight: float, generator: torch.Generator | None = None,
                   autocast=contextlib.nullcontext, kl_reduction: str = "mean", recon_form: str = "element_mean"):
    """Loss and metrics of one batch (``batch.data['x']`` features [B,W,F], mask [B,W]): masked frame means of the
    reconstruction loss and of ``kl_weight`` x the per-frame KL (:func:`kl_per_frame` with ``kl_reduction``); the
    model's forward pass runs under ``autocast()`` (bf16 training), the kinematic loss in fp32. Metrics are device
    tensors."""
    x, mask = batch.data["x"], batch.mask
    with autocast():
        recon, mu, std = model(x, generator)
    recon, mu, std = recon.float(), mu.float(), std.float()
    terms, pos, ref_pos = recon_terms_of_features(recon, x, recon_form)
    recons = masked_mean(terms["loss"], mask)
    kl = masked_mean(kl_per_frame(mu, std, kl_reduction), mask)
    loss = recons + kl_weight * kl
    metrics = {"vae/loss": loss.detach(), "vae/recons": recons.detach(), "vae/kl": kl.detach(),
               "vae/kl_per_frame": masked_mean(kl_per_frame(mu, std, "sum"), mask).detach(),
               "vae/joint_error_decoded_root_cm":
                   100 * masked_mean(vae_loss.joint_position_error(pos, ref_pos), mask).detach()}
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
                                       self.cfg.kl_reduction, self.cfg.recon_form)
        self.update(loss, "VAE", batch)
        return metrics

    def state_dict(self) -> dict:
        return {**vae_checkpoint(self.model), **self.training_state()}


ACTIVE_DIM_NATS = 0.01  # a latent dim is active when its mean KL on held-out windows exceeds this (nats per frame)


@torch.no_grad()
def evaluate_vae_windows(model: VAE, batches: list[WindowBatch], kl_weight: float,
                         kl_reduction: str = "mean", recon_form: str = "element_mean") -> dict[str, float]:
    """Held-out figures over fixed windows (posterior means, no sampling noise): loss, both joint errors (decoded
    and reference root), the KL per frame summed over dims (nats), the number of active dims
    (mean KL > ``ACTIVE_DIM_NATS``) and the mean |tanh mu|."""
    model.eval()
    totals: dict[str, float] = {}
    count = 0.0
    kl_dims = abs_latent = None
    device = next(model.parameters()).device
    for batch in batches:
        batch = batch_to(batch, device)
        x, mask = batch.data["x"], batch.mask
        mu, std = model.encode(x)
        recon = model.decode(torch.tanh(mu))
        terms, pos, ref_pos = recon_terms_of_features(recon, x, recon_form)
        ref_root_pos, _ = vae_loss.pose_from_features(_with_reference_xy(recon, x))
        frames = mask.sum().item()
        kl = kl_to_standard_normal(mu, std)                              # [B,T,D]
        dims = (kl * mask[..., None]).sum((0, 1))
        kl_dims = dims if kl_dims is None else kl_dims + dims
        absz = (torch.tanh(mu).abs() * mask[..., None]).sum().item()
        abs_latent = absz if abs_latent is None else abs_latent + absz
        values = {"recons": masked_mean(terms["loss"], mask).item(),
                  "joint_error_decoded_root_cm": 100 * masked_mean(vae_loss.joint_position_error(pos, ref_pos), mask).item(),
                  "joint_error_ref_root_cm":
                      100 * masked_mean(vae_loss.joint_position_error(ref_root_pos, ref_pos), mask).item(),
                  "kl_per_frame": masked_mean(kl.sum(-1), mask).item()}
        values["loss"] = values["recons"] + kl_weight * masked_mean(kl_per_frame(mu, std, kl_reduction), mask).item()
        for key, value in values.items():
            totals[key] = totals.get(key, 0.0) + value * frames
        count += frames
    out = {f"vae_valid/{k}": v / max(count, 1.0) for k, v in totals.items()}
    if kl_dims is not None:
        out["vae_valid/active_dims"] = int((kl_dims / max(count, 1.0) > ACTIVE_DIM_NATS).sum().item())
        out["vae_valid/mean_abs_latent"] = abs_latent / max(count, 1.0) / kl_dims.numel()
    return out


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
                    metrics.update(evaluate_vae_windows(learner.model, valid_batches, cfg.kl_weight, cfg.kl_reduction,
                                                        cfg.recon_form))
                metrics.update({"step": step, "time/elapsed_s": time.time() - start})
                writer.write(metrics)
                bar.set_postfix(loss=f"{metrics['vae/loss']:.3f}",
                                err_decoded_root_cm=f"{metrics['vae/joint_error_decoded_root_cm']:.1f}",
                                kl=f"{metrics['vae/kl_per_frame']:.2f}")
                if not progress and "vae_valid/loss" in metrics:
                    rate = (step - first) / max(time.time() - start, 1e-9)
                    log(f"vae step {step}/{cfg.steps}: loss {metrics['vae/loss']:.3f}, held-out joint error "
                        f"{metrics['vae_valid/joint_error_ref_root_cm']:.1f} cm (reference root), "
                        f"{metrics['vae_valid/joint_error_decoded_root_cm']:.1f} cm (decoded root), KL "
                        f"{metrics['vae_valid/kl_per_frame']:.2f} nats/frame, {metrics['vae_valid/active_dims']} "
                        f"active dims, {rate:.1f} steps/s")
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
