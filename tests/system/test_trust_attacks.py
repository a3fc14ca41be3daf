"""A peer on the run's namespace attacks a running low-level pool (``lsp up``: router, V-MPO learner, 2 actors,
all real processes; DESIGN.md "Trust"): forged weights of each kind on ``weights/lowlevel`` and a forged weights
queryable, poisoned and overflowing unrolls on ``traj/*``, forged metrics, and a bit-flipped newest checkpoint
under a learner restart. The run goes on, actors keep their weights, the weights stay finite, and the counts
show what was refused. (No access control here: these are the in-process defences that hold when a router
rule is missing or wrong.)"""
import os
import re
import signal
import subprocess
import sys
import threading
import uuid

import msgpack
import numpy as np
import pytest
import zenoh

from lsp_core import wire
from lsp_core.runio import load_checked

from proc_helpers import child as _child, lowlevel_pool, service as _service, until as _until

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def up(small_store, tmp_path):
    namespace = f"trust{uuid.uuid4().hex[:6]}"
    with lowlevel_pool(small_store.path, tmp_path / "run", namespace, "attacker") as (proc, bus, monitor, _endpoint):
        yield proc, bus, monitor, tmp_path / "run"


def _genuine_weights(bus) -> dict:
    for reply in bus.session.get("weights/lowlevel", timeout=5.0):
        if reply.ok is not None:
            msg = wire.decode(reply.ok.payload.to_bytes(), expect="weights")
            return {**msg, "params": {k: np.array(v) for k, v in msg["params"].items()}}
    raise AssertionError("the learner did not answer on weights/lowlevel")


def _forgeries(genuine: dict) -> dict[str, bytes]:
    """One forged weights message per attack, each at a version far ahead of the learner's."""
    base = {"policy": "lowlevel", "version": 10**9, "arch": dict(genuine["arch"]), "params": dict(genuine["params"]),
            "incarnation": genuine["incarnation"], "learner_id": genuine["learner_id"]}
    missing = {**base, "params": dict(list(genuine["params"].items())[1:])}
    huge = {**base, "arch": {**base["arch"], "hidden": 10**7}}
    nan = {**base, "params": {k: np.full_like(v, np.nan) for k, v in genuine["params"].items()}}
    intruder = {**base, "learner_id": "intruder"}
    claimed_restart = {**base, "incarnation": uuid.uuid4().hex}        # the learner's id copied off the bus
    out = {name: wire.encode("weights", **fields) for name, fields in
           (("missing_key", missing), ("hidden_1e7", huge), ("nan", nan), ("other_learner", intruder),
            ("claimed_restart", claimed_restart))}
    raw = msgpack.unpackb(out["nan"], raw=False)
    key = next(iter(raw["params"]))
    raw["params"][key] = {"dtype": "float32", "shape": [2**32, 2**32], "data": b""}
    out["overflow_shape"] = msgpack.packb(raw, use_bin_type=True)
    return out


def _capture_unroll(bus) -> dict:
    got = []
    sub = bus.session.declare_subscriber("traj/*", lambda s: got.append(s.payload.to_bytes()))
    try:
        assert _until(lambda: got, 30), "no unroll seen on traj/*"
    finally:
        sub.undeclare()
    msg = wire.decode(got[0], expect="unroll")
    return {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in msg.items() if k != "kind"}


def _flip_a_byte(path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def test_forged_weights_poisoned_unrolls_forged_metrics_and_a_corrupt_checkpoint(up):
    proc, bus, monitor, run_dir = up
    learner = lambda: _service(monitor.snapshot(), "learner")  # noqa: E731
    actor = lambda i: _service(monitor.snapshot(), "actor", str(i))  # noqa: E731
    assert _until(lambda: learner().get("learner/updates", 0) >= 3 and monitor.snapshot()["num_actors_alive"] == 2,
                  180), "pool never trained"

    # forged weights of each kind: every actor refuses and counts them, keeps acting on the learner's weights
    genuine = _genuine_weights(bus)
    assert genuine["learner_id"] == (run_dir / "learner_id").read_text().strip()
    for payload in _forgeries(genuine).values():
        bus.session.put("weights/lowlevel", payload, congestion_control=BLOCK)
    for i in (0, 1):
        assert _until(lambda: actor(i).get("weights_refused", 0) >= 5, 30), f"actor {i}: {actor(i)}"
    updates = learner()["learner/updates"]
    assert _until(lambda: learner()["learner/updates"] >= updates + 3, 60), "learner stalled"
    for i in (0, 1):
        assert _until(lambda: 0 < actor(i).get("policy_version", -1) <= learner()["policy_version"]
                      and actor(i)["policy_version"] > genuine["version"], 30), (actor(i), learner())

    # a forged queryable answering a broken message: a restarted actor still starts on the learner's weights
    forged = _forgeries(_genuine_weights(bus))["missing_key"]
    queryable = bus.session.declare_queryable("weights/lowlevel", lambda q: q.reply("weights/lowlevel", forged))
    victim = _child(proc, r"actor --id 0\b")
    victim.kill()
    assert _until(lambda: (c := _child(proc, r"actor --id 0\b")) is not None and c.pid != victim.pid, 30)
    assert _until(lambda: actor(0).get("unrolls", 1 << 30) < 50 and actor(0).get("policy_version", -1) > 0, 90), actor(0)
    queryable.undeclare()

    # five poisoned unrolls of the right shapes (3e38: finite float32) and an overflowing one: dropped, counted
    unroll = _capture_unroll(bus)
    dropped = learner().get("learner/dropped_bad", 0)
    for name in ("obs_policy", "obs_value_extra", "actions", "rewards", "rewards"):
        bad = {**unroll, "actor_id": 99, name: np.full_like(unroll[name], 3e38)}
        bus.session.put("traj/99", wire.encode("unroll", **bad), congestion_control=BLOCK)
    raw = msgpack.unpackb(wire.encode("unroll", **unroll), raw=False)
    raw["obs_policy"]["shape"] = [2**32, 2**32, 1]
    bus.session.put("traj/99", msgpack.packb(raw, use_bin_type=True), congestion_control=BLOCK)
    assert _until(lambda: learner().get("learner/dropped_bad", 0) >= dropped + 6, 30), learner()
    updates = learner()["learner/updates"]
    assert _until(lambda: learner()["learner/updates"] >= updates + 3, 60), "learner stalled after poisoned unrolls"
    weights = _genuine_weights(bus)
    assert all(np.isfinite(v).all() for v in weights["params"].values())

    # forged liveliness and a metrics message claiming 1e9 env steps/s: refused by the monitor, counted
    token = bus.session.liveliness().declare_token("alive/actor/77")
    stop = threading.Event()
    forged_metrics = wire.encode("metrics", role="actor", id="77", values={"env_steps_per_s": 1e9, "unrolls": 5})
    pump = threading.Thread(target=lambda: [bus.session.put("metrics/actor/77", forged_metrics)
                                            for _ in iter(lambda: stop.wait(0.2), True)], daemon=True)
    pump.start()
    try:
        assert _until(lambda: monitor.snapshot()["refused_metrics"] >= 1, 10)
        snap = monitor.snapshot()
        assert snap["env_steps_per_s"] < 1e6 and "env_steps_per_s" not in _service(snap, "actor", "77")
        assert "1e+09" in snap["refused_metrics_reason"]
    finally:
        stop.set()
        pump.join(5)
        token.undeclare()

    # hostile metrics on keys an actor login may write: a string where a rate belongs, a body claiming to be the
    # learner, a 100 KB string. The launcher (which prints a status line every 2 s) and `lsp status` live on
    hostile = [msgpack.packb({"schema": wire.SCHEMA_VERSION, "kind": "metrics", "role": role, "id": "0", "values": values},
                             use_bin_type=True)
               for role, values in (("actor", {"env_steps_per_s": "fast"}),
                                    ("learner", {"policy_version": 999999, "loss/policy": -1.0}),
                                    ("actor", {"note": "x" * 100_000}))]
    refused_before = monitor.snapshot()["refused_metrics"]
    for payload in hostile * 3:
        bus.session.put("metrics/actor/0", payload)
    assert _until(lambda: monitor.snapshot()["refused_metrics"] >= refused_before + 9, 10)
    import time

    time.sleep(5.0)
    assert proc.poll() is None, "lsp up stopped on a metrics message"
    assert learner().get("policy_version", 0) < 999999
    endpoint = bus.cfg.connect[0]
    for extra in ([], ["--json"]):
        stop = threading.Event()
        pump = threading.Thread(target=lambda: [bus.session.put("metrics/actor/0", payload) for _ in
                                                iter(lambda: stop.wait(0.2), True) for payload in hostile], daemon=True)
        pump.start()
        try:
            out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect", endpoint, "--namespace",
                                  bus.cfg.run, "--wait-s", "3", *extra], capture_output=True, text=True, timeout=60)
        finally:
            stop.set()
            pump.join(5)
        assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
        assert "refused" in out.stdout and len(out.stdout) < 20_000 and "x" * 100 not in out.stdout   # strings capped

    # kill -9 the learner, flip a byte of its newest checkpoint: it is moved aside and the older sound one resumed
    ckpts = run_dir / "checkpoints"
    held = max(learner()["policy_version"], actor(0)["policy_version"], actor(1)["policy_version"])
    victim = _child(proc, r"services.cli learner")
    victim.kill()
    victim.wait(10)
    newest = sorted(ckpts.glob("learner_*.pt"))
    assert len(newest) >= 2, newest
    _flip_a_byte(newest[-1])
    sound_version = load_checked(newest[-2])["version"]
    log_text = lambda: (run_dir / "logs" / "learner.log").read_text()  # noqa: E731
    resumed = _until(lambda: re.search(r"resumed vmpo at version (\d+)", log_text().split("moved aside")[-1]), 90)
    assert resumed and "moved aside" in log_text(), log_text()[-2000:]
    assert int(resumed.group(1)) == sound_version
    assert (ckpts / f"{newest[-1].name}.corrupt").exists()
    assert _until(lambda: learner().get("policy_version", 0) > held + 2, 120), "no training after the restart"
    for i in (0, 1):      # every weights message of the restarted learner has a new incarnation: actors took them
        assert _until(lambda: held < actor(i).get("policy_version", -1) < 10**6, 60), actor(i)   # (forgeries: never)
    assert proc.poll() is None and os.path.exists(run_dir / "learner_id")
    os.killpg(proc.pid, signal.SIGINT)     # Ctrl-C: every child stops cleanly; what is left on disk is sound
    assert proc.wait(60) == 0
    kept = sorted(ckpts.glob("learner_*.pt"))
    assert kept and all(load_checked(path)["algo"] == "vmpo" for path in kept)
