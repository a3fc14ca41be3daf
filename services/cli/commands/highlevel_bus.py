"""Distributed high-level SAC (paper App. C.4; deploy/README.md): ``lsp highlevel actor`` and ``lsp highlevel spec``.

Run a router, ``lsp learner --algo sac --policy highlevel --obs-spec "$(lsp highlevel spec --vae-run-dir R)"``
and N ``lsp highlevel actor --id i --vae-run-dir R``; actors publish transitions on ``traj/<id>``, the
learner sends weights back on ``weights/highlevel``.

``lsp highlevel actor`` flags (stable; ``lsp up --algo sac`` passes them through):

- ``--method none|explore|options|repeat|regularize`` (default none; Section 3). The learner runs the
  matching ``lsp learner --algo sac --method ...`` (options/repeat: step-conditioned critic of
  length k = ``--set option_length=K``, default 2, broadcast to actors; regularize: the learner adds
  the prior term and needs ``--prior-run-dir DIR`` or a prior service).
- ``--prior-connect ENDPOINT`` (repeatable): where ``lsp serve prior`` is reachable; default: this
  actor's own bus session (same router, same ``--namespace``). ``--prior-timeout-s S`` (default 1.0) per
  query; ``--prior-retry-s S`` (default 1.0) fall back without asking after a failure.
- ``--context C`` (default: the learner's ``prior_context``, broadcast with its weights): last C latents
  that condition the prior (Explore, Options) and that regularize actors send; given, it must match.
- ``--eps-start E``, ``--eps-anneal-samples N``, ``--poisson-lambda L``: Explore (Sec. 3.1); defaults
  from ``--preset`` (paper: 0.1 annealed over 10M samples, lambda 5). eps follows the learner's
  global sample count.

``lsp learner --algo sac`` adds ``--method`` (the same choices), ``--prior-run-dir DIR`` or
``--prior-connect ENDPOINT`` (regularize's prior; default the bus endpoint, same run),
``--prior-timeout-s`` and ``--checkpoint-replay/--no-checkpoint-replay``; ``--set prior_context=C`` (c for
every method, sent to the actors; default the preset's, 1),
``--set delta_start=D``, ``--set delta_anneal_samples=N`` tune Regularize (Sec. 3.2).
"""
from __future__ import annotations

import argparse
import json
import logging

from lsp_core.highlevel.methods import DISTRIBUTED_METHODS
from services.bus.session import add_bus_flags
from services.cli.common import STAGE_PRESETS, ConfigError, add_preset_flag


def _task_flags(p) -> None:
    p.add_argument("--vae-run-dir", "--vae-run", dest="vae_run_dir", required=True, metavar="DIR",
                   help="run dir holding vae.pt (frozen low level)")
    p.add_argument("--task", default="gototargets", help="kinematic transfer task (gototargets, gotosphere)")
    add_preset_flag(p, "tiny", "task settings of the transfer preset", STAGE_PRESETS["highlevel"], "high-level SAC")


def register(cli) -> None:
    p = cli.command("highlevel", "actor", cmd_actor, help="high-level SAC actor: transfer task on the frozen kinematic "
                    "low level, transitions on traj/<id>",
                    example="lsp highlevel actor --id 0 --vae-run-dir runs/vae --method explore --namespace run1")
    add_bus_flags(p)
    _task_flags(p)
    p.add_argument("--id", type=int, required=True, help="actor id (traj/<id>)")
    p.add_argument("--envs", type=int, default=2, help="task instances stepped in lockstep")
    p.add_argument("--batch-steps", type=int, default=16, help="env steps per transitions message")
    p.add_argument("--seed", type=int, default=None, help="env and policy sampling seed (default: the actor id)")
    p.add_argument("--policy", default="highlevel", help="weights/<policy> to follow")
    p.add_argument("--max-batches", type=int, default=None, help="stop after this many messages (default: never)")
    p.add_argument("--method", default="none", choices=DISTRIBUTED_METHODS,
                   help="prior integration (Section 3); the learner must run the same --method")
    p.add_argument("--prior-connect", action="append", default=None,
                   help="prior service endpoint, repeatable (default: this actor's bus session, same namespace)")
    p.add_argument("--prior-timeout-s", type=float, default=1.0, help="per prior query")
    p.add_argument("--prior-retry-s", type=float, default=1.0, help="after a prior failure, fall back this long")
    p.add_argument("--context", type=int, default=None,
                   help="c: past latents conditioning the prior (1, 4, 8); default: the learner's prior_context")
    p.add_argument("--eps-start", type=float, default=None, help="Explore eps (default: the preset's, 0.1)")
    p.add_argument("--eps-anneal-samples", type=int, default=None,
                   help="eps reaches 0 after this many global samples (default: the preset's)")
    p.add_argument("--poisson-lambda", type=float, default=None, help="mean prior segment length (default 5)")

    p = cli.command("highlevel", "spec", cmd_spec, help="print the ObsSpec JSON for `lsp learner --algo sac --obs-spec`",
                    example="lsp highlevel spec --vae-run-dir runs/vae --task gototargets --preset tiny")
    _task_flags(p)


def _task_overrides(args) -> dict:
    """The preset's task settings that this task's config has (as ``lsp train highlevel`` applies them)."""
    from lsp_core.envs import config
    from lsp_core.highlevel.harness import preset

    if args.task not in config.CONFIGS:
        raise ConfigError(f"unknown task {args.task!r}; choose from {sorted(config.CONFIGS)}")
    return preset(args.preset).task_settings(args.task)


def _explore_config(args):
    import dataclasses

    from lsp_core.highlevel.harness import preset

    given = {"eps_start": args.eps_start, "eps_anneal_samples": args.eps_anneal_samples,
             "poisson_lambda": args.poisson_lambda}
    return dataclasses.replace(preset(args.preset).explore, **{k: v for k, v in given.items() if v is not None})


def cmd_actor(args) -> int:
    from services.bus.session import bus_config_from_args
    from services.actors.highlevel import HighLevelActorConfig, serve
    from services.prior.sources import PriorSourceConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        bus_cfg = bus_config_from_args(args)
        cfg = HighLevelActorConfig(actor_id=args.id, task=args.task, envs=args.envs, batch_steps=args.batch_steps,
                                   seed=args.id if args.seed is None else args.seed, max_batches=args.max_batches,
                                   method=args.method, context=args.context, explore=_explore_config(args))
        prior_cfg = PriorSourceConfig(connect=tuple(args.prior_connect or ()), run=bus_cfg.run,
                                      timeout_s=args.prior_timeout_s, retry_s=args.prior_retry_s,
                                      zenoh_config=bus_cfg.config_file)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return serve(cfg, bus_cfg, args.vae_run_dir, args.policy, _task_overrides(args), prior_cfg)


def cmd_spec(args) -> int:
    import dataclasses

    from services.actors.highlevel import obs_spec

    print(json.dumps(dataclasses.asdict(obs_spec(args.vae_run_dir, args.task, _task_overrides(args)))))
    return 0


def add_sac_learner_flags(p) -> None:
    """``lsp learner --algo sac`` flags of the prior integrations (Section 3; see services.learner.sac)."""
    g = p.add_argument_group("high-level SAC (--algo sac)", "the prior integrations on the learner side (paper Sec. 3)")
    g.add_argument("--method", default=None, choices=DISTRIBUTED_METHODS,
                   help="prior integration, as the actors' --method (options/repeat: step-conditioned critic, "
                   "k = --set option_length=K, default 2; regularize: prior term on the policy loss; default: none)")
    g.add_argument("--prior-run-dir", "--prior-checkpoint", dest="prior_run_dir", default=None, metavar="DIR",
                   help="regularize: run dir with prior.pt, used in-process (default: ask a prior service)")
    g.add_argument("--prior-connect", action="append", default=None,
                   help="regularize: prior service endpoint, repeatable (default: the bus endpoint, same namespace)")
    g.add_argument("--prior-timeout-s", type=float, default=None, help="regularize: per prior query (default 1.0)")
    g.add_argument("--checkpoint-replay", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the replay in checkpoints (default: on for --preset tiny; paper's 5M replay is ~2.3 GB)")


def sac_learner_overrides(args) -> dict:
    """The SAC plug-in keys (services.learner.sac.PLUGIN_KEYS) the flags above set; {} for other algorithms."""
    from services.bus.session import bus_config_from_args

    given = {"method": args.method, "prior_checkpoint": args.prior_run_dir, "prior_connect": args.prior_connect,
             "prior_timeout_s": args.prior_timeout_s, "checkpoint_replay": args.checkpoint_replay}
    given = {k: v for k, v in given.items() if v is not None}
    if args.algo != "sac":
        if given:
            raise ValueError(f"{sorted(given)} apply to --algo sac only")
        return {}
    bus_cfg = bus_config_from_args(args)
    given.setdefault("prior_connect", list(bus_cfg.connect))
    given["prior_run"] = bus_cfg.run
    if bus_cfg.config_file:
        given["prior_zenoh_config"] = bus_cfg.config_file    # the prior session needs the same TLS identity
    return given
