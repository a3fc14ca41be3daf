"""A bus client that the multi-host test (test_multihost_netns.py) runs inside one of its network namespaces
(``ip netns exec NS python netns_probe.py ...``); a test process cannot open a Zenoh session in another
namespace itself. It prints one JSON object per line on stdout, flushed, each with ``t`` (time.time()).

- ``observe``: a PriorClient explore query (the reply's shape), then one line per message seen on ``traj/*``
  (``key``, ``seq``) until stdin closes.
- ``forge``: under the identity of ``--zenoh-config`` (an actor's), query the learner's weights, put a copy on
  ``weights/lowlevel`` at version 10**9 (what an actor would adopt if it arrived), and query the router's
  admin space ``@/**``; prints what came back.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time


def _say(**fields) -> None:
    print(json.dumps({"t": time.time(), **fields}), flush=True)


def _session(args, namespace: bool = True):
    from proc_helpers import open_session_retrying  # this script runs from tests/system (its folder is on sys.path)
    from services.bus.session import BusConfig

    cfg = BusConfig(connect=[args.connect], run=args.namespace, config_file=args.zenoh_config)
    return open_session_retrying(cfg, namespace)


def observe(args) -> None:
    import numpy as np

    from lsp_core import wire
    from services.bus.prior_client import PriorClient

    session = _session(args)

    def on_traj(sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), expect="unroll")
        except wire.WireError as exc:
            _say(event="bad_traj", key=str(sample.key_expr), error=str(exc))
            return
        _say(event="traj", key=str(sample.key_expr), seq=int(msg["seq"]), version=int(msg["policy_version"]))

    session.declare_subscriber("traj/*", on_traj)
    with PriorClient(connect=args.connect, run=args.namespace, timeout_s=20.0, zenoh_config=args.zenoh_config) as client:
        for _ in range(60):
            try:
                latents = client.explore(np.zeros((2, 3, args.latent_dim), np.float32), n=2, horizon=4)
                _say(event="prior", shape=list(latents.shape), finite=bool(np.isfinite(latents).all()))
                break
            except Exception as exc:  # the service may still be loading its models
                _say(event="prior_wait", error=f"{type(exc).__name__}: {exc}"[:200])
                time.sleep(0.5)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    done.wait()
    session.close()


def forge(args) -> None:
    from lsp_core import wire

    session = _session(args)
    genuine = None
    for _ in range(20):
        for reply in session.get("weights/lowlevel", timeout=3.0):
            if reply.ok is not None:
                genuine = wire.decode(reply.ok.payload.to_bytes(), expect="weights")
        if genuine is not None:
            break
        time.sleep(0.5)
    if genuine is None:
        _say(event="no_weights")
        return
    fields = {k: genuine[k] for k in ("policy", "arch", "params", "incarnation", "learner_id", "schedule") if k in genuine}
    forged = wire.encode("weights", **{**fields, "version": 10**9})
    for _ in range(5):
        session.put("weights/lowlevel", forged)
        time.sleep(0.2)
    _say(event="forged", genuine_version=int(genuine["version"]), learner_id=genuine.get("learner_id"))
    session.close()
    outside = _session(args, namespace=False)          # "@/**" itself, not "<namespace>/@/**"
    admin = [str(r.ok.key_expr) for r in outside.get("@/**", timeout=3.0)
             if r.ok is not None and not str(r.ok.key_expr).startswith(f"@/{outside.zid()}/")]   # (its own: local)
    _say(event="admin", keys=admin)
    outside.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["observe", "forge"])
    p.add_argument("--connect", required=True)
    p.add_argument("--namespace", required=True)
    p.add_argument("--zenoh-config", required=True)
    p.add_argument("--latent-dim", type=int, default=32)
    args = p.parse_args()
    observe(args) if args.what == "observe" else forge(args)


if __name__ == "__main__":
    main()
