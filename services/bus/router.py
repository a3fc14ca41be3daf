"""``lsp router``: a Zenoh session in router mode (no zenohd binary is on PyPI; docs/DESIGN.md "Router").

Limits are sized for the paper's 320 actors (App. C.3) plus learner, prior and monitors:
``transport/unicast/max_sessions`` and ``accept_pending`` (the accept backlog). A json5 file
(``deploy/zenoh/router.json5``, with TLS and user/password examples) may set anything else; flags
win over the file. With ``--namespace NAME`` the router also shows itself as ``alive/router/<id>`` in that
run's namespace so that ``lsp status --namespace NAME`` lists it.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field

log = logging.getLogger("lsp.router")


@dataclass
class RouterConfig:
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    config_file: str | None = None
    max_sessions: int = 1024          # 320 actors (App. C.3) + learner, prior, monitors, with headroom
    accept_pending: int = 400         # accept backlog: a whole actor pool may (re)connect at once
    accept_timeout_ms: int = 10_000
    scouting: bool = False
    run: str | None = None
    ident: str = "0"

    def __post_init__(self) -> None:
        if not self.listen:
            raise ValueError("RouterConfig.listen: at least one endpoint is required (e.g. tcp/0.0.0.0:7447)")
        if self.max_sessions < 2 or self.accept_pending < 1:
            raise ValueError(f"RouterConfig.max_sessions must be >= 2 and accept_pending >= 1, got "
                             f"{self.max_sessions}, {self.accept_pending}")


def make_router_config(cfg: RouterConfig):
    import zenoh

    zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    zc.insert_json5("mode", '"router"')
    zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting))
    zc.insert_json5("transport/unicast/max_sessions", str(cfg.max_sessions))
    zc.insert_json5("transport/unicast/accept_pending", str(cfg.accept_pending))
    zc.insert_json5("transport/unicast/accept_timeout", str(cfg.accept_timeout_ms))
    zc.insert_json5("adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}')   # session counts
    return zc


def session_counts(session, timeout_s: float = 0.5) -> dict:
    """{"clients", "peers", "routers"}: the sessions connected to this router, by kind, from its own admin space
    (``@/<zid>/router``; ``session.info`` lists peers and routers but never clients)."""
    counts = {"clients": 0, "peers": 0, "routers": 0}
    try:
        for reply in session.get(f"@/{session.zid()}/router", timeout=timeout_s):
            if reply.ok is not None:
                for entry in json.loads(reply.ok.payload.to_string()).get("sessions", []):
                    kind = f"{entry.get('whatami')}s"
                    if kind in counts:
                        counts[kind] += 1
                return counts
    except Exception as exc:  # an admin space that is off or denied: fall back to what info knows
        log.debug("admin space query failed: %s", exc)
    counts.update(peers=len(list(session.info.peers_zid())), routers=len(list(session.info.routers_zid())))
    return counts


def serve(cfg: RouterConfig) -> int:
    """Run the router until SIGINT/SIGTERM."""
    import zenoh

    from lsp_core import wire
    from services.bus.session import StopOnSignal

    with StopOnSignal() as stop:
        session = zenoh.open(make_router_config(cfg))
        log.info("router %s listening on %s (max_sessions=%d, accept_pending=%d)", session.zid(), cfg.listen,
                 cfg.max_sessions, cfg.accept_pending)
        prefix = f"{cfg.run}/" if cfg.run else ""
        token = session.liveliness().declare_token(f"{prefix}alive/router/{cfg.ident}")
        metrics = session.declare_publisher(f"{prefix}metrics/router/{cfg.ident}")
        start = time.monotonic()
        try:
            while not stop.wait(1.0):
                values = {"uptime_s": time.monotonic() - start, **session_counts(session)}
                metrics.put(wire.encode("metrics", role="router", id=cfg.ident, values=values))
        finally:
            metrics.undeclare()
            token.undeclare()
            session.close()
            log.info("router stopped")
    return 0
