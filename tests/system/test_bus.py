"""Bus plumbing on loopback through a real router-mode Zenoh session (explicit tcp/127.0.0.1
endpoints, multicast scouting off): namespaces, validation and counting, weights queryable,
liveliness, signals, reconnect after a router restart."""
import logging
import os
import signal
import threading
import time

import msgpack
import numpy as np
import pytest

from lsp_core import wire
from services.bus.session import (AliveSet, Bus, BusConfig, BusUnavailable, StopOnSignal, TrajectoryInbox, WeightsServer,
                                  ZenohTrajectorySink, ZenohWeightsSource)
from services.launch.supervisor import free_port
from services.bus.router import RouterConfig, make_router_config

zenoh = pytest.importorskip("zenoh")


def _router(port):
    return zenoh.open(make_router_config(RouterConfig(listen=[f"tcp/127.0.0.1:{port}"]))[0])


@pytest.fixture
def router():
    port = free_port()
    session = _router(port)
    yield f"tcp/127.0.0.1:{port}"
    session.close()


def _bus(endpoint, run="t", role="learner", ident="0"):
    return Bus(BusConfig(connect=[endpoint], run=run, open_timeout_s=10), role, ident)


def _until(predicate, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def _unroll(actor_id=0, version=0, batch=2):
    rng = np.random.default_rng(actor_id)
    return dict(actor_id=actor_id, policy_version=version, seq=0,
                obs_policy=rng.standard_normal((5, batch, 6), dtype=np.float32),
                obs_value_extra=rng.standard_normal((5, batch, 3), dtype=np.float32),
                actions=rng.standard_normal((4, batch, 2), dtype=np.float32),
                rewards=rng.random((4, batch, 1), dtype=np.float32),
                terminated=np.zeros((4, batch), bool), truncated=np.zeros((4, batch), bool), reward_names=["reward"],
                episode_lengths=[], episode_returns=[])


def test_bus_runs_on_one_router_are_isolated(router):
    with _bus(router, "runA") as learner_a, _bus(router, "runB") as learner_b, _bus(router, "runA", "actor", "3") as actor:
        inbox_a, inbox_b = TrajectoryInbox(learner_a), TrajectoryInbox(learner_b)
        sink = ZenohTrajectorySink(actor, 3)
        time.sleep(0.3)
        sink.put(_unroll(3))
        assert _until(lambda: inbox_a.counts["received"] == 1)
        time.sleep(0.3)
        assert inbox_b.counts["received"] == 0
        assert inbox_a.pop_all(0.1)[0]["actor_id"] == 3


def test_bus_inbox_drops_and_counts_bad_messages(router, caplog):
    with _bus(router) as learner, _bus(router, role="actor", ident="9") as actor:
        inbox = TrajectoryInbox(learner)
        time.sleep(0.3)
        good = wire.encode("unroll", **_unroll())
        raw = msgpack.unpackb(good, raw=False)
        raw["schema"] = wire.SCHEMA_VERSION + 1
        with caplog.at_level(logging.WARNING, logger="lsp.bus"):
            block = zenoh.CongestionControl.BLOCK               # no sample may be dropped by the transport
            for key, payload in (("traj/9", b"\x93garbage"), ("traj/9", msgpack.packb(raw, use_bin_type=True)),
                                 ("traj/9", b"\0" * (wire.MAX_BYTES["unroll"] + 1)), ("traj/8", good)):
                actor.session.put(key, payload, congestion_control=block)
            assert _until(lambda: inbox.counts["received"] == 1 and inbox.counts["dropped_bad"] == 3)
        assert inbox.counts["refused_schema"] == 1
        assert any("peer speaks another schema" in r.getMessage() for r in caplog.records)
        assert any("size" in r.getMessage() for r in caplog.records)


def test_bus_weights_queryable_serves_late_joiners_newest_version(router):
    params = {"w": np.arange(4, dtype=np.float32)}
    with _bus(router) as learner:
        server = WeightsServer(learner, "lowlevel")
        server.publish(3, {"net": "x"}, params)
        with _bus(router, role="actor", ident="1") as actor:
            source = ZenohWeightsSource(actor, "lowlevel")
            assert source.latest() is None
            assert source.fetch(timeout_s=2.0)
            assert source.latest()["version"] == 3
            server.publish(7, {"net": "x"}, {"w": params["w"] + 1})
            assert _until(lambda: source.latest()["version"] == 7)
            server.publish(5, {"net": "x"}, params)          # an older version never replaces a newer one
            time.sleep(0.3)
            assert source.latest()["version"] == 7 and source.latest()["params"]["w"][0] == 1.0


def test_bus_actors_follow_a_restarted_learner_at_a_lower_version(router):
    """A learner resumed from its checkpoint publishes a lower version than the one it died with; a new
    incarnation's weights supersede the old ones at once, so actors do not wait for it to catch up."""
    params = {"w": np.zeros(2, dtype=np.float32)}
    with _bus(router, role="actor", ident="1") as actor:
        source = ZenohWeightsSource(actor, "lowlevel")
        with _bus(router) as first_learner:
            WeightsServer(first_learner, "lowlevel").publish(40, {"net": "x"}, params)
            assert _until(lambda: (source.latest() or {}).get("version") == 40)
        held = source.latest()
        with _bus(router, ident="0") as restarted:
            server = WeightsServer(restarted, "lowlevel")
            server.publish(31, {"net": "x"}, {"w": params["w"] + 1})        # resumed from the checkpoint at 31
            assert _until(lambda: source.latest()["version"] == 31)
            assert source.latest()["incarnation"] == server.incarnation != held["incarnation"]
            server.publish(30, {"net": "x"}, params)                        # within one process: newer only
            time.sleep(0.3)
            assert source.latest()["version"] == 31 and source.latest()["params"]["w"][0] == 1.0


def test_bus_liveliness_shows_services_coming_and_going(router):
    with _bus(router, role="launcher") as watcher:
        alive = AliveSet(watcher, "alive/**")
        actor = _bus(router, role="actor", ident="4").__enter__()
        assert _until(lambda: "alive/actor/4" in alive.alive)
        actor.close()
        assert _until(lambda: "alive/actor/4" not in alive.alive)


def test_bus_client_reconnects_after_router_restart():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = _router(port)
    with _bus(endpoint) as learner, _bus(endpoint, role="actor", ident="2") as actor:
        inbox = TrajectoryInbox(learner)
        sink = ZenohTrajectorySink(actor, 2)
        time.sleep(0.3)
        sink.put(_unroll(2))
        assert _until(lambda: inbox.counts["received"] == 1)
        router.close()
        time.sleep(0.5)
        router = _router(port)
        assert _until(lambda: (sink.put(_unroll(2)), inbox.counts["received"] >= 2)[1], timeout_s=15)
    router.close()


def test_bus_open_waits_for_the_router_then_gives_up_clearly():
    cfg = BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"], open_timeout_s=0.5)
    with pytest.raises(BusUnavailable, match="no router at tcp/127.0.0.1:.* after 0.5s .*lsp router"):
        Bus(cfg, "actor", "0").__enter__()


def test_bus_config_rejects_bad_values():
    with pytest.raises(ValueError, match="mode"):
        BusConfig(mode="mesh")
    with pytest.raises(ValueError, match="namespace .a/b. must be a plain name"):
        BusConfig(run="a/b")


def test_stop_on_signal_sets_event_and_restores_handler():
    before = signal.getsignal(signal.SIGTERM)
    with StopOnSignal() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(2.0)
    assert signal.getsignal(signal.SIGTERM) is before
    assert threading.current_thread() is threading.main_thread()


def test_bus_actor_pool_command_starts_and_stops_its_actors(router, small_store):
    """``lsp actors --count 2``: two actor processes join the run (and wait for a learner); Ctrl-C stops them all."""
    import subprocess
    import sys

    import psutil

    argv = [sys.executable, "-m", "services.cli", "actors", "--count", "2", "--start-id", "5", "--envs-per-actor", "1",
            "--namespace", "pool", "--connect", router, "--data", str(small_store.path), "--latents", "no"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with _bus(router, "pool", "status") as watcher:
            alive = AliveSet(watcher, "alive/actor/*")
            assert _until(lambda: alive.alive == {"alive/actor/5", "alive/actor/6"}, 60), alive.alive
            children = psutil.Process(proc.pid).children()
            os.killpg(proc.pid, signal.SIGINT)
            assert proc.wait(30) == 0
            assert _until(lambda: not alive.alive, 10)
            assert not any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in children)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def test_bus_bench_command_measures_throughput_and_weight_latency():
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "services.cli", "bench", "bus", "--seconds", "1", "--actors", "1",
                          "--envs-per-actor", "2", "--hidden", "64", "--json"], capture_output=True, text=True, timeout=120)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["unroll_msgs_per_s"] > 10 and result["dropped_bad"] == 0, result
    per_env_kb = 4 * (33 * (252 + 15) + 32 * (56 + 5)) / 1e3 + 32 * 2 / 1e3   # float32 obs/actions/rewards + bool flags
    assert abs(result["unroll_kb"] / 2 - per_env_kb) < 1.0, result
    assert 0 < result["weights_latency_ms_median"] <= result["weights_latency_ms_max"] < 10_000
