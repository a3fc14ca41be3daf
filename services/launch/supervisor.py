"""``lsp up`` and ``lsp status`` (docs/DESIGN.md "Launcher").

:class:`Supervisor` starts child processes in their own sessions (so Ctrl-C reaches only the
parent), restarts a child that dies with exponential backoff, and stops everything with SIGTERM
then SIGKILL (actors first, then the prior service, the learner, the router). :class:`StatusMonitor`
reads ``alive/**`` liveliness and ``metrics/**`` on the bus and aggregates per-actor and total env
steps/s, learner updates/s, version lag, losses, the mean return of recent episodes and the prior
service's queries/s. ``lsp up --algo sac`` builds its children in :mod:`services.launch.highlevel`.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("lsp.launcher")
MONITOR_ROLES = ("status", "launcher")          # onlookers, not services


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


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (tests and benchmarks on loopback)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def lsp_argv(*args: str) -> list[str]:
    """argv that runs ``lsp <args>`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


class Supervisor:
    """Keeps a set of child processes running. ``start()``, then ``poll()`` periodically, ``stop()`` at the end."""

    def __init__(self, children: list[ChildSpec], max_backoff_s: float = 30.0, healthy_after_s: float = 30.0) -> None:
        self.children = {c.name: c for c in children}
        self.max_backoff_s, self.healthy_after_s = max_backoff_s, healthy_after_s

    def _spawn(self, child: ChildSpec) -> None:
        out = open(child.log_path, "ab") if child.log_path else subprocess.DEVNULL
        child.proc = subprocess.Popen(child.argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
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

    def poll(self) -> list[str]:
        """Restart children that exited (after their backoff); returns names restarted now."""
        now, restarted = time.monotonic(), []
        for child in self.children.values():
            if child.proc is None or child.proc.poll() is None:
                continue
            if child.next_start == 0.0:
                if now - child.started_at > self.healthy_after_s:
                    child.backoff_s = 0.5          # it ran for a while: restart promptly
                child.next_start = now + child.backoff_s
                log.warning("%s exited with code %s; restarting in %.1fs", child.name, child.proc.returncode, child.backoff_s)
            elif now >= child.next_start:
                child.restarts += 1
                child.backoff_s = min(self.max_backoff_s, child.backoff_s * 2)
                child.next_start = 0.0
                self._spawn(child)
                restarted.append(child.name)
        return restarted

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


# What `lsp status` believes (DESIGN.md "Trust": monitors check what they read too). Rates above these are
# impossible on any machine this runs on (physics: ~2.9k control steps/s per core, docs/DESIGN.md "Measured
# ceilings"), so a metrics message claiming more is refused and counted, not shown.
PLAUSIBLE_MAX = {"env_steps_per_s": 1e6, "updates_per_s": 1e5, "unrolls_per_s": 1e5, "prior/queries_per_s": 1e7}


def implausible(role: str, values: dict) -> str | None:
    """Why a metrics message of ``role`` cannot be true (a forged or broken peer), or None: a rate beyond
    :data:`PLAUSIBLE_MAX`, or a negative rate."""
    for key, value in values.items():
        if isinstance(value, str):
            continue
        if key in PLAUSIBLE_MAX and not 0 <= value <= PLAUSIBLE_MAX[key]:
            return f"{key} = {value:g} is outside [0, {PLAUSIBLE_MAX[key]:g}]"
        if key.endswith("_per_s") and value < 0:
            return f"{key} = {value:g} is negative"
    return None


class StatusMonitor:
    """Latest metrics per (role, id) and the live services of one run, from a bus session.

    Metrics that fail :func:`implausible` are refused (``refused_metrics`` in the snapshot, with the last reason)."""

    def __init__(self, bus) -> None:
        from services.bus.session import AliveSet

        self.metrics: dict[tuple[str, str], dict] = {}
        self.seen_at: dict[tuple[str, str], float] = {}
        self.refused, self.refused_reason = 0, None
        self._lock = threading.Lock()
        self.alive = AliveSet(bus, "alive/**")
        bus.declare(bus.session.declare_subscriber("metrics/**", self._on_metrics))

    def _on_metrics(self, sample) -> None:
        from lsp_core import wire

        try:
            msg = wire.decode(sample.payload.to_bytes(), expect="metrics")
        except wire.WireError as exc:
            log.debug("ignored bad metrics on %s: %s", sample.key_expr, exc)
            return
        key, now, values = (msg["role"], msg["id"]), time.monotonic(), dict(msg["values"])
        why = implausible(msg["role"], values)
        if why is not None:
            with self._lock:
                self.refused, self.refused_reason = self.refused + 1, f"{msg['role']}/{msg['id']}: {why}"
            log.debug("refused metrics on %s: %s", sample.key_expr, why)
            return
        with self._lock:
            if msg["role"] == "prior" and key in self.metrics and now > self.seen_at[key]:
                done = values.get("prior/queries", 0) - self.metrics[key].get("prior/queries", 0)
                values["prior/queries_per_s"] = max(0.0, done) / (now - self.seen_at[key])
            self.metrics[key] = values
            self.seen_at[key] = now

    def snapshot(self) -> dict:
        """The ``lsp status --json`` object."""
        with self._lock:
            metrics = dict(self.metrics)
        alive = {tuple(key.split("/")[-2:]) for key in self.alive.alive}
        services = []
        for role, ident in sorted(alive | set(metrics)):
            if role in MONITOR_ROLES:
                continue
            entry = {"role": role, "id": ident, "alive": (role, ident) in alive}
            entry.update(metrics.get((role, ident), {}))
            services.append(entry)
        actors = [s for s in services if s["role"] == "actor" and s["alive"]]
        learner = next((s for s in services if s["role"] == "learner" and s["alive"]), {})
        versions = [s["policy_version"] for s in actors if "policy_version" in s]
        version = learner.get("policy_version")
        lags = [max(0, version - v) for v in versions] if version is not None else []   # metrics are ~1 s apart
        prior = next((s for s in services if s["role"] == "prior"), None)
        return {"services": services, "num_actors_alive": len(actors),
                "refused_metrics": self.refused, "refused_metrics_reason": self.refused_reason,
                "env_steps_per_s": float(sum(s.get("env_steps_per_s", 0.0) for s in actors)),
                "learner_updates": learner.get("learner/updates", 0),
                "learner_updates_per_s": learner.get("updates_per_s", 0.0),
                "policy_version": version,
                "version_lag": {"min": min(lags), "max": max(lags), "avg": sum(lags) / len(lags)} if lags else None,
                "losses": {k: v for k, v in learner.items() if k.startswith("loss/")},
                "episode_return": learner.get("rollout/episode_return"),
                "prior": None if prior is None else {"alive": prior["alive"], "queries": prior.get("prior/queries", 0),
                                                     "errors": prior.get("prior/errors", 0),
                                                     "queries_per_s": prior.get("prior/queries_per_s", 0.0)}}


def status_line(snap: dict) -> str:
    lag = snap["version_lag"]
    lag_text = f"{lag['min']}/{lag['avg']:.1f}/{lag['max']}" if lag else "-"
    alive = sum(s["alive"] for s in snap["services"])
    return (f"[{time.strftime('%H:%M:%S')}] alive {alive} (actors {snap['num_actors_alive']}) "
            f"env_steps/s {snap['env_steps_per_s']:.0f} updates {snap['learner_updates']} "
            f"({snap['learner_updates_per_s']:.2f}/s) version {snap['policy_version']} lag {lag_text} "
            f"loss/policy {snap['losses'].get('loss/policy', float('nan')):.3f}"
            + (f" return {snap['episode_return']:.2f}" if snap.get("episode_return") is not None else "")
            + (f" prior {'up' if snap['prior']['alive'] else 'DOWN'} {snap['prior']['queries_per_s']:.0f} q/s"
               if snap.get("prior") else ""))


def env_argv(args) -> list[str]:
    argv = ["--task", args.task, "--latents", args.latents]
    if getattr(args, "data", None):
        argv += ["--data", str(args.data)]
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


def supervise(sup: Supervisor, bus_cfg, seconds: float | None, stop: threading.Event | None = None,
              every_s: float = 2.0, until=None) -> dict:
    """Poll ``sup`` and print a live status line until ``stop``, ``seconds`` or ``until(snapshot)``.

    Returns the last status snapshot."""
    from services.bus.session import Bus, StopOnSignal

    snap: dict = {}
    with StopOnSignal() as signalled:
        stop = stop or signalled
        start = time.monotonic()
        with Bus(bus_cfg, "launcher", str(os.getpid()), signalled) as bus:
            monitor = StatusMonitor(bus)
            last = 0.0
            while not (stop.is_set() or signalled.is_set()):
                sup.poll()
                now = time.monotonic()
                if now - last >= every_s:
                    snap, last = monitor.snapshot(), now
                    print(status_line(snap), flush=True)
                    if until is not None and until(snap):
                        break
                if seconds is not None and now - start >= seconds:
                    break
                signalled.wait(0.2)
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


def run_up(args) -> int:
    """``lsp up``: everything on this machine until Ctrl-C (or ``--seconds``); children stopped cleanly.

    ``--algo vmpo``: router, V-MPO learner, low-level actors. ``--algo sac``: router, the prior service
    (when the method needs it or ``--prior-run-dir`` is given), the SAC learner and high-level actors
    (:mod:`services.launch.highlevel`)."""
    from services.bus.session import BusConfig

    run_dir = Path(args.run_dir or Path("runs") / args.namespace)
    try:
        children = _up_children(args, run_dir)
    except ValueError as exc:
        raise SystemExit(f"lsp up: {exc}") from None
    sup = Supervisor(children)
    sup.start()
    try:
        supervise(sup, BusConfig(connect=[args.listen], run=args.namespace), args.seconds)
    finally:
        sup.stop()
    print(f"stopped; logs in {run_dir / 'logs'}")
    return 0


def run_actor_pool(args) -> int:
    """``lsp actors --count N``: N local actor processes (``--kind highlevel``: high-level ones), restarted when they die."""
    from services.bus.session import bus_config_from_args, bus_flags_to_argv

    bus_cfg = bus_config_from_args(args)
    run_dir = Path("runs") / bus_cfg.run
    if getattr(args, "kind", "lowlevel") == "highlevel":
        from services.launch import highlevel as highlevel_launch

        try:
            children = highlevel_launch.pool_children(args, bus_cfg, run_dir)
        except ValueError as exc:
            raise SystemExit(f"lsp actors --kind highlevel: {exc}") from None
    else:
        args.task, args.policy = args.task or "tracking", args.policy or "lowlevel"
        extra = ["--seed", str(args.seed or 0), "--unroll-len", str(args.unroll_len), "--policy", args.policy]
        children = make_children(bus_cfg.run, bus_cfg.connect[0], run_dir, args.count, args.envs_per_actor,
                                 env_argv(args) + extra, None, router=False, first_actor=args.start_id,
                                 bus_argv=bus_flags_to_argv(bus_cfg))     # TLS config, mode, every endpoint
    sup = Supervisor(children)
    sup.start()
    try:
        supervise(sup, bus_cfg, None)
    finally:
        sup.stop()
    return 0


def read_status(bus_cfg, wait_s: float) -> dict:
    """Listen on the run's namespace for ``wait_s`` seconds and return :meth:`StatusMonitor.snapshot`."""
    from services.bus.session import Bus

    with Bus(bus_cfg, "status", str(os.getpid())) as bus:
        monitor = StatusMonitor(bus)
        time.sleep(wait_s)
        snap = monitor.snapshot()
    return snap
