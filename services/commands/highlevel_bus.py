"""Distributed high-level SAC (issue 6 item 2): ``lsp highlevel actor`` and ``lsp highlevel spec``.

Run a router, ``lsp learner --algo sac --policy highlevel --obs-spec "$(lsp highlevel spec --vae-run R)"``
and N ``lsp highlevel actor --id i --vae-run R``; actors publish transitions on ``traj/<id>``, the
learner sends weights back on ``weights/highlevel``.
"""
from __future__ import annotations

import json
import logging

from services.bus import add_bus_flags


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

    p = cli.command("highlevel", "spec", cmd_spec, help="print the ObsSpec JSON for `lsp learner --algo sac --obs-spec`")
    _task_flags(p)


def _task_overrides(args) -> dict:
    """The preset's task settings that this task's config has (as ``lsp train highlevel`` applies them)."""
    import dataclasses

    from lsp_core.envs import config
    from lsp_core.highlevel.harness import preset

    if args.task not in config.CONFIGS:
        raise SystemExit(f"lsp highlevel: unknown task {args.task!r}; choose from {sorted(config.CONFIGS)}")
    names = {f.name for f in dataclasses.fields(config.CONFIGS[args.task])}
    return {k: v for k, v in preset(args.preset).task_overrides.items() if k in names}


def cmd_actor(args) -> int:
    from services.bus import bus_config_from_args
    from services.highlevel_actor import HighLevelActorConfig, serve

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = HighLevelActorConfig(actor_id=args.id, task=args.task, envs=args.envs, batch_steps=args.batch_steps,
                                   seed=args.id if args.seed is None else args.seed, max_batches=args.max_batches)
    except ValueError as exc:
        raise SystemExit(f"lsp highlevel actor: {exc}") from None
    return serve(cfg, bus_config_from_args(args), args.vae_run, args.policy, _task_overrides(args))


def cmd_spec(args) -> int:
    import dataclasses

    from services.highlevel_actor import obs_spec

    print(json.dumps(dataclasses.asdict(obs_spec(args.vae_run, args.task, _task_overrides(args)))))
    return 0
