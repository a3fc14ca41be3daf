"""What ``lsp up --algo sac`` and ``lsp actors --kind highlevel`` start (paper Section 3, App. C.4).

High-level training on one machine is a router, ``lsp serve prior`` (when the method queries the prior,
or always when ``--prior-run-dir`` is given), ``lsp learner --algo sac --policy highlevel --obs-spec ...``
and N ``lsp highlevel actor`` processes on a transfer task with the frozen kinematic low level. This
module turns a :class:`HighLevelLaunch` into :class:`~services.launch.supervisor.ChildSpec` argv lists; the
:class:`~services.launch.supervisor.Supervisor` runs and restarts them. The launch is saved to
``<run_dir>/highlevel_launch.json`` so ``lsp eval highlevel --run-dir`` knows the task and low level.
"""
from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

from lsp_core.highlevel.methods import DISTRIBUTED_METHODS, NO_PRIOR_METHODS
from lsp_core.highlevel.presets import SAC_PRESETS
from services.launch.supervisor import ChildSpec, lsp_argv

__all__ = ["DISTRIBUTED_METHODS", "NO_PRIOR_METHODS", "HighLevelLaunch", "make_children", "up_children", "pool_children"]
LAUNCH_FILE = "highlevel_launch.json"


@dataclass(frozen=True)
class HighLevelLaunch:
    """The high-level pieces of a launch: the frozen low level (``vae_run``), the transfer task and preset,
    the integration method and the prior to serve."""

    vae_run: str
    task: str = "gototargets"            # App. B transfer task, kinematic version
    preset: str = "paper"                # App. C.4 values; tiny for CI
    method: str = "none"                 # Section 3: none, explore, options, regularize; baseline repeat
    prior_run: str | None = None         # run dir with prior.pt (default: vae_run when the method needs a prior)
    envs_per_actor: int = 2

    def __post_init__(self) -> None:
        if not (Path(self.vae_run) / "vae.pt").is_file():
            raise ValueError(f"--vae-run-dir {self.vae_run!r} holds no vae.pt (train one with `lsp train vae`)")
        if self.method not in DISTRIBUTED_METHODS:
            raise ValueError(f"--method {self.method!r} is not one of {DISTRIBUTED_METHODS}")
        if self.preset not in SAC_PRESETS:
            raise ValueError(f"--preset {self.preset!r}: high-level SAC has presets {', '.join(SAC_PRESETS)}")
        if self.envs_per_actor < 1:
            raise ValueError(f"--envs-per-actor must be >= 1, got {self.envs_per_actor}")

    @property
    def serves_prior(self) -> bool:
        return self.prior_run is not None or self.method not in NO_PRIOR_METHODS

    @property
    def prior_checkpoint(self) -> str:
        return self.prior_run or self.vae_run

    def check_prior(self) -> None:
        """The prior service needs ``prior.pt`` in ``prior_checkpoint`` (ValueError naming it)."""
        if self.serves_prior and not (Path(self.prior_checkpoint) / "prior.pt").is_file():
            raise ValueError(f"--prior-run-dir {self.prior_checkpoint!r} holds no prior.pt (method {self.method!r} "
                             f"needs the prior service; train one with `lsp train prior`)")

    def method_argv(self) -> list[str]:
        """Flags selecting the method in ``lsp highlevel actor`` and ``lsp learner --algo sac`` (both default none)."""
        return [] if self.method == "none" else ["--method", self.method]


def launch_from_args(args) -> HighLevelLaunch:
    if not getattr(args, "vae_run_dir", None):
        raise ValueError("give --vae-run-dir DIR (the run with vae.pt: the frozen low level)")
    return HighLevelLaunch(vae_run=str(args.vae_run_dir), task=args.task or "gototargets", preset=args.preset,
                           method=args.method, prior_run=getattr(args, "prior_run_dir", None),
                           envs_per_actor=args.envs_per_actor)


def actor_children(launch: HighLevelLaunch, bus: list[str], logs: Path, num_actors: int, first_actor: int = 0,
                   policy: str = "highlevel", seed: int | None = None) -> list[ChildSpec]:
    """``lsp highlevel actor`` processes with ids ``first_actor ..``; seeds default to the actor id."""
    children = []
    for i in range(first_actor, first_actor + num_actors):
        argv = ["highlevel", "actor", "--id", str(i), "--vae-run-dir", launch.vae_run, "--task", launch.task, "--preset",
                launch.preset, "--envs", str(launch.envs_per_actor), "--policy", policy, *bus, *launch.method_argv()]
        if seed is not None:
            argv += ["--seed", str(seed + i)]
        children.append(ChildSpec(f"actor-{i}", lsp_argv(*argv), logs / f"actor-{i}.log"))
    return children


def obs_spec_json(launch: HighLevelLaunch) -> str:
    """The learner's ``--obs-spec``: the output of ``lsp highlevel spec`` with the actors' task settings."""
    out = subprocess.run(lsp_argv("highlevel", "spec", "--vae-run-dir", launch.vae_run, "--task", launch.task, "--preset",
                                  launch.preset), capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise ValueError(f"`lsp highlevel spec --vae-run-dir {launch.vae_run} --task {launch.task}` failed: "
                         f"{(out.stderr or out.stdout).strip()[-500:]}")
    return out.stdout.strip().splitlines()[-1]


def make_children(run: str, endpoint: str, run_dir: Path, launch: HighLevelLaunch, num_actors: int,
                  learner_args: list[str], router: bool = True, seed: int = 0) -> list[ChildSpec]:
    """Router (optional), prior service (when served), SAC learner and high-level actors; logs in ``run_dir/logs``.
    ``seed`` seeds the learner; actor ``i`` gets ``seed + i``."""
    launch.check_prior()
    bus = ["--namespace", run, "--connect", endpoint]
    logs = Path(run_dir) / "logs"
    children = []
    if router:
        children.append(ChildSpec("router", lsp_argv("router", "--listen", endpoint, "--namespace", run), logs / "router.log"))
    if launch.serves_prior:
        children.append(ChildSpec("prior", lsp_argv("serve", "prior", "--run-dir", launch.prior_checkpoint,
                                                    "--metrics-every-s", "1", *bus), logs / "prior.log"))
    learner = ["learner", *bus, "--run-dir", str(run_dir), "--algo", "sac", "--policy", "highlevel", "--preset",
               launch.preset, "--seed", str(seed), "--obs-spec", obs_spec_json(launch), *launch.method_argv(), *learner_args]
    children.append(ChildSpec("learner", lsp_argv(*learner), logs / "learner.log"))
    return children + actor_children(launch, bus, logs, num_actors, seed=seed)


def up_children(args, run_dir: Path) -> list[ChildSpec]:
    """``lsp up --algo sac``: the children, and ``highlevel_launch.json`` written to ``run_dir``."""
    import dataclasses

    from lsp_core.runio import write_json

    launch = launch_from_args(args)
    children = make_children(args.namespace, args.listen, run_dir, launch, args.actors, args.learner_arg,
                             router=not args.no_router, seed=getattr(args, "seed", 0))
    write_json(Path(run_dir) / LAUNCH_FILE, {**dataclasses.asdict(launch), "run": args.namespace, "endpoint": args.listen,
                                             "actors": args.actors})
    return children


def pool_children(args, bus_cfg, run_dir: Path) -> list[ChildSpec]:
    """``lsp actors --kind highlevel``: more high-level actors for a running ``lsp up --algo sac``."""
    from services.bus.session import bus_flags_to_argv

    launch = launch_from_args(args)
    return actor_children(launch, bus_flags_to_argv(bus_cfg), Path(run_dir) / "logs", args.count, args.start_id,
                          args.policy or "highlevel", args.seed)
