"""``lsp eval lowlevel``: pi_lo against controllers that need no learning on held-out clips (paper Sec. 2.3, Sec. 4)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from services.cli.common import add_data_flag, print_json


def register(cli) -> None:
    p = cli.command("eval", "lowlevel", cmd_eval_lowlevel,
                    help="zero action, the open-loop reference controller, the untrained and the trained pi_lo on the same "
                         "fixed starts of held-out clips, per tag (walk, run, jump, turn, all); PNG (Sec. 2.3, Sec. 4)",
                    example="lsp eval lowlevel --run-dir runs/lowlevel_cpu --data runs/data/mocap --curve --json")
    p.add_argument("--run-dir", required=True, metavar="DIR",
                   help="low-level run directory (checkpoints/learner_<version>.pt; version 0 is the untrained policy)")
    add_data_flag(p, help="clip store with latents (default: $LSP_DATA)")
    p.add_argument("--starts-per-tag", type=int, default=64, help="fixed starts per tag (default 64)")
    p.add_argument("--seed", type=int, default=12345, help="seed of the starts (default 12345)")
    p.add_argument("--max-steps", type=int, default=1000, help="episode cap in control steps (default 1000)")
    p.add_argument("--tags", default="walk,run,jump,turn", help="comma-separated tags (default walk,run,jump,turn)")
    p.add_argument("--split", default="valid", choices=["valid", "train", "all"], help="clip split (default valid)")
    p.add_argument("--latents", default="auto", choices=["auto", "yes", "no"],
                   help="feed the latents of --vae-run-dir to pi_lo (auto, the default: when it is given)")
    p.add_argument("--vae-run-dir", default=None, metavar="DIR",
                   help="VAE run whose latents (`lsp encode --run-dir DIR`) feed z_(t+k), as in training (default: none)")
    p.add_argument("--curve", action="store_true",
                   help="also score every kept checkpoint on --curve-tag (the PNG's curve over training time)")
    p.add_argument("--curve-tag", default="walk", help="tag of the curve (default walk)")
    p.add_argument("--curve-starts", type=int, default=32, help="starts per checkpoint on the curve (default 32)")
    p.add_argument("--prior-run-dir", default=None, metavar="DIR",
                   help="run holding the Transformer prior (prior.pt) on the VAE's latents for the Sec. 4 re-enactment of "
                        "prior samples (default: --vae-run-dir when it holds prior.pt; 'none': held-out arms only)")
    p.add_argument("--reenact-sequences", type=int, default=100,
                   help="re-enacted sequences per arm, Sec. 4 (default 100; 0: skip the re-enactment measure)")
    p.add_argument("--reenact-horizon", type=int, default=333,
                   help="re-enactment steps per sequence, capped by the held-out clip (default 333 = the paper's 10 s)")
    p.add_argument("--reenact-context", type=int, default=16,
                   help="demonstration latents that condition the prior before it samples (default 16)")
    p.add_argument("--horizon-episodes", type=int, default=64,
                   help="episodes of the prior-latent horizon: pi_lo from each held-out clip's end under prior-sampled "
                        "latents until it falls (default 64; 0: skip; needs --vae-run-dir and a prior)")
    p.add_argument("--horizon-steps", type=int, default=300,
                   help="cap of the prior-latent horizon's episodes in control steps (default 300 = 9 s)")
    p.add_argument("--continuations", default=None, metavar="FILE",
                   help="continuations of the prior-latent horizon (default: DIR/continuations.npz when the run was "
                        "trained --long-horizon, else sampled from the prior into DIR/eval_continuations.npz)")
    p.add_argument("--strip", default=None, metavar="PNG",
                   help="also write a PNG strip of the newest pi_lo beside its reference on the longest held-out "
                        "--curve-tag clip, from its first frame (MuJoCo offscreen; stick figures without OpenGL) "
                        "(default: none)")
    p.add_argument("--host-label", default=None,
                   help="the PNG title's host, as it is (e.g. '2-core CPU, quiet'; default: this host's core count)")
    p.add_argument("--out", default=None, help="report JSON path (default: DIR/eval_lowlevel.json)")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")


def cmd_eval_lowlevel(args) -> int:
    from lsp_core.lowlevel import evaluate
    from lsp_core.runio import write_json
    from services.cli.commands.data import open_store

    store = open_store(args.data)
    if args.latents == "no" or (args.latents == "auto" and not args.vae_run_dir):
        env_kwargs = {"use_latents": False}
    elif not args.vae_run_dir:
        raise SystemExit("lsp eval lowlevel: --latents yes needs --vae-run-dir VAE_RUN (the VAE whose latents feed z_(t+k))")
    else:
        env_kwargs = {"use_latents": True, "vae_run": str(Path(args.vae_run_dir).resolve())}
    try:
        cfg = evaluate.EvalConfig(split=args.split, starts_per_tag=args.starts_per_tag, seed=args.seed,
                                  max_steps=args.max_steps, tags=tuple(t for t in args.tags.split(",") if t))
        report = evaluate.evaluate_run(args.run_dir, store.path, cfg, env_kwargs)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"lsp eval lowlevel: {exc}") from None
    run_dir = Path(args.run_dir)
    curve = []
    if args.curve:
        curve_cfg = evaluate.EvalConfig(split=args.split, starts_per_tag=args.curve_starts, seed=args.seed,
                                        max_steps=args.max_steps, tags=(args.curve_tag,))
        curve = evaluate.checkpoint_curve(run_dir, store.path, curve_cfg, env_kwargs)
        report["curve"] = [{"version": r["version"], "minutes": round(r["minutes"], 2), **r[args.curve_tag]} for r in curve]
    if args.reenact_sequences > 0 and env_kwargs["use_latents"]:
        report.update(_reenact(args, store.path))
    if args.horizon_episodes > 0 and env_kwargs["use_latents"]:
        report["prior_latent_horizon"] = _horizon(args, store.path, env_kwargs)
    if args.strip:
        report["strip"] = _strip(args, store.path, env_kwargs)
    png = evaluate.plot_curves(report, curve, run_dir / "metrics.jsonl", run_dir / "plots" / "eval_lowlevel.png",
                               tag=args.curve_tag, label=args.host_label or f"{len(os.sched_getaffinity(0))}-core CPU")
    report["png"] = str(png)
    write_json(Path(args.out) if args.out else run_dir / "eval_lowlevel.json", report)
    if args.json:
        print_json(report)
    else:
        print(json.dumps(report, indent=2))
    return 0


def _reenact(args, store_path) -> dict:
    """The Sec. 4 re-enactment block (held-out latents, their decoding, prior samples) of the newest pi_lo."""
    from lsp_core.lowlevel import reenact

    vae_run = Path(args.vae_run_dir).resolve()
    prior_run = args.prior_run_dir
    if prior_run is None:
        prior_run = vae_run if (vae_run / "prior.pt").exists() else None
    elif prior_run == "none":
        prior_run = None
    try:
        cfg = reenact.ReenactConfig(sequences=args.reenact_sequences, horizon_steps=args.reenact_horizon,
                                    context_frames=args.reenact_context, seed=args.seed,
                                    split=args.split)
        return reenact.reenact_report(args.run_dir, store_path, vae_run, prior_run, cfg)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"lsp eval lowlevel: re-enactment (Sec. 4): {exc}") from None


def _horizon(args, store_path, env_kwargs: dict) -> dict:
    """pi_lo, its untrained version and the open-loop reference controller under prior-sampled latents from held-out
    contexts until a fall (lsp_core.lowlevel.horizon)."""
    from lsp_core.lowlevel import evaluate
    from lsp_core.lowlevel.horizon import HorizonConfig, PriorLatentHorizon
    from services.launch.lowlevel_runs import evaluation_continuations

    run_dir = Path(args.run_dir)
    try:
        if args.continuations:
            path = Path(args.continuations)
            if not path.exists():
                raise FileNotFoundError(f"--continuations {path}: no such file")
        else:
            vae_run = Path(args.vae_run_dir)
            prior_run = Path(args.prior_run_dir) if args.prior_run_dir not in (None, "none") else vae_run
            path = evaluation_continuations(run_dir, store_path, vae_run, prior_run, args.horizon_steps)
            if path is None:
                return {"skipped": f"no prior.pt in {prior_run} to sample continuations from"}
        cfg = HorizonConfig(episodes=args.horizon_episodes, horizon_steps=args.horizon_steps, seed=args.seed)
        horizon = PriorLatentHorizon(cfg, str(store_path), str(path), **env_kwargs)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"lsp eval lowlevel: prior-latent horizon: {exc}") from None
    found = evaluate._checkpoints(run_dir)
    policy, version = evaluate._policy(found[-1][1])
    untrained, _ = evaluate._policy(found[0][1])
    out = {"continuations": str(path), "policy_version": version,
           "policy": horizon.run(evaluate.policy_controller(policy)),
           "untrained": horizon.run(evaluate.policy_controller(untrained)),
           "reference_controller": horizon.run(evaluate.reference_controller)}
    return out


def _strip(args, store_path, env_kwargs: dict) -> dict:
    """The PNG of the newest pi_lo (top) beside its reference (bottom)."""
    from lsp_core.lowlevel import evaluate
    from lsp_core.lowlevel.strip import policy_strip

    found = evaluate._checkpoints(Path(args.run_dir))
    policy, version = evaluate._policy(found[-1][1])
    cfg = evaluate.EvalConfig(split=args.split, seed=args.seed, max_steps=args.max_steps, tags=(args.curve_tag,))
    try:
        return policy_strip(store_path, evaluate.policy_controller(policy), args.strip, cfg, env_kwargs,
                            tag=args.curve_tag, label=f"pi_lo v{version}")
    except ValueError as exc:
        raise SystemExit(f"lsp eval lowlevel --strip: {exc}") from None
