"""Commands for the demonstration models (paper Section 2.2, App. C.1, C.2):

``lsp train vae``, ``lsp encode``, ``lsp train prior``, ``lsp eval vae``, ``lsp eval prior``, and the
``lsp demo`` steps that train the tiny VAE and prior, encode, evaluate and draw the plots.

A run directory holds ``config.json`` (sections ``vae``, ``vae_train``, ``prior``, ``prior_train``),
``vae.pt``, ``prior.pt`` (+ ``gaussian_prior.pt``, ``lstm_prior.pt`` from ``lsp eval prior``),
``metrics.jsonl`` and ``plots/*.png``. Re-running a command resumes; flags override saved values.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from services.cli.common import STAGE_PRESETS, add_data_flag, add_preset_flag, demo_budget, print_json, resolve_data

SECTIONS = {"vae": "VAEConfig", "vae_train": "VAETrainConfig", "prior": "TransformerPriorConfig",
            "prior_train": "PriorTrainConfig"}
TRAIN_FLAGS = {"steps": "steps", "batch": "batch_size", "window": "window", "lr": "lr", "seed": "seed",
               "precision": "precision", "device": "device"}


def _add_train_flags(parser, preset: bool = True) -> None:
    if preset:
        add_preset_flag(parser, None, "value set (default: the run's saved preset, else paper)", STAGE_PRESETS["models"],
                        "the VAE and prior")
    parser.add_argument("--steps", type=int, default=None, help="number of updates (default: the preset's)")
    parser.add_argument("--batch", type=int, default=None, help="mini-batch size (default: the preset's)")
    parser.add_argument("--window", type=int, default=None, help="window length in frames (default: the preset's)")
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: the preset's)")
    parser.add_argument("--seed", type=int, default=None, help="initialisation and batch sampling (default: the preset's)")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                        help="fp32, or bf16 autocast for the network's forward pass (default: saved, else fp32)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None, help="torch device (default: saved, else cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def _configs(run_dir: Path, preset_name: str | None, args=None, sections=("vae", "vae_train", "prior", "prior_train")):
    """Typed configs: preset (or the run's saved preset), then saved sections, then command-line flags."""
    from lsp_core.runio import read_json
    from lsp_core.training.presets import get_preset

    saved = read_json(run_dir / "config.json") if (run_dir / "config.json").exists() else {}
    preset = get_preset(preset_name or saved.get("preset", "paper"))
    out = {}
    for section in sections:
        cfg = getattr(preset, section)
        if section in saved and preset_name in (None, saved.get("preset")):
            fields = {f.name for f in dataclasses.fields(cfg) if f.init}
            cfg = dataclasses.replace(cfg, **{k: v for k, v in saved[section].items() if k in fields})
        if args is not None and section.endswith("_train"):
            flags = {TRAIN_FLAGS[k]: getattr(args, k) for k in TRAIN_FLAGS if getattr(args, k, None) is not None}
            cfg = dataclasses.replace(cfg, **flags)
        out[section] = cfg
    return preset_name or saved.get("preset", "paper"), out


def _save_config(run_dir: Path, preset: str, data: Path, configs: dict) -> None:
    from lsp_core.runio import config_to_dict, read_json, write_json

    saved = read_json(run_dir / "config.json") if (run_dir / "config.json").exists() else {}
    saved.update({"preset": preset, "data": str(Path(data).resolve())})
    for name, cfg in configs.items():
        saved[name] = {k: v for k, v in config_to_dict(cfg).items() if k != "head"}
    write_json(run_dir / "config.json", saved)


def _store(args):
    from lsp_core.mocap import ClipStore

    return ClipStore(resolve_data(args.data))


def _threads():
    """Torch intra-op threads: $LSP_THREADS, default 1 (the 2-core machines are shared; measured: 2 threads
    under contention ran the tiny VAE about 20x slower than 1: 4.7 vs 0.2 s per update)."""
    import os

    import torch

    torch.set_num_threads(max(1, int(os.environ.get("LSP_THREADS", "1"))))


def cmd_train_vae(args) -> int:
    from lsp_core.training.vae_trainer import train_vae

    _threads()
    from lsp_core.runio import new_run_dir

    run_dir = Path(args.run_dir)
    store = _store(args)
    store.verify()                          # a damaged clip file fails here, before the run directory exists
    with new_run_dir(run_dir):
        preset, cfgs = _configs(run_dir, args.preset, args, ("vae", "vae_train"))
        _save_config(run_dir, preset, store.path, cfgs)
        summary = train_vae(run_dir, store, cfgs["vae"], cfgs["vae_train"], progress=not args.no_progress, log=_err)
    print_json({"run": str(run_dir), "preset": preset, **summary})
    return 0


def cmd_encode(args) -> int:
    from lsp_core.models.vae import load_vae
    from lsp_core.training.encode import encode_store

    _threads()
    store = _store(args)
    meta = encode_store(load_vae(args.run_dir), store, args.run_dir, progress=not args.no_progress)
    print_json({"latents": str(store.with_latents(args.run_dir).latents_dir), **meta})
    return 0


def cmd_train_prior(args) -> int:
    from lsp_core.training.prior_trainer import train_prior

    _threads()
    run_dir = Path(args.run_dir)
    store = _latents_store(args, run_dir)
    preset, cfgs = _configs(run_dir, args.preset, args, ("prior", "prior_train"))
    model_cfg = _prior_model_config(run_dir, cfgs["prior"], args.kind, args.components)
    _save_config(run_dir, preset, store.path, cfgs)
    name = args.name or {"transformer": "prior", "lstm": "lstm_prior"}[args.kind]
    summary = train_prior(run_dir, store, args.kind, model_cfg, cfgs["prior_train"], name=name,
                          progress=not args.no_progress, log=_err)
    print_json({"run": str(run_dir), "preset": preset, "checkpoint": str(run_dir / f"{name}.pt"), **summary})
    return 0


def _latents_store(args, run_dir: Path):
    """The store reading the latents of the VAE run ``run_dir``; refuses latents of another store or VAE checkpoint."""
    store = _store(args).with_latents(run_dir)
    store.latents_meta(run_dir)
    return store


def _prior_model_config(run_dir: Path, cfg, kind: str, components: int | None):
    """The prior's model config, its latent size taken from the run's VAE (refused if they differ)."""
    from lsp_core.runio import read_json
    from lsp_core.training.presets import Preset

    saved = read_json(run_dir / "config.json") if (run_dir / "config.json").exists() else {}
    vae_latent = saved.get("vae", {}).get("latent_dim")
    if vae_latent is not None and vae_latent != cfg.latent_dim:
        raise SystemExit(f"the prior config has latent size {cfg.latent_dim}, but the VAE of {run_dir} has {vae_latent}")
    if components is not None:
        cfg = dataclasses.replace(cfg, num_components=components)
    if kind == "lstm":
        return Preset(None, None, cfg, None).lstm_prior()
    return cfg


def cmd_eval_vae(args) -> int:
    from lsp_core.models.vae import load_vae
    from lsp_core.training.eval import evaluate_vae
    from lsp_core.training.plots import plot_loss_curves, plot_reconstruction

    _threads()
    run_dir, store = Path(args.run_dir), _store(args)
    vae = load_vae(run_dir, expect_num_features=len(store.feature_stats[0]))
    _, cfgs = _configs(run_dir, None, None, ("vae_train",))
    result = evaluate_vae(vae, store, window=cfgs["vae_train"].window)
    clip = _showcase_clip(store)
    plots = [plot_reconstruction(vae, store, clip, run_dir / "plots" / "vae_reconstruction.png"),
             plot_loss_curves(run_dir, run_dir / "plots" / "loss_curves.png")]
    result.update({"run": str(run_dir), "plots": [str(p) for p in plots]})
    _emit(result, args.json)
    return 0


def cmd_eval_prior(args) -> int:
    import torch

    from lsp_core.models.prior import load_prior
    from lsp_core.models.vae import load_vae
    from lsp_core.training import eval as ev
    from lsp_core.training.plots import plot_loss_curves, plot_prior_samples
    from lsp_core.training.prior_trainer import heldout_nll, latent_clips, train_prior
    from lsp_core.training.data import WindowSampler

    _threads()
    run_dir = Path(args.run_dir)
    store = _latents_store(args, run_dir)
    preset, cfgs = _configs(run_dir, None, args, ("prior", "prior_train"))
    vae = load_vae(run_dir, expect_num_features=len(store.feature_stats[0]))
    source = Path(args.baselines_from) if args.baselines_from else run_dir
    baselines = {"gaussian_prior": ("transformer", dataclasses.replace(cfgs["prior"], num_components=1)),
                 "lstm_prior": ("lstm", _prior_model_config(run_dir, cfgs["prior"], "lstm", None))}
    for name, (kind, model_cfg) in baselines.items():
        ckpt = run_dir / f"{name}.pt"
        if args.baselines_from:
            continue  # given checkpoints are evaluated as they are
        if not ckpt.exists() or args.retrain_baselines or _unfinished(ckpt, cfgs["prior_train"].steps):
            _err(f"training baseline {name} ({kind}) with the run's prior budget ({cfgs['prior_train'].steps} updates)")
            train_prior(run_dir, store, kind, model_cfg, cfgs["prior_train"], name=name,
                        progress=not args.no_progress, log=_err)
    valid = latent_clips(store, "valid", vae.latent_dim) or latent_clips(store, "train", vae.latent_dim)
    windows = WindowSampler(valid, cfgs["prior_train"].window, 64).fixed_windows()
    result = {"run": str(run_dir), "preset": preset, "heldout_windows": sum(len(b.clip_ids) for b in windows)}
    priors = {}
    for key, name in (("gmm8", "prior"), ("gaussian", "gaussian_prior"), ("lstm", "lstm_prior")):
        priors[key] = load_prior(run_dir if key == "gmm8" else source, name, expect_latent_dim=vae.latent_dim)
        result[f"nll_{key}"] = heldout_nll(priors[key], windows)
    result["gmm8_beats_gaussian"] = result["nll_gmm8"] < result["nll_gaussian"]
    result.update(prior_budgets({"gmm8": run_dir / "prior.pt", "gaussian": source / "gaussian_prior.pt",
                                 "lstm": source / "lstm_prior.pt"}))
    _err(f"GMM-8 beats Gaussian: {result['gmm8_beats_gaussian']} (held-out NLL {result['nll_gmm8']:.3f} vs "
         f"{result['nll_gaussian']:.3f}); updates gmm8 / gaussian / lstm: {result['budget_updates']['gmm8']} / "
         f"{result['budget_updates']['gaussian']} / {result['budget_updates']['lstm']}"
         + ("" if result["equal_budgets"] else " (unequal budgets: the verdict compares models trained for different "
                                               "numbers of updates)"))
    with torch.no_grad():
        result.update(ev.evaluate_samples(priors["gmm8"], vae, store, num_samples=args.samples, seed=args.seed or 0))
    clip = _showcase_clip(store)
    plots = [plot_prior_samples(priors["gmm8"], vae, store, clip, run_dir / "plots" / "prior_samples.png"),
             plot_loss_curves(run_dir, run_dir / "plots" / "loss_curves.png")]
    result["plots"] = [str(p) for p in plots]
    _emit(result, args.json)
    return 0


def prior_budgets(checkpoints: dict) -> dict:
    """The number of updates each prior checkpoint was trained for (``num_steps``), printed beside the verdict so that
    a comparison of models trained for different budgets is visible: ``budget_updates`` and ``equal_budgets``."""
    from lsp_core.runio import load_torch

    steps = {key: int(load_torch(path).get("num_steps", 0)) for key, path in checkpoints.items()}
    return {"budget_updates": steps, "equal_budgets": len(set(steps.values())) == 1}


def _showcase_clip(store) -> str:
    """The held-out clip to draw: the longest turn if there is one, else the longest clip."""
    ids = store.ids(split="valid") or store.ids()
    turns = [c for c in ids if store.info(c).get("tag") == "turn"]
    return max(turns or ids, key=lambda c: store.info(c)["frames"])


def _unfinished(ckpt: Path, steps: int) -> bool:
    from lsp_core.runio import load_torch

    return int(load_torch(ckpt).get("num_steps", 0)) < steps


def _emit(result: dict, as_json: bool) -> None:
    if as_json:
        print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")


def _err(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _refusing(func):
    """Bad input (mismatched checkpoints, missing latents or data, diverged training) -> message, exit 2."""
    import functools

    @functools.wraps(func)
    def wrapper(args) -> int:
        from lsp_core.mocap import StoreError
        from lsp_core.training.vae_trainer import TrainingDiverged

        try:
            return func(args)
        except (ValueError, FileNotFoundError, StoreError, TrainingDiverged, KeyError) as exc:
            _err(f"lsp: error: {exc}")
            return 2

    return wrapper


def register(cli) -> None:
    p = cli.command("train", "vae", _refusing(cmd_train_vae), help="train the convolutional VAE (App. C.1)",
                    example="lsp train vae --preset tiny --data runs/data/mocap --run-dir runs/vae")
    add_data_flag(p, help="clip store directory (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--out", dest="run_dir", required=True, metavar="DIR", help="the run directory")
    _add_train_flags(p)
    p = cli.top("encode", _refusing(cmd_encode), help="write per-clip VAE latents (mu, std) into <run-dir>/latents",
                example="lsp encode --run-dir runs/vae --data runs/data/mocap")
    add_data_flag(p, help="clip store directory (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--run", dest="run_dir", required=True, metavar="DIR", help="VAE run directory")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p = cli.command("train", "prior", _refusing(cmd_train_prior), help="train the latent space prior (Section 2.2, App. C.2)",
                    example="lsp train prior --preset tiny --data runs/data/mocap --run-dir runs/vae")
    add_data_flag(p, help="clip store directory (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--run", dest="run_dir", required=True, metavar="DIR",
                   help="run directory of the VAE (latents encoded with `lsp encode`); the prior is written there")
    p.add_argument("--kind", choices=("transformer", "lstm"), default="transformer",
                   help="prior model (App. H: LSTM baseline)")
    p.add_argument("--components", type=int, default=None,
                   help="mixture components, 1 = single Gaussian (default: the preset's, 8)")
    p.add_argument("--name", default=None, help="checkpoint name (default: prior / lstm_prior by --kind)")
    _add_train_flags(p)
    p = cli.command("eval", "vae", _refusing(cmd_eval_vae), help="held-out joint error and root drift; plots",
                    example="lsp eval vae --run-dir runs/vae --data runs/data/mocap --json")
    add_data_flag(p, help="clip store directory (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--run", dest="run_dir", required=True, metavar="DIR", help="the VAE run directory")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p = cli.command("eval", "prior", _refusing(cmd_eval_prior),
                    help="held-out NLL of GMM-8 vs Gaussian vs LSTM; samples; plots",
                    example="lsp eval prior --run-dir runs/vae --data runs/data/mocap --samples 20 --json")
    add_data_flag(p, help="clip store directory (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--run", dest="run_dir", required=True, metavar="DIR",
                   help="the run directory with vae.pt and prior.pt")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    p.add_argument("--samples", type=int, default=100, help="number of sampled 10 s continuations")
    p.add_argument("--retrain-baselines", action="store_true", help="retrain the Gaussian and LSTM baselines")
    p.add_argument("--baselines-from", default=None,
                   help="directory with gaussian_prior.pt and lstm_prior.pt to evaluate instead of training them "
                   "(default: the run's own, trained when missing)")
    _add_train_flags(p, preset=False)


def _demo_data(args) -> str:
    """The clip store of the demo (left on ``args.store`` by the data step), else --data / $LSP_DATA."""
    return str(getattr(args, "store", None) or resolve_data(getattr(args, "data", None)))


def _run(argv: list[str]) -> None:
    from services.cli import main

    if main(argv) != 0:
        raise RuntimeError(f"`lsp {' '.join(argv)}` failed (see the message above)")


DEMO_VAE_STEPS, DEMO_PRIOR_STEPS = 800, 600  # below the tiny preset so each demo step stays well under 2 min


def _demo_vae(args, out_dir: Path) -> dict:
    data, run = _demo_data(args), out_dir / "models"
    _run(["train", "vae", "--preset", "tiny", "--data", data, "--run-dir", str(run),
          "--steps", str(demo_budget(args, DEMO_VAE_STEPS)),
          "--seed", str(getattr(args, "seed", 0)), "--no-progress"])
    _run(["encode", "--run-dir", str(run), "--data", data, "--no-progress"])
    args.models_run = str(run)
    return {"run": str(run), "vae": str(run / "vae.pt"), "latents": str(run.resolve() / "latents")}


def _demo_prior(args, out_dir: Path) -> dict:
    data, run = _demo_data(args), out_dir / "models"
    _run(["train", "prior", "--preset", "tiny", "--data", data, "--run-dir", str(run), "--steps",
          str(demo_budget(args, DEMO_PRIOR_STEPS)), "--seed", str(getattr(args, "seed", 0)), "--no-progress"])
    return {"prior": str(run / "prior.pt")}


def _demo_eval(args, out_dir: Path) -> dict:
    data, run = _demo_data(args), out_dir / "models"
    _run(["eval", "vae", "--run-dir", str(run), "--data", data, "--json"])
    _run(["eval", "prior", "--run-dir", str(run), "--data", data, "--json", "--samples", "20", "--steps",
          str(demo_budget(args, DEMO_PRIOR_STEPS)), "--seed", str(getattr(args, "seed", 0)), "--no-progress"])
    return {"plots": ", ".join(sorted(str(p) for p in (run / "plots").glob("*.png")))}


DEMO_STEPS = [(30, "train the tiny VAE and encode the clips", _demo_vae),
              (31, "train the tiny Transformer prior", _demo_prior),
              (32, "evaluate the tiny VAE and priors (GMM-8 vs Gaussian vs LSTM), draw plots", _demo_eval)]
