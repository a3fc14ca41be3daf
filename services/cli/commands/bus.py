"""Distributed low-level training on the Zenoh bus (docs/DESIGN.md "services"): ``lsp router``, ``lsp actor``,
``lsp actors``, ``lsp learner``, ``lsp up``, ``lsp status``, ``lsp bench bus``, ``lsp bench pool``,
``lsp train lowlevel``, and the demo step "distributed low-level run"."""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

from lsp_core.highlevel.methods import DISTRIBUTED_METHODS
from services.bus.session import add_bus_flags
from services.cli.common import STAGE_PRESETS, ConfigError, add_data_flag, add_preset_flag, demo_budget, print_json


def _logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)      # "no OpenGL_accelerate" at every start


VAE_RUN_HELP = ("VAE run directory (default: none): with --algo vmpo / tracking its latents (`lsp encode --run-dir DIR`) "
                "feed the policy's z_(t+k), k from the latents' meta.json; with --algo sac / --kind highlevel the frozen "
                "kinematic low level (needed there)")


def _env_flags(p, task: str | None = "tracking", task_default: str = "tracking") -> None:
    add_data_flag(p)
    p.add_argument("--task", default=task, help=f"BatchEnv task (docs/envs.md; default: {task_default})")
    p.add_argument("--latents", default="auto", choices=["auto", "yes", "no"],
                   help="feed the latents of --vae-run-dir to the tracking policy (auto, the default: when it is given)")
    p.add_argument("--vae-run-dir", "--vae-run", dest="vae_run_dir", default=None, metavar="DIR", help=VAE_RUN_HELP)
    p.add_argument("--continuations", default=None, metavar="FILE",
                   help="tracking: a continuations.npz (`lsp train lowlevel --long-horizon` writes one) whose prior-sampled "
                        "continuations extend their clips; past a clip's end episodes end on a fall (default: none)")


def _task_kwargs(args) -> dict:
    """Tracking-task options: which VAE run's latents feed z_(t+k) (Sec. 2.3), or none."""
    if args.task != "tracking":
        return {}
    vae_run = getattr(args, "vae_run_dir", None)
    if args.latents == "no" or (args.latents == "auto" and not vae_run):
        return {"use_latents": False}
    if not vae_run:
        raise SystemExit("--latents yes needs --vae-run-dir VAE_RUN (the VAE whose `lsp encode` latents feed z_(t+k))")
    out = {"use_latents": True, "vae_run": str(Path(vae_run).resolve())}
    if getattr(args, "continuations", None):
        path = Path(args.continuations)
        if not path.is_file():
            raise ConfigError(f"--continuations {path}: no such file")
        out["continuations"] = str(path.resolve())
    return out


def _store_path(args) -> str | None:
    if args.task != "tracking":
        return None
    from services.cli.commands.data import open_store

    return str(open_store(args.data).path)


def register(cli) -> None:
    p = cli.top("router", cmd_router, help="Zenoh router (router-mode session) for a pool of services",
                example="lsp router --listen tcp/0.0.0.0:7447 --namespace run1")
    p.add_argument("--listen", action="append", default=None,
                   help="endpoint, repeatable (default: the config file's listen/endpoints, else tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", default=os.environ.get("LSP_ROUTER_CONFIG") or None,
                   help="json5 config file (default: $LSP_ROUTER_CONFIG, else none; see deploy/zenoh/router*.json5)")
    p.add_argument("--max-sessions", type=int, default=None,
                   help="transport/unicast/max_sessions (default: the config file's, else 1024)")
    p.add_argument("--accept-pending", type=int, default=None,
                   help="transport/unicast/accept_pending, the accept backlog (default: the config file's, else 400)")
    p.add_argument("--namespace", "--run", dest="namespace", default=None, metavar="NAME",
                   help="also announce alive/router/<id> in this run's namespace (default: announce nothing)")
    p.add_argument("--id", default="0", help="router id in alive/router/<id>")

    p = cli.top("actor", cmd_actor, help="one actor process: step M envs, publish unrolls on traj/<id>",
                example="lsp actor --id 0 --namespace run1 --connect tcp/127.0.0.1:7447 --data runs/data/mocap")
    _actor_flags(p)
    p.add_argument("--id", type=int, required=True, help="actor id (traj/<id>; seeds derive from it)")

    p = cli.top("actors", cmd_actors, help="a local pool of N actor processes (restarted when they die)",
                example="lsp actors --count 4 --start-id 2 --namespace run1 --data runs/data/mocap")
    _actor_flags(p, pool=True)
    p.add_argument("--count", type=int, required=True, help="number of actor processes")
    p.add_argument("--start-id", type=int, default=0, help="id of the first actor")
    p.add_argument("--kind", default="lowlevel", choices=["lowlevel", "highlevel"],
                   help="lowlevel: `lsp actor` (V-MPO); highlevel: `lsp highlevel actor` for `lsp up --algo sac`")
    _highlevel_flags(p)

    p = cli.top("learner", cmd_learner, help="learner service: V-MPO on unrolls from traj/*, weights on weights/<policy>",
                example="lsp learner --namespace run1 --run-dir runs/run1 --preset tiny --data runs/data/mocap")
    _learner_flags(p)
    add_bus_flags(p)
    _env_flags(p)

    p = cli.top("up", cmd_up, help="start router, learner and N actors on this machine; restart what dies",
                example="lsp up --namespace run1 --actors 2 --envs-per-actor 16 --preset tiny --data runs/data/mocap")
    _up_flags(p)

    p = cli.top("status", cmd_status, help="alive services, env steps/s, learner updates/s, version lag, losses",
                example="lsp status --namespace run1 --json")
    add_bus_flags(p, timeout_s=5.0)
    p.add_argument("--wait-s", type=float, default=2.5, help="listen this long before answering (default 2.5)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table (with --watch: one a line)")
    p.add_argument("--watch", type=float, nargs="?", const=2.0, default=None, metavar="SECONDS",
                   help="redraw the table every SECONDS (default 2) until Ctrl-C")
    p.add_argument("--stale-after-s", type=float, default=4.0, metavar="SECONDS",
                   help="a service whose liveliness token is up but whose metrics stopped for this long (or 2.5 of "
                   "its reporting periods) shows as stale (default 4)")

    p = cli.command("bench", "bus", cmd_bench_bus, help="unroll msgs/s and MB/s through the router; weight broadcast latency",
                    example="lsp bench bus --seconds 4 --json")
    p.add_argument("--seconds", type=float, default=4.0, help="measuring time")
    p.add_argument("--actors", type=int, default=2, help="publishing processes")
    p.add_argument("--envs-per-actor", type=int, default=16, help="envs per synthetic unroll")
    p.add_argument("--hidden", type=int, default=1024, help="width of the broadcast weights' layers")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")

    p = cli.command("bench", "loop", cmd_bench_loop,
                    help="env steps/s the V-MPO learner consumes while training, against raw MuJoCo on the same cores "
                         "measured in the same run (their ratio)",
                    example="lsp bench loop --preset cpu --seconds 60 --data runs/data/mocap --vae-run-dir runs/tiny --json")
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--envs-per-actor", type=int, default=16, help="envs stepped in lockstep per actor")
    p.add_argument("--seconds", type=float, default=60.0, help="measuring time once the loop flows")
    add_preset_flag(p, "cpu", "V-MPO preset of the learner (with the training's learner flags)", STAGE_PRESETS["lowlevel"],
                    "the V-MPO learner")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")
    _env_flags(p)

    p = cli.command("bench", "pool", cmd_bench_pool, help="env steps/s of an actor pool publishing to a validating learner",
                    example="lsp bench pool --actors 2 --envs-per-actor 16 --seconds 20 --data runs/data/mocap --json")
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--envs-per-actor", type=int, default=16, help="envs stepped in lockstep per actor")
    p.add_argument("--seconds", type=float, default=20.0, help="measuring time")
    p.add_argument("--train", action="store_true", help="let V-MPO train while measuring")
    add_preset_flag(p, "tiny", "V-MPO preset of the learner", STAGE_PRESETS["lowlevel"], "the V-MPO learner")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")
    _env_flags(p)

    p = cli.command("train", "lowlevel", cmd_train_lowlevel, help="V-MPO low-level policy with 2 actors through the router; "
                    "evaluates before/after on fixed seeds (App. C.3)",
                    example="lsp train lowlevel --preset tiny --data runs/data/mocap --run-dir runs/lowlevel_tiny")
    add_preset_flag(p, "tiny", "V-MPO preset (sizes, envs per actor, time budget; cpu: warm start, then V-MPO, "
                    "docs/CONTRACTS.md)", STAGE_PRESETS["lowlevel"],
                    "the V-MPO learner")
    p.add_argument("--run-dir", default=None, metavar="DIR", help="the run directory (default: runs/lowlevel_<preset>)")
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--envs-per-actor", type=int, default=None, help="envs per actor (default: the preset's: 8/16/160)")
    p.add_argument("--updates", type=int, default=None, help="stop after this many learner updates (default: time budget)")
    p.add_argument("--seconds", type=float, default=None, help="wall-clock budget (default: the preset's; paper: none)")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget in minutes (default: --seconds)")
    p.add_argument("--warmstart-samples", type=int, default=None,
                   help="cpu preset: (state, action) pairs of the warm start (default: WarmStartConfig.samples)")
    p.add_argument("--warmstart-steps", type=int, default=None,
                   help="cpu preset: gradient steps of the warm start (default: WarmStartConfig.steps)")
    p.add_argument("--seed", type=int, default=0, help="learner and actor seeds (actors derive theirs from it and their id)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="VMPOConfig override for the learner (and the cpu warm start's networks), repeatable, as "
                        "`lsp learner --set` (e.g. --set lr_decay_updates=0)")
    p.add_argument("--resume-from", default=None, metavar="BUNDLE",
                   help="seed a new --run-dir from a model bundle's checkpoints and curve (e.g. models/lowlevel_cpu) and "
                        "train on from its pi_lo; pack the result with `lsp models pack` (default: none)")
    p.add_argument("--long-horizon", action="store_true",
                   help="continue every clip by prior samples decoded by the VAE (--prior-run-dir's prior) into "
                        "DIR/continuations.npz (kept across resumes) and train on them: past a clip's end episodes end "
                        "on a fall, not the error cut (docs/CONTRACTS.md 'Long-horizon tracking'; default: off)")
    p.add_argument("--prior-run-dir", default=None, metavar="DIR",
                   help="--long-horizon: the run holding prior.pt on the VAE's latents (default: --vae-run-dir)")
    p.add_argument("--horizon-steps", type=int, default=None,
                   help="--long-horizon: frames appended to each clip (default: ContinuationConfig.horizon_steps, 300)")
    p.add_argument("--json", action="store_true", help="one JSON line instead of indented JSON")
    _env_flags(p)


def _actor_flags(p, pool: bool = False) -> None:
    """``pool``: ``lsp actors``, whose task, policy and seed defaults depend on ``--kind``."""
    add_bus_flags(p)
    _env_flags(p, None if pool else "tracking", "tracking; gototargets for --kind highlevel" if pool else "tracking")
    p.add_argument("--envs-per-actor", type=int, default=16, help="envs stepped in lockstep by one actor")
    p.add_argument("--unroll-len", type=int, default=32, help="steps per unroll (App. C.3)")
    p.add_argument("--seed", type=int, default=None if pool else 0,
                   help="env and sampling seeds derive from (seed, actor id) (default: 0; --kind highlevel: the actor id)"
                   if pool else "env and sampling seeds derive from (seed, actor id)")
    p.add_argument("--policy", default=None if pool else "lowlevel", help="weights/<policy> to follow"
                   + (" (default: lowlevel; highlevel for --kind highlevel)" if pool else ""))


def _learner_flags(p) -> None:
    p.add_argument("--algo", default="vmpo", help="registered algorithm (vmpo; sac: high-level, needs --obs-spec)")
    add_preset_flag(p, "paper", "the algorithm's preset (vmpo: paper, small, cpu, tiny; sac: paper, tiny)")
    p.add_argument("--policy", default="lowlevel", help="weights/<policy> to publish")
    p.add_argument("--id", default="0", help="learner id in alive/learner/<id>")
    p.add_argument("--run-dir", default=None, metavar="DIR", help="the run directory (default: runs/<namespace>)")
    p.add_argument("--seed", type=int, default=None, help="network initialisation and replay sampling (default: 0)")
    p.add_argument("--publish-every", type=int, default=None, help="broadcast weights every K updates (default: 1)")
    p.add_argument("--max-version-lag", type=int, default=None,
                   help="drop data older than this many updates (default: 100, one target-policy period)")
    p.add_argument("--checkpoint-every-s", type=float, default=None, help="checkpoint period (default: 60 s)")
    p.add_argument("--keep-checkpoints", type=int, default=None, help="newest N kept (version 0 always; default 3)")
    p.add_argument("--max-updates", type=int, default=None, help="stop after this many updates (default: never)")
    p.add_argument("--no-train", dest="train", action="store_false", default=None,
                   help="ingest and validate only (bench pool)")
    p.add_argument("--obs-spec", default=None, help="JSON ObsSpec (default: read it off an env of --task)")
    p.add_argument("--reuse", type=int, default=None, help="gradient updates per batch (default: 1, on-policy)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--device", default=None, help="torch device for the networks: cpu or cuda (default cpu)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                   help="fp32, or bf16 autocast of the networks' forward passes (default: the preset's, fp32)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="algorithm config override, repeatable")
    from services.cli.commands.highlevel_bus import add_sac_learner_flags

    add_sac_learner_flags(p)


def _highlevel_flags(p) -> None:
    g = p.add_argument_group("high level (--kind highlevel)", "flags of `lsp highlevel actor` for the pool's actors")
    g.add_argument("--method", default="none", choices=DISTRIBUTED_METHODS,
                   help="Section 3 integration (lsp_core/highlevel/methods.py; default: none)")
    add_preset_flag(g, "paper", "SAC and task preset (App. C.4; tiny: CI)", STAGE_PRESETS["highlevel"], "high-level SAC")


def _up_flags(p) -> None:
    p.add_argument("--namespace", "--run", dest="namespace", default="default", metavar="NAME",
                   help="the run's Zenoh namespace")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="router endpoint")
    p.add_argument("--no-router", action="store_true", help="connect to an existing router at --listen")
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--envs-per-actor", type=int, default=16, help="envs stepped in lockstep per actor")
    p.add_argument("--algo", default="vmpo",
                   help="vmpo: low-level actors; sac: high-level actors on a transfer task (needs --vae-run-dir)")
    add_preset_flag(p, "paper", "the algorithm's preset (vmpo: paper, small, cpu, tiny; sac: paper, tiny)")
    p.add_argument("--run-dir", default=None, metavar="DIR", help="the learner's run directory (default: runs/<namespace>)")
    p.add_argument("--seed", type=int, default=0, help="learner seed; actors derive theirs from it and their id")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--learner-arg", action="append", default=[], help="extra flag for the learner (repeatable)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="SECONDS",
                   help="stop when the launcher sees no router within this long (default 60)")
    _env_flags(p, None, "tracking for --algo vmpo, gototargets for sac")
    g = p.add_argument_group("high level (--algo sac)", "what the SAC actors and learner train on (paper Sec. 3, App. C.4)")
    g.add_argument("--prior-run-dir", "--prior-run", dest="prior_run_dir", default=None, metavar="DIR",
                   help="run dir with prior.pt to serve (default: --vae-run-dir, when the method queries the prior); "
                   "given, `lsp serve prior` always starts")
    g.add_argument("--method", default="none", choices=DISTRIBUTED_METHODS,
                   help="Section 3 integration (lsp_core/highlevel/methods.py; default: none)")


def cmd_router(args) -> int:
    from services.bus.router import RouterConfig, serve

    import zenoh

    _logging()
    try:
        cfg = RouterConfig(listen=args.listen, config_file=args.zenoh_config, max_sessions=args.max_sessions,
                           accept_pending=args.accept_pending, run=args.namespace, ident=args.id)
        return serve(cfg)
    except ValueError as exc:                      # bad flags, or a config file without listen endpoints
        raise ConfigError(str(exc)) from None
    except zenoh.ZError as exc:                    # the endpoint cannot be bound (in use, bad address)
        where = args.listen or (f"the endpoints of {args.zenoh_config}" if args.zenoh_config else ["tcp/127.0.0.1:7447"])
        raise ConfigError(f"cannot serve on {where}: {str(exc).split(' at /')[0]}") from None


def cmd_actor(args) -> int:
    from services.actors.lowlevel import ActorConfig, make_envs, serve
    from services.bus.session import bus_config_from_args

    _logging()
    try:
        cfg = ActorConfig(actor_id=args.id, envs_per_actor=args.envs_per_actor, unroll_len=args.unroll_len, seed=args.seed)
        store, kwargs, bus_cfg = _store_path(args), _task_kwargs(args), bus_config_from_args(args)
        from lsp_core.envs import make_config

        make_config(args.task, **kwargs, **({"store": store} if store else {}))   # the task name and its fields
    except (ValueError, SystemExit) as exc:
        raise ConfigError(str(exc)) from None
    return serve(cfg, bus_cfg, lambda: make_envs(args.task, cfg.envs_per_actor, cfg.env_seed, store, **kwargs), args.policy)


def cmd_actors(args) -> int:
    from services.launch import supervisor as launcher

    _logging()
    return launcher.run_actor_pool(args)


def cmd_learner(args) -> int:
    import torch

    from services.learner.service import serve

    _logging()
    torch.set_num_threads(args.threads)
    try:
        cfg, spec, overrides, bus_cfg = _learner_setup(args)
    except (ValueError, KeyError, TypeError, SystemExit) as exc:   # flags, --set, --obs-spec, task or store
        raise ConfigError(str(exc)) from None
    run_dir = Path(args.run_dir or Path("runs") / args.namespace)
    return serve(cfg, bus_cfg, spec, run_dir, overrides, ident=args.id)


def _learner_setup(args):
    """(LearnerConfig, ObsSpec, algorithm overrides, BusConfig) from the flags; ValueError names a bad one."""
    from services.bus.session import bus_config_from_args
    from services.cli.commands.highlevel_bus import sac_learner_overrides
    from services.learner.service import ObsSpec, check_vmpo_overrides, config_from_args, parse_set_flags

    cfg = config_from_args(args)
    overrides = parse_set_flags(args.set)
    if args.algo == "vmpo":
        check_vmpo_overrides(cfg.preset, overrides)        # unknown keys, bad values
    elif args.algo == "sac":
        from services.learner.sac import PLUGIN_KEYS, sac_config

        sac_config(cfg.preset, {k: v for k, v in overrides.items() if k not in PLUGIN_KEYS})   # types and values
    if args.algo == "sac" and not args.obs_spec:
        raise ValueError("--algo sac: give --obs-spec (print it with `lsp highlevel spec --vae-run-dir DIR`)")
    if args.obs_spec:
        try:
            raw = json.loads(args.obs_spec)
            spec = ObsSpec(raw["obs_policy_dim"], raw["obs_value_dim"], raw["act_dim"], tuple(raw["reward_names"]))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"--obs-spec is not an ObsSpec JSON object ({type(exc).__name__}: {exc})") from None
    else:
        from services.actors.lowlevel import make_envs, obs_spec_from_env

        spec = obs_spec_from_env(make_envs(args.task, 1, 0, _store_path(args), **_task_kwargs(args)))
    overrides.update(sac_learner_overrides(args))
    if args.precision is not None:
        overrides["precision"] = args.precision  # VMPOConfig / SACConfig field
    return cfg, spec, overrides, bus_config_from_args(args)


def cmd_up(args) -> int:
    from services.launch import supervisor as launcher

    _logging()
    return launcher.run_up(args)


def cmd_status(args) -> int:
    from services.bus.session import StopOnSignal, bus_config_from_args
    from services.launch import status

    bus_cfg = bus_config_from_args(args)
    if not args.stale_after_s > 0:
        raise ConfigError(f"--stale-after-s must be > 0, got {args.stale_after_s}")
    if args.watch is not None:
        with StopOnSignal() as stop:
            status.watch_status(bus_cfg, args.watch, stop, as_json=args.json, stale_after_s=args.stale_after_s)
        return 0
    snap = status.read_status(bus_cfg, args.wait_s, args.stale_after_s)
    print_json(snap) if args.json else print(status.status_table(snap))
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


def cmd_bench_loop(args) -> int:
    from services.launch import lowlevel_runs as lowlevel

    _logging("WARNING")
    if not (args.seconds > 0 and args.actors >= 1 and args.envs_per_actor >= 1):
        raise ConfigError(f"--seconds must be > 0 and --actors, --envs-per-actor >= 1 (got {args.seconds}, "
                          f"{args.actors}, {args.envs_per_actor})")
    result = lowlevel.bench_loop(args, _store_path(args), _task_kwargs(args))
    print_json(result) if args.json else print(json.dumps(result, indent=2))
    return 0


def cmd_train_lowlevel(args) -> int:
    from services.launch import lowlevel_runs as lowlevel

    _logging()
    if args.minutes is not None:
        args.seconds = 60.0 * args.minutes
    from services.learner.service import check_vmpo_overrides, parse_set_flags

    try:
        check_vmpo_overrides(args.preset, parse_set_flags(args.set))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    task_kwargs = _task_kwargs(args)
    if args.resume_from:
        from lsp_core.lowlevel.bundle import BundleError, resume_into

        try:
            resume_into(args.resume_from, Path(args.run_dir or Path("runs") / f"lowlevel_{args.preset}"))
        except BundleError as exc:
            raise ConfigError(str(exc)) from None
    if args.long_horizon:
        if not task_kwargs.get("use_latents"):
            raise ConfigError("--long-horizon needs --vae-run-dir VAE_RUN (its VAE decodes the prior's continuations)")
        if args.horizon_steps is not None and args.horizon_steps < 1:
            raise ConfigError(f"--horizon-steps must be >= 1, got {args.horizon_steps}")
        prior_run = Path(args.prior_run_dir or args.vae_run_dir)
        if not (prior_run / "prior.pt").is_file():
            raise ConfigError(f"--long-horizon: no prior.pt in {prior_run} (train one with `lsp train prior --run-dir "
                              f"{prior_run}`, or name it with --prior-run-dir)")
        run_dir = Path(args.run_dir or Path("runs") / f"lowlevel_{args.preset}")
        task_kwargs["continuations"] = str(lowlevel.ensure_continuations(
            run_dir, _store_path(args), args.vae_run_dir, prior_run, args.horizon_steps).resolve())
    result = lowlevel.train_lowlevel(args, _store_path(args), task_kwargs)
    print_json(result) if args.json else print(json.dumps(result, indent=2))
    return 0 if result.get("improved", False) or args.preset != "tiny" else 1


DEMO_LOWLEVEL_UPDATES = 100    # V-MPO updates of the demo's run (about 40 s on 2 quiet cores; --quick: a quarter)
DEMO_HANG_GUARD_S = 600.0      # wall clock only against a hang: a busy machine is slower, never failed for it


def demo_lowlevel(args, out_dir: Path) -> dict:
    """A short distributed low-level run: router, V-MPO learner and 2 actors as processes, for a number of
    learner updates (work, not wall seconds: a busy machine takes longer and still passes)."""
    from services.launch import lowlevel_runs as lowlevel

    args.data = getattr(args, "store", None) or getattr(args, "data", None)
    args.task, args.latents = "tracking", "auto"
    args.vae_run_dir = getattr(args, "models_run", None)  # the demo's tiny VAE (models step) and its latents, if it ran
    args.preset, args.actors, args.envs_per_actor = "tiny", 2, 4
    args.updates, args.seconds = demo_budget(args, DEMO_LOWLEVEL_UPDATES), DEMO_HANG_GUARD_S
    args.run_dir = str(out_dir / "lowlevel")
    start = time.monotonic()
    result = lowlevel.train_lowlevel(args, _store_path(args), _task_kwargs(args), evaluate_steps=60, hang_guard=True)
    result["wall_s"] = round(time.monotonic() - start, 1)
    return result


DEMO_STEPS = [(60, "distributed low-level run (2 actors through the router)", demo_lowlevel)]
