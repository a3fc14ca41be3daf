"""``lsp router``: a Zenoh session in router mode (no zenohd binary is on PyPI; docs/DESIGN.md "Router").

Limits are sized for the paper's 320 actors (App. C.3) plus learner, prior and monitors:
``transport/unicast/max_sessions`` and ``accept_pending`` (the accept backlog). A json5 file
(``deploy/zenoh/router.json5``; ``router-tls.json5`` with TLS, logins and access control by role) may set
anything else; a flag overrides the file only when it is given, and the effective endpoints and TLS state are
printed at start. With ``--namespace NAME`` the router also shows itself as ``alive/router/<id>`` in that
run's namespace so that ``lsp status --namespace NAME`` lists it.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass

log = logging.getLogger("lsp.router")


@dataclass
class RouterConfig:
    """``lsp router`` settings; None means "not given": the config file's value, else the default noted here.

    ``listen`` None without a config file is ``tcp/127.0.0.1:7447`` (a single-machine run); a config file that
    names no ``listen/endpoints`` and no ``--listen`` is an error, never a silent plain-TCP default.
    """

    listen: list[str] | None = None
    config_file: str | None = None
    max_sessions: int | None = None        # default 1024: 320 actors (App. C.3) + learner, prior, monitors, headroom
    accept_pending: int | None = None      # default 400: a whole actor pool may (re)connect at once
    accept_timeout_ms: int | None = None   # default 10000
    scouting: bool | None = None           # default off
    run: str | None = None
    ident: str = "0"

    def __post_init__(self) -> None:
        if self.listen is not None and not self.listen:
            raise ValueError("RouterConfig.listen: at least one endpoint is required (e.g. tcp/0.0.0.0:7447)")
        if (self.max_sessions is not None and self.max_sessions < 2) or \
                (self.accept_pending is not None and self.accept_pending < 1):
            raise ValueError(f"RouterConfig.max_sessions must be >= 2 and accept_pending >= 1, got "
                             f"{self.max_sessions}, {self.accept_pending}")


DEFAULTS = {"transport/unicast/max_sessions": 1024, "transport/unicast/accept_pending": 400,
            "transport/unicast/accept_timeout": 10_000, "scouting/multicast/enabled": False}


def _file_value(zc, default_zc, key: str):
    """The file's value of ``key``, or None where it leaves Zenoh's own default."""
    value = json.loads(zc.get_json(key))
    return None if value == json.loads(default_zc.get_json(key)) else value


def make_router_config(cfg: RouterConfig):
    """(zenoh.Config, effective settings): flags override the file only where given; see :class:`RouterConfig`."""
    import zenoh

    zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    plain = zenoh.Config()
    zc.insert_json5("mode", '"router"')
    listen = cfg.listen
    if listen is None:
        from_file = json.loads(zc.get_json("listen/endpoints")) if cfg.config_file else None
        if isinstance(from_file, list) and from_file:
            listen = from_file
        elif cfg.config_file:
            raise ValueError(f"{cfg.config_file} names no listen/endpoints and no --listen was given: refusing to "
                             "guess (a TLS router must not silently listen on plain TCP)")
        else:
            listen = ["tcp/127.0.0.1:7447"]
    zc.insert_json5("listen/endpoints", json.dumps(listen))
    given = {"transport/unicast/max_sessions": cfg.max_sessions, "transport/unicast/accept_pending": cfg.accept_pending,
             "transport/unicast/accept_timeout": cfg.accept_timeout_ms, "scouting/multicast/enabled": cfg.scouting}
    effective = {"listen": listen}
    for key, flag in given.items():
        value = flag if flag is not None else _file_value(zc, plain, key) if cfg.config_file else None
        value = DEFAULTS[key] if value is None else value
        zc.insert_json5(key, json.dumps(value))
        effective[key] = value
    tls = json.loads(zc.get_json("transport/link/tls"))
    effective["tls"] = any(ep.split("/", 1)[0] in ("tls", "quic") for ep in listen)
    effective["mtls"] = bool(isinstance(tls, dict) and tls.get("enable_mtls"))
    effective["usrpwd"] = bool((json.loads(zc.get_json("transport/auth/usrpwd")) or {}).get("user"))
    effective["access_control"] = bool((json.loads(zc.get_json("access_control")) or {}).get("enabled"))
    zc.insert_json5("adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}')   # session counts
    return zc, effective


def describe(effective: dict) -> str:
    """One line for the log: the endpoints, TLS/mTLS/login/access-control state and session limits."""
    on = {True: "on", False: "off"}
    return (f"listening on {effective['listen']} (TLS {on[effective['tls']]}, mTLS {on[effective['mtls']]}, "
            f"user/password {on[effective['usrpwd']]}, access_control {on[effective['access_control']]}; "
            f"max_sessions {effective['transport/unicast/max_sessions']}, "
            f"accept_pending {effective['transport/unicast/accept_pending']})")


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
        zc, effective = make_router_config(cfg)
        session = zenoh.open(zc)
        line = f"router {session.zid()} {describe(effective)}"
        log.info("%s", line)
        print(line, flush=True)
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
