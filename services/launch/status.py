"""What a run is doing, read off the bus: ``lsp status`` (one-shot, ``--json`` or ``--watch``) and the
launcher's periodic line (DESIGN.md "Launcher"; STYLE.md habit 10, show the system's health).

:class:`StatusMonitor` reads ``alive/**`` liveliness and ``metrics/**`` on the bus and aggregates per-actor
and total env steps/s, learner updates/s, version lag, losses, the mean return of recent episodes and the
prior service's queries/s. :func:`status_table` draws it as a compact table with rounded numbers.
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


# What `lsp status` believes (DESIGN.md "Trust": monitors check what they read too). Rates above these are
# impossible on any machine this runs on (physics: ~2.9k control steps/s per core, docs/DESIGN.md "Measured
# ceilings"), so a metrics message claiming more is refused and counted, not shown.
PLAUSIBLE_MAX = {"env_steps_per_s": 1e6, "updates_per_s": 1e5, "unrolls_per_s": 1e5, "prior/queries_per_s": 1e7}


def implausible(values: dict) -> str | None:
    """Why a metrics message cannot be true (a forged or broken peer), or None: a rate beyond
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

    Metrics that fail :func:`implausible` are refused (``refused_metrics`` in the snapshot, with the last reason).
    A service whose last metrics are older than ``stale_after_s`` is ``stale`` (see the module docstring)."""

    def __init__(self, bus, stale_after_s: float = STALE_AFTER_S) -> None:
        from services.bus.session import AliveSet

        if not stale_after_s > 0:
            raise ValueError(f"StatusMonitor.stale_after_s (--stale-after-s) must be > 0, got {stale_after_s}")
        self.stale_after_s = stale_after_s
        self.metrics: dict[tuple[str, str], dict] = {}
        self.seen_at: dict[tuple[str, str], float] = {}
        self.gaps: dict[tuple[str, str], collections.deque] = {}      # the last few gaps between metrics messages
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
        why = implausible(values)
        if why is not None:
            with self._lock:
                self.refused, self.refused_reason = self.refused + 1, f"{msg['role']}/{msg['id']}: {why}"
            log.debug("refused metrics on %s: %s", sample.key_expr, why)
            return
        with self._lock:
            if msg["role"] == "prior" and key in self.metrics and now > self.seen_at[key]:
                done = values.get("prior/queries", 0) - self.metrics[key].get("prior/queries", 0)
                values["prior/queries_per_s"] = max(0.0, done) / (now - self.seen_at[key])
            if key in self.seen_at:
                self.gaps.setdefault(key, collections.deque(maxlen=4)).append(now - self.seen_at[key])
            self.metrics[key] = values
            self.seen_at[key] = now

    def stale_limit(self, key: tuple[str, str]) -> float:
        """How long ``key`` may stay silent before it is ``stale``: ``stale_after_s`` or 2.5 reporting periods."""
        gaps = self.gaps.get(key)
        return max(self.stale_after_s, 2.5 * min(gaps)) if gaps else max(self.stale_after_s, FIRST_STALE_S)

    def snapshot(self) -> dict:
        """The ``lsp status --json`` object."""
        now = time.monotonic()
        with self._lock:
            metrics, seen_at = dict(self.metrics), dict(self.seen_at)
            limits = {key: self.stale_limit(key) for key in seen_at}
        alive = {tuple(key.split("/")[-2:]) for key in self.alive.alive}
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
        return {"services": services, "num_actors_alive": len(actors),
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
                 ("return", "rollout/episode_return"), ("loss/policy", "loss/policy"))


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
        lines.append(f"refused {snap['refused_metrics']} implausible metrics messages "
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
