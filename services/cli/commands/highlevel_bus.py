"""Distributed high-level SAC (issue 6 item 2): ``lsp highlevel actor`` and ``lsp highlevel spec``.

Run a router, ``lsp learner --algo sac --policy highlevel --obs-spec "$(lsp highlevel spec --vae-run R)"``
and N ``lsp highlevel actor --id i --vae-run R``; actors publish transitions on ``traj/<id>``, the
learner sends weights back on ``weights/highlevel``.

``lsp highlevel actor`` flags (stable; ``lsp up --algo sac`` passes them through):

- ``--method none|explore|options|repeat|regularize`` (default none; Section 3). The learner runs the
  matching ``lsp learner --algo sac --method ...`` (options/repeat: step-conditioned critic of
  length k = ``--set option_length=K``, default 2, broadcast to actors; regularize: the learner adds
  the prior term and needs ``--prior-checkpoint RUN_DIR`` or a prior service).
- ``--prior-connect ENDPOINT`` (repeatable): where ``lsp serve prior`` is reachable; default: this
  actor's own bus session (same router, same ``--run``). ``--prior-timeout-s S`` (default 1.0) per
  query; ``--prior-retry-s S`` (default 1.0) fall back without asking after a failure.
- ``--context C`` (default 1): last C latents that condition Explore's prior samples and that
  regularize actors send with each transition.
- ``--eps-start E``, ``--eps-anneal-samples N``, ``--poisson-lambda L``: Explore (Sec. 3.1); defaults
  from ``--preset`` (paper: 0.1 annealed over 10M samples, lambda 5). eps follows the learner's
  global sample count.

``lsp learner --algo sac`` adds ``--method`` (the same choices), ``--prior-checkpoint RUN_DIR`` or
``--prior-connect ENDPOINT`` (regularize's prior; default the bus endpoint, same run),
``--prior-timeout-s`` and ``--checkpoint-replay/--no-checkpoint-replay``; ``--set context=C``,
``--set delta_start=D``, ``--set delta_anneal_samples=N`` tune Regularize (Sec. 3.2).
"""
from __future__ import annotations

import argparse
import json
import logging

from services.bus.session import add_bus_flags


def _task_flags(p) -> None:
    p.add_argument("--vae-run", required=True, help="run dir holding vae.pt (frozen low level)")
    p.add_argument("--task", default="gototargets", help="kinematic transfer task (gototargets, gotosphere)")
    p.add_argument("--preset", default="tiny", choices=["paper", "tiny"], help="task settings of the transfer preset")


def register(cli) -> None:
    p = cli.command("highlevel", "actor", cmd_actor, help="high-level SAC actor: transfer task on the frozen kinematic "
                    "low level, transitions on traj/<id>")
    add_bus_flags(p)
    _task_flags(p)
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--batch-steps", type=int, default=16, help="env steps per transitions message")
    p.add_argument("--seed", type=int, default=None, help="default: the actor id")
    p.add_argument("--policy", default="highlevel", help="weights/<policy> to follow")
    p.add_argument("--max-batches", type=int, default=None)
    p.add_argument("--method", default="none", choices=["none", "explore", "options", "repeat", "regularize"],
                   help="prior integration (Section 3); the learner must run the same --method")
    p.add_argument("--prior-connect", action="append", default=None,
                   help="prior service endpoint (default: this actor's bus session, same run)")
    p.add_argument("--prior-timeout-s", type=float, default=1.0, help="per prior query")
    p.add_argument("--prior-retry-s", type=float, default=1.0, help="after a prior failure, fall back this long")
    p.add_argument("--context", type=int, default=1, help="c: latents conditioning the prior (1, 4, 8)")
    p.add_argument("--eps-start", type=float, default=None, help="Explore eps (default: the preset's, 0.1)")
    p.add_argument("--eps-anneal-samples", type=int, default=None, help="eps reaches 0 after this many global samples")
    p.add_argument("--poisson-lambda", type=float, default=None, help="mean prior segment length (default 5)")

    p = cli.command("highlevel", "spec", cmd_spec, help="print the ObsSpec JSON for `lsp learner --algo sac --obs-spec`")
    _task_flags(p)


def _task_overrides(args) -> dict:
    """The preset's task settings that this task's config has (as ``lsp train highlevel`` applies them)."""
    from lsp_core.envs import config
    from lsp_core.highlevel.harness import preset

    if args.task not in config.CONFIGS:
        raise SystemExit(f"lsp highlevel: unknown task {args.task!r}; choose from {sorted(config.CONFIGS)}")
    return preset(args.preset).task_settings(args.task)


def _explore_config(args):
    import dataclasses

    from lsp_core.highlevel.harness import preset

    given = {"eps_start": args.eps_start, "eps_anneal_samples": args.eps_anneal_samples,
             "poisson_lambda": args.poisson_lambda}
    return dataclasses.replace(preset(args.preset).explore, context=args.context,
                               **{k: v for k, v in given.items() if v is not None})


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
        raise SystemExit(f"lsp highlevel actor: {exc}") from None
    return serve(cfg, bus_cfg, args.vae_run, args.policy, _task_overrides(args), prior_cfg)


def cmd_spec(args) -> int:
    import dataclasses

    from services.actors.highlevel import obs_spec

    print(json.dumps(dataclasses.asdict(obs_spec(args.vae_run, args.task, _task_overrides(args)))))
    return 0


def add_sac_learner_flags(p) -> None:
    """``lsp learner --algo sac`` flags of the prior integrations (Section 3; see services.learner.sac)."""
    g = p.add_argument_group("high-level SAC (--algo sac)")
    g.add_argument("--method", default=None, choices=["none", "explore", "options", "repeat", "regularize"],
                   help="prior integration, as the actors' --method (options/repeat: step-conditioned critic, "
                   "k = --set option_length=K, default 2; regularize: prior term on the policy loss)")
    g.add_argument("--prior-checkpoint", default=None, help="regularize: run dir with prior.pt, used in-process")
    g.add_argument("--prior-connect", action="append", default=None,
                   help="regularize: prior service endpoint (default: the bus endpoint, same run)")
    g.add_argument("--prior-timeout-s", type=float, default=None, help="regularize: per prior query (default 1.0)")
    g.add_argument("--checkpoint-replay", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the replay in checkpoints (default: on for --preset tiny; paper's 5M replay is ~2.3 GB)")


def sac_learner_overrides(args) -> dict:
    """The SAC plug-in keys (services.learner.sac.PLUGIN_KEYS) the flags above set; {} for other algorithms."""
    from services.bus.session import bus_config_from_args

    given = {"method": args.method, "prior_checkpoint": args.prior_checkpoint, "prior_connect": args.prior_connect,
             "prior_timeout_s": args.prior_timeout_s, "checkpoint_replay": args.checkpoint_replay}
    given = {k: v for k, v in given.items() if v is not None}
    if args.algo != "sac":
        if given:
            raise SystemExit(f"lsp learner: {sorted(given)} apply to --algo sac only")
        return {}
    bus_cfg = bus_config_from_args(args)
    given.setdefault("prior_connect", list(bus_cfg.connect))
    given["prior_run"] = bus_cfg.run
    if bus_cfg.config_file:
        given["prior_zenoh_config"] = bus_cfg.config_file    # the prior session needs the same TLS identity
    return given
