"""``lsp up``'s port check binds as the router's listener does (SO_REUSEADDR): a port that only holds
TIME-WAIT sockets of a stopped run is free, one that a process listens on is refused."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from services.cli.common import ConfigError
from services.launch.checks import check_endpoint
from services.launch.supervisor import free_port


def _start_router(port: int):
    """``lsp router`` on ``port`` and a Zenoh client session connected to it (as an actor is while `lsp up` runs)."""
    import zenoh

    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    deadline = time.monotonic() + 60
    while True:
        try:
            return router, zenoh.open(conf)
        except zenoh.ZError:
            assert router.poll() is None and time.monotonic() < deadline, "lsp router did not start listening"
            time.sleep(0.2)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="TIME-WAIT binding rules checked on Linux")
def test_check_endpoint_accepts_the_port_of_a_router_just_stopped():
    port = free_port()
    router, peer = _start_router(port)        # a connected peer, as actors are while `lsp up` runs
    router.terminate()                        # the router closes its end first: its port keeps TIME-WAIT sockets
    router.wait(10)
    peer.close()
    with socket.socket() as plain, pytest.raises(OSError):     # the situation is real: a plain bind is refused
        plain.bind(("127.0.0.1", port))
    check_endpoint(f"tcp/127.0.0.1:{port}", must_be_free=True)


def test_check_endpoint_refuses_a_port_a_router_listens_on():
    port = free_port()
    router, peer = _start_router(port)
    try:
        with pytest.raises(ConfigError, match=f"127.0.0.1:{port}.*already running"):
            check_endpoint(f"tcp/127.0.0.1:{port}", must_be_free=True)
    finally:
        peer.close()
        router.terminate()
        router.wait(10)
