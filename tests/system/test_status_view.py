"""``lsp status`` against a real ``lsp router``: the router counts its client sessions, the table rounds
numbers instead of printing raw dicts, and ``--watch`` redraws until Ctrl-C."""
import os
import signal
import subprocess
import sys
import time

import pytest

from services.bus.session import Bus, BusConfig
from services.launch.status import StatusMonitor, fmt, status_table
from services.launch.supervisor import free_port
from tests.system.proc_helpers import service, stop_group, until

pytest.importorskip("zenoh")
LSP = [sys.executable, "-m", "services.cli"]


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*LSP, "router", "--listen", endpoint, "--namespace", "view"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    yield endpoint
    stop_group(proc, 10)


def _bus(endpoint, role, ident):
    return Bus(BusConfig(connect=[endpoint], run="view", open_timeout_s=30), role, ident)


def test_router_counts_clients_and_status_prints_a_rounded_table(router):
    with _bus(router, "status", "t") as mon_bus, _bus(router, "actor", "1") as a1, _bus(router, "actor", "2") as a2:
        monitor = StatusMonitor(mon_bus)
        for bus in (a1, a2):
            bus.publish_metrics({"env_steps_per_s": 1234.56789012, "policy_version": 7, "unrolls": 12})
        snap = until(lambda: (s := monitor.snapshot()) and service(s, "router").get("clients") == 3 and s, 30)
        assert snap, f"router reports {service(monitor.snapshot(), 'router')}; 3 client sessions are connected"
        # an outside program's session (no liveliness token) is a client too
        import zenoh

        from services.bus.session import make_zenoh_config

        extra = zenoh.open(make_zenoh_config(BusConfig(connect=[router], run="view")))
        try:
            assert until(lambda: service(monitor.snapshot(), "router").get("clients") == 4, 30)
        finally:
            extra.close()
        for bus in (a1, a2):
            bus.publish_metrics({"env_steps_per_s": 1234.56789012, "policy_version": 7, "unrolls": 12})
        out = subprocess.run([*LSP, "status", "--connect", router, "--namespace", "view", "--wait-s", "2.5"],
                             capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split()[:5] == ["role", "id", "state", "env", "steps/s"]
    router_row = next(line for line in lines if line.startswith("router"))
    assert "clients 4" in router_row or "clients 3" in router_row      # the monitor above may already have left
    assert "1234.567" not in out.stdout and "{" not in out.stdout          # rounded, no raw dicts


def test_fmt_rounds_like_a_table_should():
    assert [fmt(v) for v in (None, 3, 12345678, 0.123456789, 1234.56789, 98765.4321, float("nan"), True, "x" * 40)] == \
        ["-", "3", "12,345,678", "0.123", "1,235", "98,765", "nan", "yes", "x" * 24]
    snap = {"services": [{"role": "learner", "id": "0", "alive": True, "updates_per_s": 1.23456, "policy_version": 5,
                          "loss/policy": 0.000123456}],
            "num_actors_alive": 0, "env_steps_per_s": 0.0, "learner_updates": 5, "learner_updates_per_s": 1.23456,
            "policy_version": 5, "version_lag": None, "losses": {"loss/policy": 0.000123456}, "episode_return": None,
            "prior": None}
    table = status_table(snap).splitlines()
    assert table[1].split() == ["learner", "0", "alive", "5", "1.23", "0.000123"]


def test_status_watch_redraws_until_ctrl_c(router):
    with _bus(router, "learner", "0") as learner:
        proc = subprocess.Popen([*LSP, "status", "--connect", router, "--namespace", "view", "--watch", "0.5"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                env={**os.environ, "PYTHONPATH": os.getcwd()})
        try:
            end = time.monotonic() + 8
            while time.monotonic() < end:
                learner.publish_metrics({"policy_version": 3, "updates_per_s": 2.5})
                time.sleep(0.5)
            os.killpg(proc.pid, signal.SIGINT)
            out, err = proc.communicate(timeout=20)
        finally:
            stop_group(proc, 5)
    assert proc.returncode == 0, err
    frames = out.count("role  ")
    assert frames >= 3, out
    assert "learner" in out and "Traceback" not in err


def test_status_marks_a_silent_service_stale_then_alive_then_gone(router):
    """A service whose token is up but whose metrics stopped (a cut link, until the Zenoh lease runs out) is
    ``stale`` after ``stale_after_s`` (or 2.5 of its reporting periods), left out of the totals, and ``alive``
    again with its next metrics; ``gone`` once its token is."""
    with _bus(router, "status", "s") as mon_bus, _bus(router, "actor", "1") as a1:
        monitor = StatusMonitor(mon_bus, stale_after_s=1.0)
        state = lambda: service(monitor.snapshot(), "actor", "1").get("state")  # noqa: E731
        for i in range(3):
            time.sleep(0.2 if i else 0.0)
            a1.publish_metrics({"env_steps_per_s": 100.0, "unrolls": 1})
        silent_from = time.monotonic()
        assert until(lambda: state() == "alive", 0.8) and monitor.snapshot()["env_steps_per_s"] == 100.0
        assert until(lambda: state() == "stale", 5), monitor.snapshot()
        assert 0.9 <= time.monotonic() - silent_from < 2.0           # max(1.0 s, 2.5 x 0.2 s) after the last metrics
        snap = monitor.snapshot()
        assert snap["num_actors_alive"] == 0 and snap["num_actors_stale"] == 1 and snap["env_steps_per_s"] == 0.0
        assert "stale" in status_table(snap)
        a1.publish_metrics({"env_steps_per_s": 50.0, "unrolls": 2})
        assert until(lambda: state() == "alive", 5)
    with _bus(router, "status", "s2") as mon_bus:
        monitor = StatusMonitor(mon_bus)
        assert until(lambda: service(monitor.snapshot(), "actor", "1") == {}, 10)   # token gone, nothing heard: unlisted
    with pytest.raises(ValueError, match="stale_after_s"):
        StatusMonitor(None, stale_after_s=0)
