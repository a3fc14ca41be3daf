"""``lsp up`` and ``lsp actors`` (docs/DESIGN.md "Launcher").

:class:`Supervisor` starts child processes in their own sessions (so Ctrl-C reaches only the
parent) that die with the launcher even when it is SIGKILLed (Linux ``PR_SET_PDEATHSIG``), restarts
a child that dies with exponential backoff, gives up on a child that exits with the configuration-error
code (or keeps dying right after starting) and then stops the launch, and stops everything with SIGTERM
then SIGKILL (actors first, then the prior service, the learner, the router). Flags are checked before
anything starts (:mod:`services.launch.checks`); what the run is doing is read by
:mod:`services.launch.status`. ``lsp up --algo sac`` builds its children in :mod:`services.launch.highlevel`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.launch.status import MONITOR_ROLES, StatusMonitor, read_status, status_line  # noqa: F401 (re-exported)

log = logging.getLogger("lsp.launcher")


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    log_path: Path | None = None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    backoff_s: float = 0.5
    next_start: float = 0.0
    started_at: float = 0.0
    env: dict = field(default_factory=dict)
    quick_exits: int = 0                      # exits in a row, each within healthy_after_s of its start
    gave_up: str | None = None                # why the supervisor stopped restarting it

    def log_tail(self, lines: int = 15) -> list[str]:
        """The last ``lines`` lines of the child's log (empty when it has none)."""
        if not self.log_path or not Path(self.log_path).is_file():
            return []
        with open(self.log_path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 16_384))
            text = f.read().decode("utf-8", "replace")
        return text.splitlines()[-lines:]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (tests and benchmarks on loopback)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def lsp_argv(*args: str) -> list[str]:
    """argv that runs ``lsp <args>`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def _prctl():
    """libc's ``prctl``, resolved in the parent: the child between fork and exec only calls it."""
    global _PRCTL
    if _PRCTL is None and sys.platform.startswith("linux"):
        import ctypes

        _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
    return _PRCTL


_PRCTL = None
PR_SET_PDEATHSIG = 1


def _die_with_parent(prctl, parent_pid: int) -> None:
    """In the child, before exec: its own session (Ctrl-C reaches only the launcher), and on Linux SIGKILL
    when the launcher's thread dies, even by SIGKILL (``prctl(PR_SET_PDEATHSIG)``), so no child outlives it."""
    os.setsid()
    if prctl is not None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent_pid:                    # the launcher died before prctl took effect
            os._exit(1)


class Supervisor:
    """Keeps a set of child processes running. ``start()``, then ``poll()`` periodically, ``stop()`` at the end.

    A child that exits with :data:`~services.cli.common.EXIT_CONFIG` (it cannot run as configured), or
    exits ``max_quick_exits`` times in a row within ``healthy_after_s`` of starting, is not restarted: it
    lands in :attr:`gave_up` and the launcher stops."""

    def __init__(self, children: list[ChildSpec], max_backoff_s: float = 30.0, healthy_after_s: float = 30.0,
                 max_quick_exits: int = 5) -> None:
        self.children = {c.name: c for c in children}
        self.max_backoff_s, self.healthy_after_s, self.max_quick_exits = max_backoff_s, healthy_after_s, max_quick_exits
        self.gave_up: list[ChildSpec] = []

    def _spawn(self, child: ChildSpec) -> None:
        out = open(child.log_path, "ab") if child.log_path else subprocess.DEVNULL
        preexec = functools.partial(_die_with_parent, _prctl(), os.getpid())
        child.proc = subprocess.Popen(child.argv, stdout=out, stderr=subprocess.STDOUT, preexec_fn=preexec,
                                      env={**os.environ, **child.env})
        if out is not subprocess.DEVNULL:
            out.close()
        child.started_at = time.monotonic()
        log.info("started %s (pid %d)", child.name, child.proc.pid)

    def start(self) -> None:
        for child in self.children.values():
            if child.log_path:
                Path(child.log_path).parent.mkdir(parents=True, exist_ok=True)
            self._spawn(child)

    def _exited(self, child: ChildSpec, now: float) -> None:
        from services.cli.common import EXIT_CONFIG

        code = child.proc.returncode
        if now - child.started_at > self.healthy_after_s:
            child.backoff_s, child.quick_exits = 0.5, 0       # it ran for a while: restart promptly
        else:
            child.quick_exits += 1
        if code == EXIT_CONFIG:
            child.gave_up = f"exited with code {code} (a configuration error: restarting cannot help)"
        elif child.quick_exits >= self.max_quick_exits:
            child.gave_up = (f"exited {child.quick_exits} times in a row within {self.healthy_after_s:.0f}s of starting "
                             f"(last code {code})")
        if child.gave_up:
            log.error("%s %s; not restarting it", child.name, child.gave_up)
            self.gave_up.append(child)
            return
        child.next_start = now + child.backoff_s
        log.warning("%s exited with code %s; restarting in %.1fs", child.name, code, child.backoff_s)

    def poll(self) -> list[str]:
        """Restart children that exited (after their backoff); returns names restarted now."""
        now, restarted = time.monotonic(), []
        for child in self.children.values():
            if child.proc is None or child.proc.poll() is None or child.gave_up:
                continue
            if child.next_start == 0.0:
                self._exited(child, now)
            elif now >= child.next_start:
                child.restarts += 1
                child.backoff_s = min(self.max_backoff_s, child.backoff_s * 2)
                child.next_start = 0.0
                self._spawn(child)
                restarted.append(child.name)
        return restarted

    def failure_report(self, command: str) -> str:
        """What the launcher prints when it stops because of :attr:`gave_up`: each child's reason and log tail."""
        lines = []
        for child in self.gave_up:
            lines.append(f"{command}: {child.name} {child.gave_up}; stopped everything.")
            tail = child.log_tail()
            if tail:
                lines.append(f"last lines of {child.log_path}:")
                lines.extend(f"  {line}" for line in tail)
        return "\n".join(lines)

    def exit_code(self) -> int:
        """0, or EXIT_CONFIG when a child gave up on its configuration, else 1."""
        from services.cli.common import EXIT_CONFIG

        if not self.gave_up:
            return 0
        return EXIT_CONFIG if any(c.proc.returncode == EXIT_CONFIG for c in self.gave_up) else 1

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM every child (actors first, router last), wait, then SIGKILL what is left."""
        order = sorted(self.children.values(), key=_stop_rank)
        for child in order:
            if child.proc is not None and child.proc.poll() is None:
                _signal_group(child.proc, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in order:
            if child.proc is None:
                continue
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0fs; killing it", child.name, timeout_s)
                _signal_group(child.proc, signal.SIGKILL)
                child.proc.wait(5)


STOP_ORDER = ("prior", "learner", "router")    # after the actors (any other name), in this order


def _stop_rank(child: ChildSpec) -> int:
    return next((i + 1 for i, prefix in enumerate(STOP_ORDER) if child.name.startswith(prefix)), 0)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def env_argv(args) -> list[str]:
    argv = ["--task", args.task, "--latents", args.latents]
    if getattr(args, "data", None):
        argv += ["--data", str(args.data)]
    if getattr(args, "vae_run_dir", None):
        argv += ["--vae-run-dir", str(Path(args.vae_run_dir).resolve())]
    return argv


def make_children(run: str, endpoint: str, run_dir: Path, num_actors: int, envs_per_actor: int, env_args: list[str],
                  learner_args: list[str], router: bool = True, first_actor: int = 0,
                  bus_argv: list[str] | None = None) -> list[ChildSpec]:
    """Router (optional), learner and actors as ``lsp`` child processes; logs in ``run_dir/logs``. ``bus_argv``
    (default: namespace and endpoint) are the children's bus flags, e.g. a pool's whole ``--zenoh-config --mode
    --connect`` set."""
    bus = bus_argv or ["--namespace", run, "--connect", endpoint]
    logs = Path(run_dir) / "logs"
    children = []
    if router:
        children.append(ChildSpec("router", lsp_argv("router", "--listen", endpoint, "--namespace", run), logs / "router.log"))
    if learner_args is not None:
        children.append(ChildSpec("learner", lsp_argv("learner", *bus, "--run-dir", str(run_dir), *env_args, *learner_args),
                                  logs / "learner.log"))
    for i in range(first_actor, first_actor + num_actors):
        children.append(ChildSpec(f"actor-{i}", lsp_argv("actor", "--id", str(i), "--envs-per-actor", str(envs_per_actor),
                                                         *bus, *env_args), logs / f"actor-{i}.log"))
    return children


def _open_monitor(stack: contextlib.ExitStack, bus_cfg, stop: threading.Event) -> "StatusMonitor | None":
    """One non-blocking attempt at the launcher's bus session (the router may be a child still starting)."""
    from services.bus.session import Bus, BusUnavailable

    try:
        bus = stack.enter_context(Bus(dataclasses.replace(bus_cfg, open_timeout_s=0.0), "launcher", str(os.getpid()), stop))
    except BusUnavailable:
        return None
    return StatusMonitor(bus)


def supervise(sup: Supervisor, bus_cfg, seconds: float | None, stop: threading.Event | None = None,
              every_s: float = 2.0, until=None) -> dict:
    """Poll ``sup`` and print a live status line until ``stop``, ``seconds``, ``until(snapshot)``, or a child
    the supervisor gave up on. Raises BusUnavailable when no router answers within ``bus_cfg.open_timeout_s``.

    Returns the last status snapshot."""
    from services.bus.session import ROUTER_HINT, BusUnavailable, StopOnSignal

    snap: dict = {}
    with StopOnSignal() as signalled, contextlib.ExitStack() as stack:
        stop = stop or signalled
        start = time.monotonic()
        monitor, next_try, last = None, 0.0, 0.0
        while not (stop.is_set() or signalled.is_set()):
            sup.poll()
            if sup.gave_up:
                break
            now = time.monotonic()
            if monitor is None and now >= next_try:
                monitor, next_try = _open_monitor(stack, bus_cfg, signalled), now + 0.5
                if monitor is None and now - start >= bus_cfg.open_timeout_s:
                    raise BusUnavailable(f"no router at {', '.join(bus_cfg.connect)} after {bus_cfg.open_timeout_s:g}s "
                                         f"({ROUTER_HINT})")
            if monitor is not None and now - last >= every_s:
                last = now
                try:                     # what peers say is shown, never fatal (DESIGN.md "Trust")
                    snap = monitor.snapshot()
                    print(status_line(snap), flush=True)
                    done = until is not None and until(snap)
                except Exception as exc:
                    log.warning("status line skipped: %s: %s", type(exc).__name__, str(exc)[:160])
                    done = False
                if done:
                    break
            if seconds is not None and now - start >= seconds:
                break
            signalled.wait(0.2)
        if monitor is not None:
            with contextlib.suppress(Exception):
                snap = monitor.snapshot()
    return snap


def _up_children(args, run_dir: Path) -> list[ChildSpec]:
    if args.algo == "sac":
        from services.launch import highlevel as highlevel_launch

        return highlevel_launch.up_children(args, run_dir)
    args.task = args.task or "tracking"
    learner_args = ["--algo", args.algo, "--preset", args.preset, *args.learner_arg]
    env_args = env_argv(args) + ["--seed", str(getattr(args, "seed", 0))]     # learner and actors (with their id)
    return make_children(args.namespace, args.listen, run_dir, args.actors, args.envs_per_actor, env_args,
                         learner_args, router=not args.no_router)


def _run_supervised(children: list[ChildSpec], bus_cfg, seconds: float | None, command: str) -> int:
    """Start ``children``, supervise them until Ctrl-C / ``seconds`` / a child given up on, stop them all.

    Returns 0, or (after printing :meth:`Supervisor.failure_report`) EXIT_CONFIG or 1."""
    sup = Supervisor(children)
    sup.start()
    try:
        supervise(sup, bus_cfg, seconds)
    finally:
        sup.stop()
    if sup.gave_up:
        print(sup.failure_report(command), file=sys.stderr, flush=True)
    return sup.exit_code()


def run_up(args) -> int:
    """``lsp up``: everything on this machine until Ctrl-C (or ``--seconds``); children stopped cleanly.

    ``--algo vmpo``: router, V-MPO learner, low-level actors. ``--algo sac``: router, the prior service
    (when the method needs it or ``--prior-run-dir`` is given), the SAC learner and high-level actors
    (:mod:`services.launch.highlevel`). Flags and paths are checked first (:mod:`services.launch.checks`)."""
    from services.bus.session import BusConfig
    from services.cli.common import ConfigError
    from services.launch.checks import check_up

    run_dir = Path(args.run_dir or Path("runs") / args.namespace)
    check_up(args, run_dir)
    try:
        children = _up_children(args, run_dir)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    code = _run_supervised(children, BusConfig(connect=[args.listen], run=args.namespace, open_timeout_s=args.timeout),
                           args.seconds, "lsp up")
    print(f"stopped; logs in {run_dir / 'logs'}")
    return code


def run_actor_pool(args) -> int:
    """``lsp actors --count N``: N local actor processes (``--kind highlevel``: high-level ones), restarted when they die."""
    from services.bus.session import bus_config_from_args, bus_flags_to_argv
    from services.cli.common import ConfigError
    from services.launch.checks import check_actors

    check_actors(args)
    try:
        bus_cfg = bus_config_from_args(args)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    run_dir = Path("runs") / bus_cfg.run
    if getattr(args, "kind", "lowlevel") == "highlevel":
        from services.launch import highlevel as highlevel_launch

        try:
            children = highlevel_launch.pool_children(args, bus_cfg, run_dir)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    else:
        args.task, args.policy = args.task or "tracking", args.policy or "lowlevel"
        extra = ["--seed", str(args.seed or 0), "--unroll-len", str(args.unroll_len), "--policy", args.policy]
        children = make_children(bus_cfg.run, bus_cfg.connect[0], run_dir, args.count, args.envs_per_actor,
                                 env_argv(args) + extra, None, router=False, first_actor=args.start_id,
                                 bus_argv=bus_flags_to_argv(bus_cfg))     # TLS config, mode, every endpoint
    return _run_supervised(children, bus_cfg, None, "lsp actors")
