"""Distributed low-level training on the Zenoh bus (issue 5): ``lsp router``, ``lsp actor``,
``lsp actors``, ``lsp learner``, ``lsp up``, ``lsp status``, ``lsp bench bus``, ``lsp bench pool``,
``lsp train lowlevel``, and the demo step "distributed low-level run"."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from services.bus.session import add_bus_flags
from services.cli.common import add_data_flag, print_json


def _logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level), format="%(asctime)s %(name)s %(levelname)s %(message)s")


VAE_RUN_HELP = ("VAE run directory (default: none): with --algo vmpo / tracking its latents (`lsp encode --run DIR`) feed "
                "the policy's z_(t+k), k from the latents' meta.json; with --algo sac the frozen kinematic low level")


def _env_flags(p) -> None:
    add_data_flag(p)
    p.add_argument("--task", default="tracking", help="BatchEnv task (default tracking)")
    p.add_argument("--latents", default="auto", choices=["auto", "yes", "no"],
                   help="feed the latents of --vae-run to the tracking policy (auto, the default: when --vae-run is given)")
    p.add_argument("--vae-run", default=None, help=VAE_RUN_HELP)


def _task_kwargs(args) -> dict:
    """Tracking-task options: which VAE run's latents feed z_(t+k) (Sec. 2.3), or none."""
    if args.task != "tracking":
        return {}
    vae_run = getattr(args, "vae_run", None)
    if args.latents == "no" or (args.latents == "auto" and not vae_run):
        return {"use_latents": False}
    if not vae_run:
        raise SystemExit("--latents yes needs --vae-run VAE_RUN (the VAE whose `lsp encode` latents feed z_(t+k))")
    return {"use_latents": True, "vae_run": str(Path(vae_run).resolve())}


def _store_path(args) -> str | None:
    if args.task != "tracking":
        return None
    from services.cli.commands.data import open_store

    return str(open_store(args.data).path)


def register(cli) -> None:
    p = cli.top("router", cmd_router, help="Zenoh router (router-mode session) for a pool of services")
    p.add_argument("--listen", action="append", default=None, help="endpoint (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--zenoh-config", default=None, help="json5 config file (deploy/zenoh-router.json5)")
    p.add_argument("--max-sessions", type=int, default=1024)
    p.add_argument("--accept-pending", type=int, default=400)
    p.add_argument("--run", default=None, help="also announce alive/router/<id> in this run's namespace")
    p.add_argument("--id", default="0")

    p = cli.top("actor", cmd_actor, help="one actor process: step M envs, publish unrolls on traj/<id>")
    _actor_flags(p)
    p.add_argument("--id", type=int, required=True)

    p = cli.top("actors", cmd_actors, help="a local pool of N actor processes (restarted when they die)")
    _actor_flags(p)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--start-id", type=int, default=0)
    p.add_argument("--kind", default="lowlevel", choices=["lowlevel", "highlevel"],
                   help="lowlevel: `lsp actor` (V-MPO); highlevel: `lsp highlevel actor` for `lsp up --algo sac`")
    _highlevel_flags(p)
    p.set_defaults(task=None, policy=None, seed=None)   # per kind: tracking/lowlevel/0 or gototargets/highlevel/actor id

    p = cli.top("learner", cmd_learner, help="learner service: V-MPO on unrolls from traj/*, weights on weights/<policy>")
    _learner_flags(p)
    add_bus_flags(p)
    _env_flags(p)

    p = cli.top("up", cmd_up, help="start router, learner and N actors on this machine; restart what dies")
    _up_flags(p)

    p = cli.top("status", cmd_status, help="alive services, env steps/s, learner updates/s, version lag, losses")
    add_bus_flags(p)
    p.add_argument("--wait-s", type=float, default=2.5, help="listen this long before answering")
    p.add_argument("--json", action="store_true")

    p = cli.command("bench", "bus", cmd_bench_bus, help="unroll msgs/s and MB/s through the router; weight broadcast latency",
                    group_help="benchmarks (one JSON object on the last line)")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--envs-per-actor", type=int, default=16)
    p.add_argument("--hidden", type=int, default=1024)
    p.add_argument("--json", action="store_true")

    p = cli.command("bench", "pool", cmd_bench_pool, help="env steps/s of an actor pool publishing to a validating learner")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--envs-per-actor", type=int, default=16)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--train", action="store_true", help="let V-MPO train while measuring")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--json", action="store_true")
    _env_flags(p)

    p = cli.command("train", "lowlevel", cmd_train_lowlevel, help="V-MPO low-level policy with 2 actors through the router; "
                    "evaluates before/after on fixed seeds", group_help="training stages")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"])
    p.add_argument("--run-dir", default=None, help="default runs/lowlevel_<preset>")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--envs-per-actor", type=int, default=None)
    p.add_argument("--updates", type=int, default=None, help="stop after this many learner updates")
    p.add_argument("--seconds", type=float, default=None, help="wall-clock budget")
    p.add_argument("--json", action="store_true")
    _env_flags(p)


def _actor_flags(p) -> None:
    add_bus_flags(p)
    _env_flags(p)
    p.add_argument("--envs-per-actor", type=int, default=16)
    p.add_argument("--unroll-len", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default="lowlevel")


def _learner_flags(p) -> None:
    p.add_argument("--algo", default="vmpo", help="registered algorithm (vmpo; sac: high-level, needs --obs-spec)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--policy", default="lowlevel")
    p.add_argument("--id", default="0")
    p.add_argument("--run-dir", default=None, help="default runs/<run>")
    p.add_argument("--publish-every", type=int, default=None)
    p.add_argument("--max-version-lag", type=int, default=None)
    p.add_argument("--checkpoint-every-s", type=float, default=None)
    p.add_argument("--keep-checkpoints", type=int, default=None, help="newest N kept (version 0 always; default 3)")
    p.add_argument("--max-updates", type=int, default=None)
    p.add_argument("--no-train", dest="train", action="store_false", default=None,
                   help="ingest and validate only (bench pool)")
    p.add_argument("--obs-spec", default=None, help="JSON ObsSpec instead of reading it off an env")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--device", default=None, help="torch device for the networks (default cpu)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="algorithm config override")
    from services.cli.commands.highlevel_bus import add_sac_learner_flags

    add_sac_learner_flags(p)


def _highlevel_flags(p) -> None:
    g = p.add_argument_group("high level (--algo sac / --kind highlevel)")
    g.add_argument("--method", default="none", help="Section 3 integration: none, explore, regularize, options, repeat")
    g.add_argument("--preset", default="paper", choices=["paper", "tiny"], help="SAC and task preset (App. C.4; tiny: CI)")


def _up_flags(p) -> None:
    p.add_argument("--run", default="default")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="router endpoint")
    p.add_argument("--no-router", action="store_true", help="connect to an existing router at --listen")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--envs-per-actor", type=int, default=16)
    p.add_argument("--algo", default="vmpo",
                   help="vmpo: low-level actors; sac: high-level actors on a transfer task (needs --vae-run)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--run-dir", default=None)
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--learner-arg", action="append", default=[], help="extra flag for the learner (repeatable)")
    _env_flags(p)
    p.set_defaults(task=None)              # tracking for vmpo, gototargets for sac
    g = p.add_argument_group("high level (--algo sac)")
    g.add_argument("--prior-run", default=None, help="run dir with prior.pt to serve (default: --vae-run, when the "
                   "method queries the prior); given, `lsp serve prior` always starts")
    g.add_argument("--method", default="none", help="Section 3 integration: none, explore, regularize, options, repeat")


def cmd_router(args) -> int:
    from services.bus.router import RouterConfig, serve

    _logging()
    return serve(RouterConfig(listen=args.listen or ["tcp/127.0.0.1:7447"], config_file=args.zenoh_config,
                              max_sessions=args.max_sessions, accept_pending=args.accept_pending, run=args.run, ident=args.id))


def cmd_actor(args) -> int:
    from services.actors.lowlevel import ActorConfig, make_envs, serve
    from services.bus.session import bus_config_from_args

    _logging()
    cfg = ActorConfig(actor_id=args.id, envs_per_actor=args.envs_per_actor, unroll_len=args.unroll_len, seed=args.seed)
    store, kwargs = _store_path(args), _task_kwargs(args)
    return serve(cfg, bus_config_from_args(args),
                 lambda: make_envs(args.task, cfg.envs_per_actor, cfg.env_seed, store, **kwargs), args.policy)


def cmd_actors(args) -> int:
    from services.launch import supervisor as launcher

    _logging()
    return launcher.run_actor_pool(args)


def cmd_learner(args) -> int:
    import torch

    from services.bus.session import bus_config_from_args
    from services.learner.service import ObsSpec, config_from_args, serve

    _logging()
    torch.set_num_threads(args.threads)
    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        raise SystemExit(f"lsp learner: {exc}") from None
    if args.algo == "sac" and not args.obs_spec:
        raise SystemExit("lsp learner --algo sac: give --obs-spec (print it with `lsp highlevel spec --vae-run RUN`)")
    if args.obs_spec:
        raw = json.loads(args.obs_spec)
        spec = ObsSpec(raw["obs_policy_dim"], raw["obs_value_dim"], raw["act_dim"], tuple(raw["reward_names"]))
    else:
        from services.actors.lowlevel import make_envs, obs_spec_from_env

        spec = obs_spec_from_env(make_envs(args.task, 1, 0, _store_path(args), **_task_kwargs(args)))
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    from services.cli.commands.highlevel_bus import sac_learner_overrides

    overrides.update(sac_learner_overrides(args))
    run_dir = Path(args.run_dir or Path("runs") / args.run)
    return serve(cfg, bus_config_from_args(args), spec, run_dir, overrides, ident=args.id)


def cmd_up(args) -> int:
    from services.launch import supervisor as launcher

    _logging()
    return launcher.run_up(args)


def cmd_status(args) -> int:
    from services.launch import supervisor as launcher
    from services.bus.session import bus_config_from_args

    snap = launcher.read_status(bus_config_from_args(args), args.wait_s)
    if args.json:
        print_json(snap)
    else:
        from services.launch.supervisor import status_line

        for s in snap["services"]:
            extra = {k: v for k, v in s.items() if k in ("env_steps_per_s", "policy_version", "updates_per_s",
                                                         "rollout/episode_return", "prior/queries", "prior/queries_per_s")}
            print(f"{s['role']:8s} {s['id']:>4s} {'alive' if s['alive'] else 'gone '} {extra}")
        print(status_line(snap))
    return 0


def cmd_bench_bus(args) -> int:
    from services.launch import lowlevel_runs as lowlevel

    result = lowlevel.bench_bus(args.actors, args.envs_per_actor, args.seconds, args.hidden)
    print_json(result) if args.json else print(json.dumps(result, indent=2))
    return 0


def cmd_bench_pool(args) -> int:
    from services.launch import lowlevel_runs as lowlevel

    _logging("WARNING")
    result = lowlevel.bench_pool(args, _store_path(args), _task_kwargs(args))
    print_json(result) if args.json else print(json.dumps(result, indent=2))
    return 0


def cmd_train_lowlevel(args) -> int:
    from services.launch import lowlevel_runs as lowlevel

    _logging()
    result = lowlevel.train_lowlevel(args, _store_path(args), _task_kwargs(args))
    print_json(result) if args.json else print(json.dumps(result, indent=2))
    return 0 if result.get("improved", False) or args.preset != "tiny" else 1


def demo_lowlevel(args, out_dir: Path) -> dict:
    """A short distributed low-level run: router, V-MPO learner and 2 actors as processes."""
    from services.launch import lowlevel_runs as lowlevel

    args.data = getattr(args, "store", None) or getattr(args, "data", None)
    args.task, args.latents = "tracking", "auto"
    args.vae_run = getattr(args, "models_run", None)  # the demo's tiny VAE (models step) and its latents, if it ran
    args.preset, args.actors, args.envs_per_actor = "tiny", 2, 4
    args.updates, args.seconds, args.run_dir = None, 45.0, str(out_dir / "lowlevel")
    start = time.monotonic()
    result = lowlevel.train_lowlevel(args, _store_path(args), _task_kwargs(args), evaluate_steps=60)
    result["wall_s"] = round(time.monotonic() - start, 1)
    return result


DEMO_STEPS = [(60, "distributed low-level run (2 actors through the router)", demo_lowlevel)]
