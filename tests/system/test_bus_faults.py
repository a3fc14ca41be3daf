"""Faults with real processes on loopback: ``lsp up`` runs router, V-MPO learner and 2 actors;
kill -9 an actor, feed bad messages, kill -9 the learner, kill -9 the router; everything recovers
(docs/DESIGN.md "services")."""
import json
import os
import re
import signal
import subprocess
import sys

import msgpack
import pytest
import torch
import zenoh

from lsp_core import wire

from proc_helpers import child as _child, lowlevel_pool, service as _service, until as _until


@pytest.fixture
def up(small_store, tmp_path):
    run = f"faults{os.getpid()}"
    with lowlevel_pool(small_store.path, tmp_path / "run", run, "test") as (proc, bus, monitor, endpoint):
        yield proc, bus, monitor, tmp_path / "run", (run, endpoint)


def test_lowlevel_pool_survives_actor_and_learner_kills_and_bad_messages(up):
    proc, bus, monitor, run_dir, (run, endpoint) = up
    updates = lambda: _service(monitor.snapshot(), "learner").get("learner/updates", 0)  # noqa: E731
    assert _until(lambda: updates() >= 3 and monitor.snapshot()["num_actors_alive"] == 2, 120), "pool never trained"

    # lsp status --json: one object naming every live service with the pool's rates
    out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--namespace", run, "--connect", endpoint, "--json",
                          "--wait-s", "2.5"], capture_output=True, text=True, timeout=60)
    status = json.loads(out.stdout.strip().splitlines()[-1])
    assert {("router", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")} <= {
        (s["role"], s["id"]) for s in status["services"] if s["alive"]}, status
    assert status["env_steps_per_s"] > 0 and status["learner_updates"] >= 3 and status["policy_version"] >= 3
    assert "loss/policy" in status["losses"]

    # kill -9 an actor: the learner keeps updating, the launcher restarts it with current weights
    victim = _child(proc, r"actor --id 0\b")
    version_at_kill = _service(monitor.snapshot(), "learner")["policy_version"]
    victim.kill()
    before = updates()
    assert _until(lambda: updates() >= before + 2, 30), "learner stopped updating when an actor died"
    assert _until(lambda: (c := _child(proc, r"actor --id 0\b")) is not None and c.pid != victim.pid, 30)
    assert _until(lambda: _service(monitor.snapshot(), "actor").get("policy_version", -1) >= version_at_kill
                  and _service(monitor.snapshot(), "actor").get("unrolls", 1 << 30) < 50, 60), "restarted actor not current"

    # malformed, oversized and wrong-schema messages on traj/*: dropped, counted, learner stays up
    good = msgpack.unpackb(wire.encode("metrics", role="x", id="y", values={}), raw=False)
    block = zenoh.CongestionControl.BLOCK
    for key, payload in (("traj/66", b"\xc1 not msgpack"), ("traj/66", b"\0" * (wire.MAX_BYTES["unroll"] + 10)),
                         ("traj/67", msgpack.packb({**good, "schema": 99}, use_bin_type=True))):
        bus.session.put(key, payload, congestion_control=block)
    assert _until(lambda: _service(monitor.snapshot(), "learner").get("learner/dropped_bad", 0) >= 3, 20)
    assert _service(monitor.snapshot(), "learner").get("learner/refused_schema", 0) >= 1
    before = updates()
    assert _until(lambda: updates() > before, 20)
    assert "peer speaks another schema" in (run_dir / "logs" / "learner.log").read_text()

    # kill -9 the learner: actors wait; it restarts from its checkpoint and training continues
    learner = _child(proc, r"services.cli learner")
    learner.kill()
    assert _until(lambda: not any(s["alive"] for s in monitor.snapshot()["services"] if s["role"] == "learner"), 10)
    actor_log = run_dir / "logs" / "actor-1.log"
    assert _until(lambda: "no learner alive; waiting" in actor_log.read_text(), 10), "actors kept unrolling"
    log_text = lambda: (run_dir / "logs" / "learner.log").read_text()  # noqa: E731
    resumed = _until(lambda: re.search(r"resumed vmpo at version (\d+)", log_text()), 60)
    assert resumed, "learner did not resume from its checkpoint"
    resumed_version = int(resumed.group(1))
    assert resumed_version > 0
    assert _until(lambda: _service(monitor.snapshot(), "learner").get("policy_version", 0) > resumed_version + 1, 60)
    loaded = 0
    for path in sorted((run_dir / "checkpoints").glob("learner_*.pt")):
        try:
            state = torch.load(path, weights_only=True)
        except FileNotFoundError:          # the running learner's rotation removed it after the glob
            continue
        assert state["algo"] == "vmpo" and int(path.stem.split("_")[1]) == state["version"]
        loaded += 1
    assert loaded >= 1, "no checkpoint to read back"

    # kill -9 the router: the launcher restarts it, every client reconnects, training goes on
    router = _child(proc, r"services.cli router")
    router.kill()
    assert _until(lambda: (c := _child(proc, r"services.cli router")) is not None and c.pid != router.pid, 20)
    before = updates()
    assert _until(lambda: updates() >= before + 3 and monitor.snapshot()["num_actors_alive"] == 2
                  and _service(monitor.snapshot(), "router").get("alive"), 60), "no recovery after a router restart"

    os.killpg(proc.pid, signal.SIGINT)     # Ctrl-C: the launcher stops every child cleanly
    assert proc.wait(40) == 0
