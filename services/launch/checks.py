"""Checks a launcher runs before it starts anything (DESIGN.md "Launcher").

``lsp up`` and ``lsp actors`` validate the algorithm, preset, method, task, counts, the router endpoint
and the paths they were given, and raise :class:`~services.cli.common.ConfigError` naming the flag, so
a typo fails in a second with one line instead of a child restarting forever. What cannot be known
before a child runs (a bad ``--learner-arg``) makes that child exit with
:data:`~services.cli.common.EXIT_CONFIG`, which the supervisor does not restart.
"""
from __future__ import annotations

import os
import re
import socket
from pathlib import Path

from services.cli.common import ConfigError

UP_ALGOS = ("vmpo", "sac")        # vmpo: low-level pool (App. C.3); sac: high-level pool (App. C.4)
SAC_PRESETS = ("paper", "tiny")
ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def _choice(flag: str, value, allowed) -> None:
    if value not in allowed:
        raise ConfigError(f"{flag} {value!r} is not one of {', '.join(map(str, allowed))}")


def _at_least(flag: str, value, low: int) -> None:
    if value is not None and value < low:
        raise ConfigError(f"{flag} must be >= {low}, got {value}")


def check_endpoint(endpoint: str, must_be_free: bool) -> None:
    """``proto/host:port``; with ``must_be_free`` (we start the router there) a tcp port nobody listens on."""
    match = ENDPOINT.match(endpoint or "")
    if not match:
        raise ConfigError(f"--listen {endpoint!r} is not an endpoint like tcp/127.0.0.1:7447")
    proto, host, port = match.group(1), match.group(2).strip("[]"), int(match.group(3))
    if not 0 < port < 65536:
        raise ConfigError(f"--listen {endpoint!r}: port {port} is out of range")
    if must_be_free and proto == "tcp":
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family) as sock:
            if os.name == "posix":   # as the router's listener binds: TIME-WAIT sockets of a stopped run do not count
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, port))
                sock.listen(1)       # a port someone listens on is refused here even with SO_REUSEADDR
            except OSError as exc:
                raise ConfigError(f"--listen {endpoint}: cannot listen there ({exc.strerror}); is a router already "
                                  "running? use it with --no-router, or pick another port") from None


def check_run(run: str) -> None:
    from services.bus.session import BusConfig

    try:
        BusConfig(run=run)
    except ValueError as exc:
        raise ConfigError(f"--run: {exc}") from None


def check_run_dir(run_dir: Path) -> None:
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--run-dir {run_dir} exists and is not a directory")
    try:
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--run-dir {run_dir}: cannot create it ({exc.strerror})") from None


def check_task(task: str) -> None:
    from lsp_core.envs.config import CONFIGS

    _choice("--task", str(task).lower(), sorted(CONFIGS))


def check_store(args) -> None:
    """The tracking task's clip store (``--data`` / ``$LSP_DATA``) opens, and has latents when ``--latents yes``."""
    if (args.task or "tracking") != "tracking":
        return
    from services.cli.commands.data import open_store

    try:
        store = open_store(args.data)
    except SystemExit as exc:              # resolve_data's one-line message
        raise ConfigError(str(exc)) from None
    except Exception as exc:               # a damaged store: name it, do not start five children on it
        raise ConfigError(f"--data: the clip store cannot be opened: {exc}") from None
    vae_run = getattr(args, "vae_run_dir", None)
    if vae_run and getattr(args, "latents", "auto") != "no":       # the pair is refused here, before any child starts
        from lsp_core.mocap.store import LatentsMismatch, MissingLatentsError

        pair, view = f"--data {store.path} with --vae-run-dir {Path(vae_run).resolve()}", store.with_latents(vae_run)
        try:
            view.latents_meta(vae_run)
        except (LatentsMismatch, MissingLatentsError) as exc:
            raise ConfigError(f"{pair}: {exc}") from None
        if not view.has_latents():
            raise ConfigError(f"{pair}: some clips of the store have no latents in {view.latents_dir}; run "
                              f"`lsp encode --run-dir {Path(vae_run).resolve()} --data {store.path}`")
    elif getattr(args, "latents", "auto") == "yes" and not store.has_latents():
        raise ConfigError(f"--latents yes, but {store.path} holds no latents (write them with `lsp encode`)")


def check_vmpo(args) -> None:
    from services.learner.service import VMPO_PRESETS

    _choice("--preset", args.preset, sorted(VMPO_PRESETS))
    if getattr(args, "method", "none") not in (None, "none"):
        raise ConfigError(f"--method {args.method!r} applies to --algo sac only")
    check_task(args.task or "tracking")
    check_store(args)


def check_sac(args, serves_prior: bool = True) -> None:
    from services.launch.highlevel import DISTRIBUTED_METHODS, launch_from_args

    _choice("--preset", args.preset, SAC_PRESETS)
    _choice("--method", args.method, DISTRIBUTED_METHODS)
    check_task(args.task or "gototargets")
    try:
        launch = launch_from_args(args)
        if serves_prior:
            launch.check_prior()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def check_up(args, run_dir: Path) -> None:
    """Everything ``lsp up`` can check before it starts a process (ConfigError naming the flag)."""
    _choice("--algo", args.algo, UP_ALGOS)
    _at_least("--actors", args.actors, 0)
    _at_least("--envs-per-actor", args.envs_per_actor, 1)
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {args.seconds}")
    check_run(args.namespace)
    check_endpoint(args.listen, must_be_free=not args.no_router)
    (check_sac if args.algo == "sac" else check_vmpo)(args)
    check_run_dir(run_dir)


def check_actors(args) -> None:
    """What ``lsp actors`` can check before it starts its pool."""
    _at_least("--count", args.count, 1)
    _at_least("--start-id", args.start_id, 0)
    _at_least("--envs-per-actor", args.envs_per_actor, 1)
    _at_least("--unroll-len", getattr(args, "unroll_len", None), 1)
    if getattr(args, "kind", "lowlevel") == "highlevel":
        check_sac(args, serves_prior=False)      # the pool's actors query a prior service that runs elsewhere
    else:
        check_task(args.task or "tracking")
        check_store(args)
