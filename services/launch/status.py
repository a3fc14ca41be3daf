"""What a run is doing, read off the bus: ``lsp status`` (one-shot, ``--json`` or ``--watch``) and the
launcher's periodic line (docs/DESIGN.md "Launcher": the system shows its own health).

:class:`StatusMonitor` reads ``alive/**`` liveliness and ``metrics/**`` on the bus into a :class:`StatusBook`,
which aggregates per-actor and total env steps/s, learner updates/s, version lag, losses, the mean return of
recent episodes, the age of the learner's last checkpoint and the prior service's queries/s. Every message is
checked as the ``metrics`` wire kind first; a refused one is counted and shown, never raised.
:func:`status_table` draws it as a compact table with rounded numbers.
"""
from __future__ import annotations

import collections
import logging
import os
import threading
import time

log = logging.getLogger("lsp.launcher")
MONITOR_ROLES = ("status", "launcher")          # onlookers, not services
STALE_AFTER_S = 4.0       # no metrics for this long: "stale" (actors, learner and router report every ~1 s)
FIRST_STALE_S = 15.0      # a service heard once (its period unknown yet) is stale after this long


MAX_SERVICES = 1024       # (role, id) pairs remembered; metrics of more are refused (a flood of forged ids)
FORGET_GONE_S = 120.0     # metrics of a service without a liveliness token are forgotten after this long
MAX_REASON = 160          # characters of a refusal reason kept for the table


def metrics_key(key_expr: str) -> tuple[str, str] | None:
    """(role, id) of a ``[<namespace>/]metrics/<role>/<id>`` key, or None for any other key."""
    parts = key_expr.split("/")
    if len(parts) < 3 or parts[-3] != "metrics":
        return None
    return parts[-2], parts[-1]


class StatusBook:
    """What a monitor believes, without a bus: :meth:`take` one metrics message (its key and bytes) at a time,
    :meth:`snapshot` with the liveliness keys seen alive.

    A message is decoded as the ``metrics`` wire kind (schema, types and bounds: :mod:`lsp_core.wire`); role and id
    come from the key, and a body that names another is refused, as is a new (role, id) beyond
    :data:`MAX_SERVICES`. Refused messages are counted (``refused_metrics``, with the last reason) and shown, never
    raised. A service whose last metrics are older than ``stale_after_s`` is ``stale`` (see the module docstring)."""

    def __init__(self, stale_after_s: float = STALE_AFTER_S) -> None:
        if not stale_after_s > 0:
            raise ValueError(f"StatusMonitor.stale_after_s (--stale-after-s) must be > 0, got {stale_after_s}")
        self.stale_after_s = stale_after_s
        self.metrics: dict[tuple[str, str], dict] = {}
        self.seen_at: dict[tuple[str, str], float] = {}
        self.gaps: dict[tuple[str, str], collections.deque] = {}      # the last few gaps between metrics messages
        self.refused, self.refused_reason = 0, None
        self._lock = threading.Lock()

    def _refuse(self, key_expr: str, why: str) -> None:
        with self._lock:
            self.refused, self.refused_reason = self.refused + 1, f"{key_expr[:48]}: {why}"[:MAX_REASON]
        log.debug("refused metrics on %s: %s", key_expr[:96], why[:MAX_REASON])

    def take(self, key_expr: str, payload: bytes, now: float | None = None) -> bool:
        """Record one message; False (counted) when it is refused."""
        from lsp_core import wire

        now = time.monotonic() if now is None else now
        key = metrics_key(key_expr)
        try:
            msg = wire.decode(payload, expect="metrics")
        except wire.WireError as exc:
            self._refuse(key_expr, str(exc))
            return False
        if key is None or key != (msg["role"], msg["id"]):
            self._refuse(key_expr, f"the body names {msg['role']}/{msg['id']}, not the key's service")
            return False
        values = dict(msg["values"])
        with self._lock:
            if key not in self.metrics and len(self.metrics) >= MAX_SERVICES:
                self.refused += 1
                self.refused_reason = f"{key_expr[:48]}: more than {MAX_SERVICES} services"
                return False
            if key[0] == "prior" and key in self.metrics and now > self.seen_at[key]:
                done = values.get("prior/queries", 0) - self.metrics[key].get("prior/queries", 0)
                values["prior/queries_per_s"] = max(0.0, done) / (now - self.seen_at[key])
            if key in self.seen_at:
                self.gaps.setdefault(key, collections.deque(maxlen=4)).append(now - self.seen_at[key])
            self.metrics[key] = values
            self.seen_at[key] = now
        return True

    def stale_limit(self, key: tuple[str, str]) -> float:
        """How long ``key`` may stay silent before it is ``stale``: ``stale_after_s`` or 2.5 reporting periods."""
        gaps = self.gaps.get(key)
        return max(self.stale_after_s, 2.5 * min(gaps)) if gaps else max(self.stale_after_s, FIRST_STALE_S)

    def snapshot(self, alive_keys=()) -> dict:
        """The ``lsp status --json`` object; ``alive_keys``: the ``alive/<role>/<id>`` liveliness keys up now.
        Totals count only services with a token up; a gone service's metrics are forgotten after FORGET_GONE_S."""
        now = time.monotonic()
        from lsp_core.wire import NAME_PATTERN

        alive = {key for key in (tuple(k.split("/")[-2:]) for k in list(alive_keys)[:MAX_SERVICES])
                 if len(key) == 2 and all(NAME_PATTERN.fullmatch(part) for part in key)}   # plain names only
        with self._lock:
            for key in [k for k, t in self.seen_at.items() if k not in alive and now - t > FORGET_GONE_S]:
                self.metrics.pop(key, None), self.seen_at.pop(key, None), self.gaps.pop(key, None)
            metrics, seen_at = dict(self.metrics), dict(self.seen_at)
            limits = {key: self.stale_limit(key) for key in seen_at}
        services = []
        for role, ident in sorted(alive | set(metrics)):
            if role in MONITOR_ROLES:
                continue
            age = now - seen_at[(role, ident)] if (role, ident) in seen_at else None
            state = "gone" if (role, ident) not in alive else "stale" if age is not None and age > limits[(role, ident)] \
                else "alive"
            entry = {"role": role, "id": ident, "alive": state == "alive", "state": state,
                     "metrics_age_s": None if age is None else round(age, 2)}
            entry.update(metrics.get((role, ident), {}))
            services.append(entry)
        actors = [s for s in services if s["role"] == "actor" and s["alive"]]
        learner = next((s for s in services if s["role"] == "learner" and s["alive"]), {})
        versions = [s["policy_version"] for s in actors if "policy_version" in s]
        version = learner.get("policy_version")
        lags = [max(0, version - v) for v in versions] if version is not None else []   # metrics are ~1 s apart
        prior = next((s for s in services if s["role"] == "prior"), None)
        age = learner.get("learner/checkpoint_age_s")
        return {"services": services, "num_actors_alive": len(actors), "checkpoint_age_s": age,
                "num_actors_stale": sum(s["role"] == "actor" and s["state"] == "stale" for s in services),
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


class StatusMonitor:
    """A :class:`StatusBook` fed from a bus session: ``alive/**`` liveliness and ``metrics/**`` of one run."""

    def __init__(self, bus, stale_after_s: float = STALE_AFTER_S) -> None:
        from services.bus.session import AliveSet

        self.book = StatusBook(stale_after_s)
        self.alive = AliveSet(bus, "alive/**")
        bus.declare(bus.session.declare_subscriber("metrics/**", self._on_metrics))

    def _on_metrics(self, sample) -> None:
        try:
            self.book.take(str(sample.key_expr), sample.payload.to_bytes())
        except Exception as exc:  # a subscriber callback must never raise into the bus binding
            log.warning("metrics on %s not taken: %s", str(sample.key_expr)[:96], exc)

    def snapshot(self) -> dict:
        return self.book.snapshot(self.alive.alive)


def status_line(snap: dict) -> str:
    lag = snap["version_lag"]
    lag_text = f"{lag['min']}/{lag['avg']:.1f}/{lag['max']}" if lag else "-"
    alive = sum(s["alive"] for s in snap["services"])
    stale = f", {snap['num_actors_stale']} stale" if snap.get("num_actors_stale") else ""
    return (f"[{time.strftime('%H:%M:%S')}] alive {alive} (actors {snap['num_actors_alive']}{stale}) "
            f"env_steps/s {snap['env_steps_per_s']:.0f} updates {snap['learner_updates']} "
            f"({snap['learner_updates_per_s']:.2f}/s) version {snap['policy_version']} lag {lag_text} "
            f"loss/policy {snap['losses'].get('loss/policy', float('nan')):.3f}"
            + (f" return {snap['episode_return']:.2f}" if snap.get("episode_return") is not None else "")
            + (f" checkpoint {snap['checkpoint_age_s']:.0f}s ago" if snap.get("checkpoint_age_s") is not None else "")
            + (f" prior {'up' if snap['prior']['alive'] else 'DOWN'} {snap['prior']['queries_per_s']:.0f} q/s"
               if snap.get("prior") else ""))


def fmt(value, digits: int = 3) -> str:
    """A number for a table: ints as they are, floats to ``digits`` significant digits (no 16-decimal dumps);
    ``-`` for missing; anything else as short text."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            return str(value)
        if abs(value) >= 10 ** digits:
            return f"{value:,.0f}"
        return f"{value:.{digits}g}"
    return str(value)[:24]


TABLE_COLUMNS = (("env steps/s", "env_steps_per_s"), ("version", "policy_version"), ("updates/s", "updates_per_s"),
                 ("return", "rollout/episode_return"), ("loss/policy", "loss/policy"),
                 ("checkpoint age s", "learner/checkpoint_age_s"))


def _other(entry: dict) -> str:
    """The role-specific column: router sessions, prior queries, actor unrolls."""
    role = entry["role"]
    if role == "router":
        return " ".join(f"{k} {fmt(entry[k])}" for k in ("clients", "peers", "routers") if k in entry)
    if role == "prior":
        return (f"queries {fmt(entry.get('prior/queries'))} ({fmt(entry.get('prior/queries_per_s'))}/s) "
                f"errors {fmt(entry.get('prior/errors'))}")
    if role == "actor" and "unrolls" in entry:
        return f"unrolls {fmt(entry['unrolls'])}"
    return ""


def status_table(snap: dict) -> str:
    """``lsp status``: one row per service (rounded numbers), then the run's totals line."""
    header = ["role", "id", "state", *(name for name, _ in TABLE_COLUMNS), ""]
    rows = [header]
    for entry in snap["services"]:
        rows.append([str(entry["role"]), str(entry["id"]), entry.get("state", "alive" if entry["alive"] else "gone"),
                     *(fmt(entry.get(key)) if key in entry else "" for _, key in TABLE_COLUMNS), _other(entry)])
    widths = [max(len(r[c]) for r in rows) for c in range(len(header))]
    lines = ["  ".join(cell.ljust(w) if c < 3 else cell.rjust(w) if c < len(header) - 1 else cell
                       for c, (cell, w) in enumerate(zip(row, widths))).rstrip() for row in rows]
    if len(rows) == 1:
        lines.append("(no services seen in this run yet)")
    if snap.get("refused_metrics"):
        lines.append(f"refused {snap['refused_metrics']} metrics messages "
                     f"(last: {snap['refused_metrics_reason']})")
    return "\n".join(lines + [status_line(snap)])


def watch_status(bus_cfg, every_s: float, stop: threading.Event, out=None, as_json: bool = False,
                 stale_after_s: float = STALE_AFTER_S) -> None:
    """``lsp status --watch``: redraw :func:`status_table` every ``every_s`` seconds until ``stop``
    (a terminal is cleared between frames; a pipe gets the frames one after another). ``as_json``
    (``--watch --json``): one snapshot per line instead, with ``time`` (seconds since the epoch)."""
    import json
    import sys

    from services.bus.session import Bus

    out = out or sys.stdout
    clear = "\x1b[H\x1b[2J" if out.isatty() and not as_json else ""
    with Bus(bus_cfg, "status", str(os.getpid()), stop) as bus:
        monitor = StatusMonitor(bus, stale_after_s)
        while not stop.wait(every_s):
            if as_json:
                out.write(json.dumps({"time": time.time(), **monitor.snapshot()}) + "\n")
            else:
                out.write(f"{clear}{status_table(monitor.snapshot())}\n{'' if clear else chr(10)}")
            out.flush()


def read_status(bus_cfg, wait_s: float, stale_after_s: float = STALE_AFTER_S) -> dict:
    """Listen on the run's namespace for ``wait_s`` seconds and return :meth:`StatusMonitor.snapshot`."""
    from services.bus.session import Bus

    with Bus(bus_cfg, "status", str(os.getpid())) as bus:
        monitor = StatusMonitor(bus, stale_after_s)
        time.sleep(wait_s)
        snap = monitor.snapshot()
    return snap
