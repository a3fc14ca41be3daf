"""Bus plumbing shared by every service (docs/DESIGN.md "services", key space table).

- :class:`BusConfig` / :func:`add_bus_flags`: a Zenoh session from ``--mode --connect --listen
  --namespace``; the run name is the Zenoh ``namespace`` so runs on one router never see each other;
  multicast scouting is off unless ``--scouting`` is given.
- :class:`Bus`: opens the session (retrying while the router is not up yet), declares the
  service's liveliness token ``alive/<role>/<id>``, publishes ``metrics/<role>/<id>``, and
  undeclares and closes on exit. Zenoh clients reconnect by themselves when the router restarts.
- :class:`StopOnSignal`: SIGTERM/SIGINT only set an Event that the service loop checks.
- Zenoh adapters of the actor/learner interfaces: :class:`ZenohWeightsSource`,
  :class:`ZenohTrajectorySink`, :class:`WeightsServer`, :class:`TrajectoryInbox`.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import re
import signal
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Callable

from lsp_core import wire

log = logging.getLogger("lsp.bus")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROUTER_HINT = "is a router up there? start one with `lsp router --listen ENDPOINT` or `lsp up`, or pass --connect"


class BusUnavailable(ConnectionError):
    """No Zenoh session could be opened before the deadline (``BusConfig.open_timeout_s``); ``lsp`` prints
    the message, which names the endpoints and a hint, on one line and exits 1."""


@dataclass
class BusConfig:
    mode: str = "client"                       # actors are clients behind a router (docs/DESIGN.md)
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: list[str] = field(default_factory=list)
    run: str = "default"                       # Zenoh namespace
    scouting: bool = False                     # multicast scouting
    config_file: str | None = None             # a Zenoh json5 file applied first (TLS, auth)
    open_timeout_s: float = 60.0               # how long to wait for a router before BusUnavailable

    def __post_init__(self) -> None:
        if not 0 <= self.open_timeout_s <= 1e9:
            raise ValueError(f"BusConfig.open_timeout_s (--timeout) must be in [0, 1e9] s, got {self.open_timeout_s}")
        if self.mode not in ("client", "peer", "router"):
            raise ValueError(f"BusConfig.mode must be client, peer or router, got {self.mode!r}")
        if not isinstance(self.run, str) or not wire.NAME_PATTERN.fullmatch(self.run):
            raise ValueError(f"--namespace {str(self.run)[:80]!r} must be a plain name: one path segment of letters, "
                             "digits, _ . - (not starting with . or -), at most 64 characters")
        if self.config_file is not None:
            check_zenoh_config_file(self.config_file)


def check_zenoh_config_file(path: str) -> None:
    """ValueError naming ``--zenoh-config`` and Zenoh's own parse error when ``path`` is missing or does not load."""
    import zenoh

    if not os.path.isfile(path):
        raise ValueError(f"--zenoh-config {path}: no such file")
    try:
        zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh.ZError, or an OSError reading it
        text = re.sub(r" at \S+\.rs:\d+\.?$", "", " ".join(str(exc).split()))     # not the binding's source line
        raise ValueError(f"--zenoh-config {path} does not load: {text[:300]}") from None


def add_bus_flags(parser, mode: str = "client", timeout_s: float = 60.0) -> None:
    """The bus flags of a command; ``timeout_s`` is its ``--timeout`` default (one-shot commands: a few seconds)."""
    group = parser.add_argument_group("bus", "the Zenoh session of this process (docs/DESIGN.md \"services\")")
    group.add_argument("--mode", default=mode, choices=["client", "peer", "router"], help="Zenoh mode")
    group.add_argument("--connect", action="append", default=None,
                       help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT}; none in router mode)")
    group.add_argument("--listen", action="append", default=None, help="endpoint to listen on, repeatable (default: none)")
    group.add_argument("--namespace", "--run", dest="namespace", default="default", metavar="NAME",
                       help="the run's Zenoh namespace; two runs on one router never see each other")
    group.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")
    group.add_argument("--zenoh-config", default=os.environ.get("LSP_ZENOH_CONFIG") or None,
                       help="Zenoh json5 config file applied before the flags: TLS, this service's login "
                       "(default: $LSP_ZENOH_CONFIG, else none; see deploy/zenoh/)")
    group.add_argument("--timeout", type=float, default=timeout_s, metavar="SECONDS",
                       help=f"give up when no router answers within this long (default {timeout_s:g})")


def bus_config_from_args(args) -> BusConfig:
    connect = args.connect if args.connect is not None else ([] if args.mode == "router" else [DEFAULT_ENDPOINT])
    return BusConfig(mode=args.mode, connect=connect, listen=args.listen or [], run=args.namespace,
                     scouting=args.scouting, config_file=args.zenoh_config,
                     open_timeout_s=BusConfig.open_timeout_s if getattr(args, "timeout", None) is None else args.timeout)


def bus_flags_to_argv(cfg: BusConfig) -> list[str]:
    """The command-line flags that reproduce ``cfg`` (the launcher passes them to children)."""
    argv = ["--mode", cfg.mode, "--namespace", cfg.run]
    for ep in cfg.connect:
        argv += ["--connect", ep]
    for ep in cfg.listen:
        argv += ["--listen", ep]
    if cfg.scouting:
        argv.append("--scouting")
    if cfg.config_file:
        argv += ["--zenoh-config", cfg.config_file]
    return argv


def make_zenoh_config(cfg: BusConfig, namespace: bool = True):
    import zenoh

    zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting))
    if cfg.connect:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if namespace and cfg.mode != "router":
        zc.insert_json5("namespace", json.dumps(cfg.run))
    return zc


def why_no_session(endpoints: list[str]) -> str:
    """Why a Zenoh session did not open: nothing listens at the endpoints yet, or a router listens there but
    refused this session (Zenoh reports both alike), which means a TLS handshake or login that does not match."""
    import socket

    for ep in endpoints:
        proto, _, address = ep.partition("/")
        host, _, port = address.split("#", 1)[0].rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                return (f"the router at {ep} is up but refused this session: a TLS handshake (CA, the certificate's "
                        "name or IP) or a login (user/password) that does not match its config; check --zenoh-config")
        except OSError:
            continue
    return f"no router at {endpoints} yet"


class StopOnSignal:
    """``with StopOnSignal() as stop:`` -- SIGINT/SIGTERM set ``stop`` (an Event); handlers restored on exit."""

    def __init__(self, *signals: int) -> None:
        self.signals = signals or (signal.SIGINT, signal.SIGTERM)
        self.event = threading.Event()
        self._previous: dict[int, object] = {}

    def __enter__(self) -> threading.Event:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self.event

    def _handle(self, signum, frame) -> None:
        log.info("received %s: finishing the current step", signal.Signals(signum).name)
        self.event.set()

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class Bus:
    """One Zenoh session for one service: liveliness, metrics, clean close. Use as a context manager."""

    def __init__(self, cfg: BusConfig, role: str, ident: str, stop: threading.Event | None = None) -> None:
        self.cfg, self.role, self.ident = cfg, role, str(ident)
        self.stop = stop or threading.Event()
        self.session = None
        self._declared: list = []
        self._metrics_pub = None

    def __enter__(self) -> "Bus":
        self.session = self._open()
        if self.session is None:
            if self.stop.is_set():
                raise BusUnavailable(f"stopped while waiting for a router at {', '.join(self.cfg.connect)}")
            raise BusUnavailable(f"no router at {', '.join(self.cfg.connect)} after {self.cfg.open_timeout_s:g}s "
                                 f"({ROUTER_HINT})")
        token = self.session.liveliness().declare_token(f"alive/{self.role}/{self.ident}")
        self._declared.append(token)
        self._metrics_pub = self.declare(self.session.declare_publisher(f"metrics/{self.role}/{self.ident}"))
        return self

    def _open(self):
        """A session, retrying (logged at debug level; one info line after 10 s, one warning at once when a router
        listens but refuses this session: :func:`why_no_session`) until the deadline; None then."""
        import zenoh

        start = time.monotonic()
        deadline, delay, told, refused_told = start + self.cfg.open_timeout_s, 0.1, False, False
        while not self.stop.is_set():
            try:
                return zenoh.open(make_zenoh_config(self.cfg))
            except zenoh.ZError as exc:
                now = time.monotonic()
                if now >= deadline:
                    return None
                reason = why_no_session(self.cfg.connect)
                if "refused this session" in reason and not refused_told:
                    refused_told = True       # a TLS or login mismatch does not fix itself: say so at once
                    log.warning("%s %s: %s (%s)", self.role, self.ident, reason, str(exc).split(" at ")[0])
                log.debug("%s %s: %s (%s); retrying in %.1fs", self.role, self.ident, reason,
                          str(exc).split(" at ")[0], delay)
                if not told and now - start >= 10.0:
                    told = True
                    log.info("%s %s: still waiting for a router at %s (up to %.0fs)", self.role, self.ident,
                             self.cfg.connect, self.cfg.open_timeout_s)
                self.stop.wait(min(delay, max(0.0, deadline - now)))
                delay = min(2.0, delay * 2)
        return None

    def declare(self, entity):
        """Remember a publisher/subscriber/queryable so that :meth:`close` undeclares it; returns it."""
        self._declared.append(entity)
        return entity

    def publish_metrics(self, values: dict) -> None:
        self._metrics_pub.put(wire.encode("metrics", role=self.role, id=self.ident, values=wire.sendable_metrics(values)))

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as exc:  # undeclaring on a half-closed session must not stop the rest
                log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __exit__(self, *exc) -> None:
        self.close()


class _RateLimitedLog:
    """Logs at most one line per key every ``every_s`` seconds (bad peers can be chatty)."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s, self._last = every_s, {}

    def warning(self, key: str, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= self.every_s:
            self._last[key] = now
            log.warning(msg, *args)


class AliveSet:
    """The set of live liveliness tokens under ``pattern`` (e.g. ``alive/learner/*``), kept current."""

    def __init__(self, bus: Bus, pattern: str) -> None:
        import zenoh

        self.alive: set[str] = set()
        self._kind_put = zenoh.SampleKind.PUT

        def on_change(sample) -> None:
            key = str(sample.key_expr)
            if sample.kind == self._kind_put:
                self.alive.add(key)
            else:
                self.alive.discard(key)
        bus.declare(bus.session.liveliness().declare_subscriber(pattern, on_change, history=True))


def replaces(current: dict | None, offered: dict, restarted: bool = False) -> bool:
    """Whether weights ``offered`` supersede ``current`` (DESIGN.md "Trust").

    Weights come from one learner identity (``learner_id``, persisted in the run directory: the first weights an
    actor takes fix it; another identity never replaces them). Within one learner process (``incarnation``) only
    a higher version supersedes. A new incarnation of the same learner -- restarted from its checkpoint, so
    usually at a lower version -- supersedes only once the learner's liveliness token has changed since the held
    weights were taken (``restarted``): a restart always declares a new token, a peer that merely claims a new
    incarnation does not make the running learner's token change.
    """
    if current is None:
        return True
    if offered.get("learner_id") != current.get("learner_id"):
        return False
    if offered.get("incarnation") == current.get("incarnation"):
        return offered["version"] > current["version"]
    return restarted


class ZenohWeightsSource:
    """WeightsSource on the bus: a subscriber on ``weights/<policy>`` plus a query to the learner's
    queryable for late joiners. ``latest()`` never blocks; ``fetch(timeout_s)`` asks the queryable.

    ``validate(msg)`` (e.g. :func:`services.actors.weights_check.check_weights` for the actor's network) runs on
    every decoded message before it may supersede the held weights; a ValueError refuses it. ``counts`` holds
    ``refused_wire`` (not a valid message), ``refused_arch`` (does not fit the network), ``refused_identity``
    (another learner id) and ``held_back`` (a new incarnation that arrived while no learner token changed; taken if
    a learner token is declared within ``PENDING_S``, else dropped).
    """

    PENDING_S = 2.0

    def __init__(self, bus: Bus, policy: str = "lowlevel", validate: Callable[[dict], None] | None = None) -> None:
        import zenoh

        self.bus, self.key, self.validate = bus, f"weights/{policy}", validate
        self._lock = threading.Lock()
        self._latest: dict | None = None
        self._pending: dict | None = None
        self._events, self._events_at_adoption = 0, 0
        self.counts: collections.Counter = collections.Counter()
        self._log = _RateLimitedLog()
        self._kind_put = zenoh.SampleKind.PUT
        bus.declare(bus.session.liveliness().declare_subscriber("alive/learner/*", self._on_learner, history=True))
        bus.declare(bus.session.declare_subscriber(self.key, lambda sample: self._offer(sample.payload.to_bytes(), "put")))

    @property
    def refused(self) -> int:
        """Weights messages refused for any reason."""
        return self.counts["refused_wire"] + self.counts["refused_arch"] + self.counts["refused_identity"]

    def _on_learner(self, sample) -> None:
        """A learner token came or went. A new incarnation's weights that arrived just before its token (within
        ``PENDING_S``) are taken now; older held-back weights are dropped (a restart declares its token first)."""
        with self._lock:
            self._events += 1
            pending, self._pending = self._pending, None
            if pending is not None and sample.kind == self._kind_put and time.monotonic() - pending[1] < self.PENDING_S \
                    and replaces(self._latest, pending[0], restarted=True):
                self._adopt(pending[0])

    def _adopt(self, msg: dict) -> None:
        if self._latest is not None and msg["version"] <= self._latest["version"]:
            log.info("%s: a restarted learner (resumed at version %d, held %d); following it", self.key,
                     msg["version"], self._latest["version"])
        self._latest, self._events_at_adoption = msg, self._events

    def _offer(self, data: bytes, origin: str) -> None:
        try:
            msg = wire.decode(data, expect="weights")
        except wire.WireError as exc:
            self.counts["refused_wire"] += 1
            self._log.warning(origin, "refused weights from %s (%s): %s", self.key, origin, exc)
            return
        try:
            if self.validate is not None:
                self.validate(msg)
        except ValueError as exc:
            self.counts["refused_arch"] += 1
            self._log.warning(f"{origin}:arch", "refused weights from %s (%s): %s", self.key, origin, exc)
            return
        with self._lock:
            if self._latest is not None and msg.get("learner_id") != self._latest.get("learner_id"):
                self.counts["refused_identity"] += 1
                self._log.warning(f"{origin}:id", "refused weights on %s from learner id %r (following %r)", self.key,
                                  msg.get("learner_id"), self._latest.get("learner_id"))
            elif replaces(self._latest, msg, restarted=self._events > self._events_at_adoption):
                self._adopt(msg)
            elif msg.get("incarnation") != self._latest.get("incarnation"):
                self.counts["held_back"] += 1          # adopted if a learner token is declared soon (a restart)
                self._pending = (msg, time.monotonic())

    def fetch(self, timeout_s: float = 2.0) -> bool:
        """Query the learner for its current weights; True when a valid reply arrived."""
        got = False
        for reply in self.bus.session.get(self.key, timeout=timeout_s):
            if reply.ok is not None:
                self._offer(reply.ok.payload.to_bytes(), "query")
                got = True
        return got

    def latest(self) -> dict | None:
        with self._lock:
            return self._latest


class ZenohTrajectorySink:
    """TrajectorySink on the bus: ``put(fields)`` encodes an unroll and publishes it on ``traj/<actor>``."""

    def __init__(self, bus: Bus, actor_id: int, kind: str = "unroll") -> None:
        import zenoh

        self.kind = kind                                 # wire kind: unroll (V-MPO) or transitions (SAC)
        block = zenoh.CongestionControl.BLOCK            # back-pressure instead of silently dropping unrolls
        self.pub = bus.declare(bus.session.declare_publisher(f"traj/{actor_id}", congestion_control=block))
        self.bytes_sent = 0
        self.messages_sent = 0
        self.learners = AliveSet(bus, "alive/learner/*")

    def ready(self) -> bool:
        """True while a learner's liveliness token is visible (actors wait while the learner is down)."""
        return bool(self.learners.alive)

    def put(self, unroll: dict) -> None:
        data = wire.encode(self.kind, **unroll)
        self.pub.put(data)
        self.bytes_sent += len(data)
        self.messages_sent += 1


class WeightsServer:
    """Learner side of ``weights/<policy>``: publishes new versions and answers queries with the latest."""

    def __init__(self, bus: Bus, policy: str = "lowlevel", learner_id: str | None = None) -> None:
        self.key = f"weights/{policy}"
        self._latest: bytes | None = None
        self.version = -1
        self.incarnation = uuid.uuid4().hex         # this learner process (see :func:`replaces`)
        self.learner_id = learner_id                # this run's learner (runs/<name>/learner_id)
        self.pub = bus.declare(bus.session.declare_publisher(self.key))
        bus.declare(bus.session.declare_queryable(self.key, self._answer))

    def _answer(self, query) -> None:
        data = self._latest
        if data is not None:
            query.reply(self.key, data)

    def publish(self, version: int, arch: dict, params: dict, schedule: dict | None = None) -> int:
        """Encode and broadcast (``schedule``: the learner's schedule state, wire field of its own); returns bytes."""
        extra = {"schedule": schedule} if schedule else {}
        if self.learner_id:
            extra["learner_id"] = self.learner_id
        data = wire.encode("weights", policy=self.key.split("/", 1)[1], version=int(version), arch=arch, params=params,
                           incarnation=self.incarnation, **extra)
        self._latest, self.version = data, int(version)
        self.pub.put(data)
        return len(data)


class TrajectoryInbox:
    """Learner side of ``traj/*``: validates every message in the Zenoh callback and queues good ones.

    Malformed, oversized or wrong-schema messages are dropped, counted and logged (rate-limited);
    when the queue is full the oldest unroll is dropped and counted. :meth:`take_receive_gap` is the longest
    silence between two arriving messages since the last call (timed in the Zenoh callback, so a long training
    step of the learner's loop does not count as one): the learner's ``learner/receive_gap_max_s``.
    """

    def __init__(self, bus: Bus, capacity: int = 1024, kind: str = "unroll") -> None:
        self.kind = kind                                 # the wire kind this learner accepts
        self.queue: collections.deque = collections.deque(maxlen=capacity)
        self.cond = threading.Condition()
        self.counts = collections.Counter()
        self._log = _RateLimitedLog()
        self._last_arrival = time.monotonic()
        self._gap_max = 0.0
        bus.declare(bus.session.declare_subscriber("traj/*", self._on_sample))

    def take_receive_gap(self) -> float:
        """The longest time without an arriving message since the previous call (the silence up to now included)."""
        with self.cond:
            gap, self._gap_max = max(self._gap_max, time.monotonic() - self._last_arrival), 0.0
        return gap

    def _on_sample(self, sample) -> None:
        data = sample.payload.to_bytes()
        key = str(sample.key_expr)
        with self.cond:
            now = time.monotonic()
            self._gap_max, self._last_arrival = max(self._gap_max, now - self._last_arrival), now
        try:
            msg = wire.decode(data, expect=self.kind)
        except wire.WireError as exc:
            self.counts["dropped_bad"] += 1
            if exc.field == "schema":
                self.counts["refused_schema"] += 1
                self._log.warning(f"{key}:schema", "refused message on %s: peer speaks another schema (%s)", key, exc)
            else:
                self._log.warning(f"{key}:{exc.field}", "dropped malformed message on %s: %s", key, exc)
            return
        with self.cond:
            if len(self.queue) == self.queue.maxlen:
                self.counts["dropped_overflow"] += 1
            self.queue.append(msg)
            self.counts["received"] += 1
            self.counts["bytes"] += len(data)
            self.cond.notify_all()

    def pop_all(self, timeout_s: float) -> list[dict]:
        """Every queued unroll (waiting up to ``timeout_s`` for the first)."""
        with self.cond:
            if not self.queue:
                self.cond.wait(timeout_s)
            items = list(self.queue)
            self.queue.clear()
        return items
