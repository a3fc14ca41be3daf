"""Transfer learning with the prior (paper Sec. 3): ``lsp serve prior``, ``lsp prior sample``, ``lsp train highlevel``,
``lsp compare``, ``lsp plan``, and the demo step (order 50); ``lsp bench prior`` is in prior_bench.py."""
from __future__ import annotations

import json
import time
from pathlib import Path

from lsp_core.highlevel.methods import METHOD_NAMES
from services.cli.common import STAGE_PRESETS, add_data_flag, add_preset_flag, add_sampler_flags, demo_budget, print_json


def register(cli) -> None:
    p = cli.top("compare", cmd_compare, help="train high-level methods side by side and plot their curves (App. C.4)",
                example="lsp compare --vae-run-dir runs/vae --task gototargets --methods none,explore --seeds 3 --preset tiny")
    _add_run_flags(p)
    p.add_argument("--methods", default="none,explore", help=f"comma-separated, from {', '.join(METHOD_NAMES)} (raw: "
                   "SAC on raw actions, physics low level only; default: none,explore)")
    p.add_argument("--seeds", type=int, default=3, help="number of seeds (--seed .. --seed + N-1)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--run-dir", "--out", dest="run_dir", default=None, metavar="DIR",
                   help="output folder for curves.json and the PNG (default: <vae-run-dir>/compare)")
    _add_budget_flags(p)

    p = cli.command("train", "highlevel", cmd_train_highlevel, help="train one high-level SAC policy on a transfer task",
                    example="lsp train highlevel --vae-run-dir runs/vae --method explore --preset tiny --run-dir runs/hl")
    _add_run_flags(p)
    p.add_argument("--method", default="none", choices=METHOD_NAMES, help="prior integration (Section 3; default: none)")
    p.add_argument("--seed", type=int, default=0, help="SAC, task and prior sampling seed")
    p.add_argument("--run-dir", "--out", dest="run_dir", required=True, metavar="DIR",
                   help="the run directory (config.json, highlevel.pt, metrics.jsonl, plots/)")
    _add_budget_flags(p)

    p = cli.top("plan", cmd_plan, help="MPC with the prior on GoToSphere (App. 'Planning with latent space priors')",
                example="lsp plan --vae-run-dir runs/vae --preset tiny --run-dir runs/plan")
    _add_run_flags(p)
    p.set_defaults(task="gotosphere")
    p.add_argument("--goals", type=int, default=None, help="number of fixed goals (default: the preset's; paper 50, tiny 10)")
    p.add_argument("--candidates", type=int, default=None,
                   help="candidate sequences per re-plan (default: the preset's; paper 1024, tiny 128)")
    p.add_argument("--horizon", type=int, default=None,
                   help="latents per candidate (default: the preset's; paper 64, tiny 32)")
    p.add_argument("--max-steps", type=int, default=1000, help="time limit (paper: 1000 steps = 30 s)")
    p.add_argument("--latent-offset", type=int, default=None,
                   help="step s after a re-plan follows plan latent s + offset (default: derived, 0 on the kinematic low "
                        "level, k - 1 on the physics one, k the VAE encoder's half width: pi_lo is trained on z_(t+k))")
    p.add_argument("--seed", type=int, default=0, help="seed of the prior's candidate sampling (goals are fixed)")
    p.add_argument("--random-baseline", action="store_true",
                   help="also run uniformly random latents (a fresh draw every step, no planning) on the same goals and "
                        "report them as random_latents (default off)")
    p.add_argument("--run-dir", "--out", dest="run_dir", default=None, metavar="DIR",
                   help="folder for plan.json and the rollout PNG (default: <vae-run-dir>/plan)")
    add_sampler_flags(p)


    from services.bus.session import add_bus_flags

    p = cli.command("serve", "prior", cmd_serve_prior, help="serve the prior on prior/sample and prior/score (Zenoh)",
                    example="lsp serve prior --run-dir runs/vae --namespace run1 --connect tcp/127.0.0.1:7447")
    p.add_argument("--run-dir", "--checkpoint", dest="run_dir", required=True, metavar="DIR",
                   help="run directory with vae.pt and prior.pt")
    p.add_argument("--prior-name", default="prior", help="prior checkpoint name in the run directory (prior, lstm_prior)")
    p.add_argument("--samplers", type=int, default=None,
                   help="sampler processes behind the one queryable (docs/DESIGN.md \"Prior service\"); 0: the model "
                        "runs in the queryable's own process on --workers threads (default: the usable cores)")
    p.add_argument("--workers", type=int, default=2,
                   help="with --samplers 0: worker threads draining the query channel (default 2)")
    p.add_argument("--concurrent-inference", action="store_true",
                   help="with --samplers 0: let workers run the model at the same time (default off: one at a time, "
                        "so queries that arrive meanwhile form its next batch)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads per process (each sampler's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the service's sampling")
    p.add_argument("--metrics-every-s", type=float, default=5.0, help="period of metrics/prior/<id>")
    p.add_argument("--max-queued", type=int, default=256,
                   help="queries waiting or in service before new ones get a 'busy' reply (default 256)")
    p.add_argument("--deadline-s", type=float, default=10.0,
                   help="a query not answered this long after it arrived gets a 'deadline' reply (default 10)")
    add_sampler_flags(p)
    add_bus_flags(p)

    p = cli.command("prior", "sample", cmd_prior_sample, help="query a running prior service and print the answer",
                    example="lsp prior sample --op explore --horizon 8 --namespace run1 --json")
    p.add_argument("--op", default="explore", choices=["explore", "option", "plan", "score"], help="query kind")
    p.add_argument("--batch", type=int, default=1, help="B: contexts (zero latents) or first latents")
    p.add_argument("--context", type=int, default=1, help="c: context length")
    p.add_argument("--n", type=int, default=1, help="sequences per context")
    p.add_argument("--horizon", type=int, default=8, help="h: latents per sequence")
    p.add_argument("--k", type=int, default=2, help="option length")
    p.add_argument("--temperature", type=float, default=1.0, help="sampling temperature of the Gaussians")
    p.add_argument("--mixture-temperature", type=float, default=1.0, help="temperature of the mixture weights (plan)")
    p.add_argument("--latent-dim", type=int, default=32, help="D: latent size of the served VAE")
    p.add_argument("--timeout-s", type=float, default=10.0, help="query timeout")
    p.add_argument("--out", default=None, help="write the arrays to this .npz file (default: none)")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")
    add_bus_flags(p, timeout_s=5.0)


def _add_run_flags(p) -> None:
    p.add_argument("--task", default="gototargets", help="transfer task (kinematic: gototargets, gotosphere; physics: "
                   "also gaps, butterflies, stairs)")
    p.add_argument("--low-level", default="kinematic", choices=["kinematic", "physics"],
                   help="kinematic: the VAE-decoded character; physics: MuJoCo humanoid with a frozen pi_lo "
                   "(--lowlevel-run-dir)")
    p.add_argument("--lowlevel-run-dir", "--lowlevel-run", dest="lowlevel_run_dir", default=None, metavar="DIR",
                   help="low-level run directory, model bundle or learner_*.pt checkpoint (V-MPO pi_lo; used by "
                   "--low-level physics; default: the shipped bundle models/lowlevel_cpu)")
    add_preset_flag(p, "tiny", "value set (App. C.4; tiny: CPU minutes)", STAGE_PRESETS["highlevel"], "the high level")
    p.add_argument("--samples", type=int, default=None, help="total environment samples (default: the preset's)")
    p.add_argument("--prior-context", type=int, default=None, help="c: past latents that condition the prior in "
                   "Explore, Regularize and Options (Sec. 4: 1, 4 or 8; default: the preset's, 1)")
    p.add_argument("--vae-run-dir", "--run", dest="vae_run_dir", default=None, metavar="DIR",
                   help="run directory with vae.pt and prior.pt (lsp train vae / prior); needed by the kinematic low "
                   "level, prior methods and planning (default: none)")
    add_data_flag(p, help="clip store (for the dataset prior baseline; default: $LSP_DATA)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")


def _add_budget_flags(p) -> None:
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation instances (default: the preset's; paper 50)")
    p.add_argument("--episode-steps", type=int, default=None, help="episode time limit (default: the preset's; paper 1000)")


def _load(args) -> dict:
    import torch

    from lsp_core.highlevel.pretrained import encode_clips, load_models
    from lsp_core.models.prior import load_prior

    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    models = {"vae": None, "prior": None, "lstm": None, "dataset": None, "lowlevel": _load_lowlevel(args)}
    if args.vae_run_dir is None:
        if args.low_level == "kinematic":
            raise SystemExit("--vae-run-dir (VAE and prior run directory) is required with --low-level kinematic")
        return models
    vae, models["prior"] = load_models(args.vae_run_dir)
    models["vae"] = vae
    if models["lowlevel"] is not None and models["lowlevel"][1] != vae.latent_dim:
        raise SystemExit(f"pi_lo in {args.lowlevel_run_dir} takes {models['lowlevel'][1]}-d latents, the VAE in "
                         f"{args.vae_run_dir} "
                         f"has {vae.latent_dim}")
    if (Path(args.vae_run_dir) / "lstm_prior.pt").exists():
        models["lstm"] = load_prior(args.vae_run_dir, "lstm_prior", expect_latent_dim=vae.latent_dim)
    if getattr(args, "data", None) or getattr(args, "store", None):
        from lsp_core.mocap import ClipStore
        from lsp_core.models.dataset_prior import DatasetPrior

        store_dir = getattr(args, "store", None) or args.data
        if (Path(store_dir) / "index.json").exists():
            models["dataset"] = DatasetPrior(encode_clips(vae, ClipStore(store_dir)))
    return models


def _load_lowlevel(args):
    """(frozen pi_lo, its latent size) for --low-level physics, else None."""
    if getattr(args, "low_level", "kinematic") != "physics":
        return None
    if not args.lowlevel_run_dir:
        from services.cli.commands.bundles import default_bundle

        shipped = default_bundle()
        if shipped is None:
            raise SystemExit("--low-level physics needs --lowlevel-run-dir (a `lsp train lowlevel` / `lsp up --algo vmpo` "
                             "run, or a bundle in models/)")
        args.lowlevel_run_dir = str(shipped)
    from lsp_core.envs import PROPRIO_SIZE
    from lsp_core.lowlevel.policy import load_frozen_lowlevel

    policy, version = load_frozen_lowlevel(args.lowlevel_run_dir)
    print(f"physics low level: pi_lo version {version} from {args.lowlevel_run_dir}")
    return policy, policy.trunk.in_dim - PROPRIO_SIZE - 2


def _makers(args, models):
    """(make_cfg(method), make_task(num_envs, method)) for the chosen task and low level."""
    from lsp_core.highlevel import harness
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.highlevel.physics_tasks import make_physics_task

    overrides = {"total_samples": args.samples} if args.samples else {}
    if getattr(args, "eval_episodes", None):
        overrides["eval_episodes"] = args.eval_episodes
    if getattr(args, "prior_context", None) is not None:
        overrides["prior_context"] = args.prior_context

    def make_cfg(method):
        return harness.preset(args.preset, method=method, **overrides)

    base = make_cfg("none")
    task_over = base.task_settings(args.task)
    if getattr(args, "episode_steps", None):
        task_over["max_steps"] = args.episode_steps

    def make_task(n, method="none"):
        if getattr(args, "low_level", "kinematic") == "physics":
            return make_physics_task(args.task, n, None if method == "raw" else models["lowlevel"][0], **task_over)
        return make_kinematic_task(args.task, models["vae"], n, **task_over)

    return make_cfg, make_task


def cmd_compare(args) -> int:
    from lsp_core.highlevel.compare import compare, describe_difference, plot_curves
    from lsp_core.runio import write_json

    models = _load(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    make_cfg, make_task = _makers(args, models)
    out = Path(args.run_dir or Path(args.vae_run_dir or args.lowlevel_run_dir) / "compare")
    summary, curves = compare(methods, list(range(args.seed, args.seed + args.seeds)), make_cfg, make_task, models,
                              results_dir=out)
    png = plot_curves(curves, out / "plots" / f"compare_{args.task}.png", f"{args.task} ({args.low_level} low level)")
    write_json(out / "curves.json", {"summary": summary, "curves": curves})
    summary_out = {**summary, "_plot": str(png), "_low_level": args.low_level, "_preset": args.preset,
                   "_task": args.task}
    budget = summary["_budget"]
    print(f"budget per method: {len(budget['seeds'])} seeds x {budget['samples_per_run']} samples "
          f"({budget['grad_steps_per_run']} gradient steps per run), evaluation {budget['eval_episodes']} fixed "
          f"instances every {budget['eval_every']} samples; {args.low_level} low level, preset {args.preset}")
    for method in methods:
        row = summary[method]
        seeds = ", ".join(f"{r:.3f}" for r in row["seed_returns"])
        print(f"{method}: mean return {row['mean_return']:.3f} +- {row['std_return']:.3f} over {args.seeds} seeds "
              f"[{seeds}] (auc {row['auc_return']:.3f}, second-half mean {row['late_return']:.3f})")
    for method in methods:
        if "late_vs_none" in summary[method]:
            print("second-half mean: " + describe_difference(method, "none", summary[method]["late_vs_none"]))
        if "vs_none" in summary[method]:
            print("final evaluation: " + describe_difference(method, "none", summary[method]["vs_none"]))
        if "train_vs_none" in summary[method]:
            train = describe_difference(method, "none", summary[method]["train_vs_none"], "+.2e")
            print(f"  reward per training sample: {train}")
    if args.json:
        print_json(summary_out)
    return 0


def cmd_train_highlevel(args) -> int:
    from lsp_core.highlevel import harness
    from lsp_core.highlevel.compare import plot_curves, prior_sources_for
    from lsp_core.runio import MetricsWriter, config_to_dict, load_torch, save_torch, write_json

    models = _load(args)
    make_cfg, make_task = _makers(args, models)
    cfg = make_cfg(args.method)
    out = Path(args.run_dir)
    write_json(out / "config.json", {"highlevel": config_to_dict(cfg), "task": args.task, "seed": args.seed,
                                     "low_level": args.low_level, "models_run": str(args.vae_run_dir)})
    writer = MetricsWriter(out / "metrics.jsonl")
    trainer = harness.HighLevelTrainer(cfg, lambda n: make_task(n, args.method), args.seed,
                                       prior_sources_for(args.method, models, args.seed), log=lambda m: (print(m, flush=True)))
    ckpt = out / "highlevel.pt"
    if ckpt.exists():
        trainer.load_state_dict(load_torch(ckpt))
        print(f"resuming from {ckpt} at {trainer.samples} samples")
    seen = len(trainer.curve)
    while trainer.samples < cfg.total_samples:
        trainer.run(min(cfg.total_samples, trainer.samples + cfg.eval_every))
        for point in trainer.curve[seen:]:
            writer.write(point)
        seen = len(trainer.curve)
        save_torch(ckpt, trainer.state_dict())
    writer.close()
    png = plot_curves({args.method: [trainer.curve]}, out / "plots" / "curve.png", f"{args.task}: {args.method}")
    result = {"mean_return": trainer.curve[-1]["mean_return"], "samples": trainer.samples, "plot": str(png),
              "checkpoint": str(ckpt)}
    if args.json:
        print_json(result)
    else:
        print(json.dumps(result))
    return 0


def cmd_serve_prior(args) -> int:
    from services.cli.common import ConfigError
    from services.prior.service import main

    for name in ("vae", args.prior_name):
        if not (Path(args.run_dir) / f"{name}.pt").is_file():
            raise ConfigError(f"--run-dir {args.run_dir} holds no {name}.pt (train it with `lsp train "
                              f"{'vae' if name == 'vae' else 'prior'}`)")
    return main(args)


def cmd_prior_sample(args) -> int:
    import numpy as np

    from lsp_core.highlevel.integrations import PriorUnavailable
    from services.bus.prior_client import PriorClient
    from services.bus.session import BusUnavailable

    connect = args.connect or ["tcp/127.0.0.1:7447"]
    ctx = np.zeros((args.batch, args.context, args.latent_dim), np.float32)
    try:
        client = PriorClient(connect=connect, run=args.namespace, timeout_s=args.timeout_s,
                             zenoh_config=args.zenoh_config, open_timeout_s=args.timeout)
    except PriorUnavailable as exc:
        raise BusUnavailable(str(exc)) from None
    with client:
        start = time.perf_counter()
        if args.op == "explore":
            arrays = {"latents": client.explore(ctx, args.n, args.horizon, args.temperature)}
        elif args.op == "option":
            arrays = {"latents": client.option(ctx[:, -1], args.k)}
        elif args.op == "plan":
            z, xy = client.plan(ctx, args.n, args.horizon, args.temperature, args.mixture_temperature)
            arrays = {"latents": z, "root_xy": xy}
        else:
            arrays = {"log_prob": client.score(np.zeros((args.batch, args.horizon, args.latent_dim), np.float32))}
        elapsed_ms = 1000 * (time.perf_counter() - start)
    if args.out:
        np.savez(args.out, **arrays)
    summary = {"op": args.op, "ms": round(elapsed_ms, 2), **{k: list(v.shape) for k, v in arrays.items()},
               **({"out": args.out} if args.out else {})}
    if "root_xy" in arrays:
        summary["max_path_m"] = float(np.linalg.norm(arrays["root_xy"], axis=-1).max())
    if "log_prob" in arrays:
        summary["mean_log_prob"] = float(arrays["log_prob"].mean())
    print_json(summary) if args.json else print(json.dumps(summary))
    return 0




def run_plan(args, models, out: Path, log=print) -> dict:
    """MPC on (kinematic or physics) GoToSphere over fixed goals; writes plan.json and a rollout PNG."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.highlevel.physics_tasks import make_physics_task
    from lsp_core.highlevel.integrations import LocalPrior
    from lsp_core.highlevel.planning import MPCPlanner, PlanConfig, plot_planning, run_planning
    from lsp_core.highlevel.presets import PLAN_PRESETS
    from lsp_core.runio import write_json

    if args.task != "gotosphere":
        raise SystemExit(f"lsp plan: task {args.task!r} is not supported; planning is defined on gotosphere")
    sizes = {k: getattr(args, k) if getattr(args, k) is not None else v for k, v in PLAN_PRESETS[args.preset].items()}
    if models["vae"] is None:
        raise SystemExit("lsp plan needs --vae-run-dir (the VAE and prior)")
    cfg = PlanConfig(candidates=sizes["candidates"], horizon=sizes["horizon"], max_steps=args.max_steps,
                     latent_offset=getattr(args, "latent_offset", None))
    low_level = getattr(args, "low_level", "kinematic")
    if low_level == "physics":
        task = make_physics_task("gotosphere", sizes["goals"], models["lowlevel"][0], max_steps=args.max_steps)
    else:
        task = make_kinematic_task("gotosphere", models["vae"], sizes["goals"], max_steps=args.max_steps)
    seed = getattr(args, "seed", 0)
    planner = MPCPlanner(models["vae"], LocalPrior(models["prior"], seed), cfg, seed=seed)
    start = time.time()
    result, trace = run_planning(task, planner, [2_000_000 + i for i in range(sizes["goals"])], log=log, keep_paths=True)
    result.update({"low_level": low_level, "seconds": round(time.time() - start, 1),
                   "precision": getattr(args, "precision", "fp32"), "compile": getattr(args, "compile", False), **sizes})
    result["plot"] = str(plot_planning(trace, out / "plots" / "planning.png"))
    if getattr(args, "random_baseline", False):
        result["random_latents"] = _random_baseline(args, models, cfg, sizes, seed)
        result["closest_distance_vs_random"] = (result["mean_closest_distance_m"]
                                                / max(result["random_latents"]["mean_closest_distance_m"], 1e-9))
    write_json(out / "plan.json", result)
    return result


def _random_baseline(args, models, cfg, sizes: dict, seed: int) -> dict:
    """Uniformly random latents on MPC's goals, time limit and metrics (``lsp plan --random-baseline``)."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.highlevel.physics_tasks import make_physics_task
    from lsp_core.highlevel.planning import UniformLatents, run_planning

    if getattr(args, "low_level", "kinematic") == "physics":
        task = make_physics_task("gotosphere", sizes["goals"], models["lowlevel"][0], max_steps=args.max_steps)
    else:
        task = make_kinematic_task("gotosphere", models["vae"], sizes["goals"], max_steps=args.max_steps)
    start = time.time()
    result = run_planning(task, UniformLatents(models["vae"], cfg, seed), [2_000_000 + i for i in range(sizes["goals"])])
    return {**result, "seconds": round(time.time() - start, 1)}


def cmd_plan(args) -> int:
    from lsp_core.models.prior_sampler import configure_prior

    models = _load(args)
    if models["prior"] is not None:
        configure_prior(models["prior"], args.precision, args.compile, args.device, args.sampler)
    out = Path(args.run_dir or Path(args.vae_run_dir) / "plan")
    result = run_plan(args, models, out)
    print(f"planning: {result['success_500']:.0%} within 500 steps, {result[f'success_{args.max_steps}']:.0%} within "
          f"{args.max_steps} over {result['goals']} goals ({result['low_level']} low level)")
    if "random_latents" in result:
        rnd = result["random_latents"]
        print(f"random latents: {rnd['success_500']:.0%} within 500 steps, {rnd[f'success_{args.max_steps}']:.0%} within "
              f"{args.max_steps}; mean closest distance {result['mean_closest_distance_m']:.2f} m (MPC) vs "
              f"{rnd['mean_closest_distance_m']:.2f} m (random)")
    if args.json:
        print_json(result)
    return 0


def demo_transfer(args, out_dir: Path) -> dict:
    """Explore vs no prior on kinematic GoToTargets (1 seed, CPU-sized) and one planning episode."""
    import argparse

    import torch

    from lsp_core.highlevel.compare import compare, plot_curves

    torch.set_num_threads(1)
    from lsp_core.highlevel.pretrained import load_or_fit

    models_run = getattr(args, "models_run", None)  # the demo's tiny VAE + prior (models step), if it ran
    vae, prior, source = load_or_fit(models_run, models_run, args.store, out_dir / "transfer" / "models")
    models = {"vae": vae, "prior": prior, "lstm": None, "dataset": None, "source": source}
    out = out_dir / "transfer"
    run_args = argparse.Namespace(preset="tiny", samples=demo_budget(args, 2500), task="gototargets")
    make_cfg, make_task = _makers(run_args, models)

    def small_cfg(method):
        import dataclasses

        return dataclasses.replace(make_cfg(method), eval_episodes=10, eval_every=demo_budget(args, 500))

    summary, curves = compare(["none", "explore"], [getattr(args, "seed", 0)], small_cfg, make_task, models, log=print)
    png = plot_curves(curves, out / "plots" / "explore_vs_none.png", "kinematic GoToTargets (demo budget)")
    plan_steps = demo_budget(args, 200)
    plan_args = argparse.Namespace(task="gotosphere", preset="tiny", goals=1, candidates=32, horizon=32,
                                   max_steps=plan_steps, seed=getattr(args, "seed", 0))
    plan = run_plan(plan_args, models, out, log=print)
    return {"models": models["source"], "curve_png": str(png), "plan_png": plan["plot"],
            "none_mean_return": summary["none"]["mean_return"], "explore_mean_return": summary["explore"]["mean_return"],
            f"plan_success_{plan_steps}": plan[f"success_{plan_steps}"]}


DEMO_STEPS = [(50, "transfer: explore vs no prior, one planning episode", demo_transfer)]
