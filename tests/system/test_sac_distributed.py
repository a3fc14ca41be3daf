"""Distributed high-level SAC (App. C.4) with real processes on loopback: a router, ``lsp learner
--algo sac`` and two ``lsp highlevel actor`` processes on the kinematic GoToTargets task. The test's own
bus session watches ``metrics/**`` and injects malformed transitions."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lsp_core import wire
from services.launch.supervisor import free_port

zenoh = pytest.importorskip("zenoh")
LSP = str(Path(sys.executable).parent / "lsp")


def _spawn(argv, log_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([LSP, *argv], stdout=open(log_path, "w"), stderr=subprocess.STDOUT, env=env)


def _stop(procs):
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class _Watch:
    """Latest metrics values per ``<role>/<id>`` seen on the bus."""

    def __init__(self, session) -> None:
        self.latest: dict[str, dict] = {}
        self.sub = session.declare_subscriber("metrics/**", self._on)

    def _on(self, sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), expect="metrics")
        self.latest[f"{msg['role']}/{msg['id']}"] = msg["values"]

    def get(self, who: str, key: str, default=0):
        return self.latest.get(who, {}).get(key, default)


def _open(config, timeout_s=15.0):
    end = time.monotonic() + timeout_s
    while True:                                   # the router process may still be starting
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def _bad_messages(obs_dim: int, act_dim: int) -> list[bytes]:
    good = dict(actor_id=77, policy_version=0, seq=0, obs=np.zeros((4, obs_dim), np.float32),
                actions=np.zeros((4, act_dim), np.float32), rewards=np.zeros(4, np.float32),
                next_obs=np.zeros((4, obs_dim), np.float32), terminated=np.zeros(4, bool), episode_lengths=[],
                episode_returns=[])
    short_next = wire.encode("transitions", **{**good, "next_obs": np.zeros((3, obs_dim), np.float32)})
    nan_reward = wire.encode("transitions", **{**good, "rewards": np.full(4, np.nan, np.float32)})
    return [b"\x93garbage", short_next, nan_reward]


def _transitions(n=5, obs_dim=3, act_dim=2, actor_id=1, version=0):
    rng = np.random.default_rng(actor_id)
    return dict(actor_id=actor_id, policy_version=version, seq=0, obs=rng.standard_normal((n, obs_dim), dtype=np.float32),
                actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32), rewards=rng.random(n, dtype=np.float32),
                next_obs=rng.standard_normal((n, obs_dim), dtype=np.float32), terminated=np.arange(n) % 2 == 0,
                episode_lengths=[7], episode_returns=[1.5])


def test_transitions_round_trip_and_named_errors():
    fields = _transitions()
    msg = wire.decode(wire.encode("transitions", **fields), expect="transitions")
    for key in ("obs", "actions", "rewards", "next_obs", "terminated"):
        np.testing.assert_array_equal(msg[key], fields[key])
    assert (msg["actor_id"], msg["episode_lengths"], msg["episode_returns"]) == (1, [7], [1.5])
    bad = {"actions": np.zeros((4, 2), np.float32), "terminated": np.zeros((5, 1), bool),
           "rewards": np.zeros((5, 1), np.float32), "obs": np.zeros((5, 3), np.float64)}
    for name, value in bad.items():
        with pytest.raises(wire.WireError) as err:
            wire.decode(wire.encode("transitions", **{**fields, name: value}), expect="transitions")
        assert err.value.field == name
    with pytest.raises(wire.WireError) as err:                 # a V-MPO learner refuses SAC data by kind
        wire.decode(wire.encode("transitions", **fields), expect="unroll")
    assert err.value.field == "kind"


def test_replay_state_round_trip_restores_items_cursor_and_count(tmp_path):
    from lsp_core.highlevel.replay import ReplayBuffer
    from lsp_core.runio import load_torch, save_torch

    fields = {"obs": (2,), "rewards": ()}
    replay = ReplayBuffer(4, fields)
    replay.add(obs=np.arange(10).reshape(5, 2), rewards=np.arange(5))     # wraps: items 4,1,2,3; cursor 1
    save_torch(tmp_path / "replay.pt", replay.state_dict())
    same = ReplayBuffer(4, fields)
    same.load_state_dict(load_torch(tmp_path / "replay.pt"))           # weights_only load works
    assert (len(same), same.cursor, same.num_added) == (4, 1, 5)
    np.testing.assert_array_equal(same.data["rewards"], [4, 1, 2, 3])
    same.add(obs=np.zeros((1, 2)), rewards=[9.0])                        # the next item overwrites the oldest
    np.testing.assert_array_equal(same.data["rewards"], [4, 9, 2, 3])
    bigger = ReplayBuffer(8, fields)                                    # a full ring unrolls oldest-first
    bigger.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(bigger.data["rewards"][:4], [1, 2, 3, 4])
    assert (len(bigger), bigger.cursor, bigger.num_added) == (4, 4, 5)
    partial = ReplayBuffer(4, fields)
    partial.add(obs=np.ones((2, 2)), rewards=[1.0, 2.0])
    state = partial.state_dict()
    assert state["data"]["obs"].shape == (2, 2)                        # only the filled part is saved
    with pytest.raises(ValueError, match="field 'obs' has shape"):
        ReplayBuffer(4, {"obs": (3,), "rewards": ()}).load_state_dict(state)
    with pytest.raises(ValueError, match="missing fields \\['terminated'\\]"):
        ReplayBuffer(4, {**fields, "terminated": ()}).load_state_dict(state)
    with pytest.raises(ValueError, match="does not fit capacity 1"):
        ReplayBuffer(1, fields).load_state_dict(state)
    with pytest.raises(ValueError, match="missing \\['num_added'\\]"):
        ReplayBuffer(4, fields).load_state_dict({k: v for k, v in state.items() if k != "num_added"})


def test_replay_feeder_follows_the_warmup_and_update_schedule():
    from lsp_core.highlevel.sac import SACConfig
    from services.learner.sac import ReplayFeeder, sac_config

    cfg = SACConfig(batch_size=4, samples_per_update=10, grad_steps=3, warmup_samples=20, replay_size=100, hidden=8)
    feeder = ReplayFeeder(cfg, obs_dim=3, act_dim=2)
    batches = []
    for chunk in range(9):                                    # 5 samples per message: 45 samples in all
        feeder.add(wire.decode(wire.encode("transitions", **_transitions(actor_id=chunk % 2)), expect="transitions"))
        while (batch := feeder.next_batch(version=len(batches))) is not None:
            batches.append(batch)
    assert len(batches) == 3 * 3                              # hand count: 3 steps each at 20 (warm-up's end), 30, 40
    assert batches[0]["obs"].shape == (4, 3) and batches[0]["terminated"].dtype == torch.float32
    assert feeder.counts["from_actor_0"] == 25 and feeder.counts["from_actor_1"] == 20
    feeder.add({**_transitions(obs_dim=4), "kind": "transitions"})
    assert feeder.counts["dropped_shape"] == 1 and feeder.replay.num_added == 45
    assert sac_config("tiny", {"hidden": 32}).hidden == 32
    with pytest.raises(ValueError, match="unknown SAC config fields"):
        sac_config("tiny", {"hiden": 32})


def test_sac_learner_and_two_actors_over_the_bus(tiny_models, tmp_path):
    from services.bus.session import BusConfig, make_zenoh_config
    from services.actors.highlevel import obs_spec

    run_dir, _, _ = tiny_models
    spec = obs_spec(str(run_dir), "gototargets")
    port, run = free_port(), "sacdist"
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = ["--connect", endpoint, "--namespace", run]
    procs = [_spawn(["router", "--listen", endpoint], tmp_path / "router.log")]
    session = None
    try:
        procs.append(_spawn(["learner", "--algo", "sac", "--preset", "tiny", "--policy", "highlevel", "--publish-every", "2",
                             "--run-dir", str(tmp_path / "learner"), "--obs-spec", json.dumps(dataclasses.asdict(spec)),
                             "--set", "warmup_samples=64", "--set", "batch_size=32", "--set", "samples_per_update=16",
                             "--set", "grad_steps=4", "--set", "hidden=32", *bus], tmp_path / "learner.log"))
        for ident in (1, 2):
            procs.append(_spawn(["highlevel", "actor", "--id", str(ident), "--vae-run-dir", str(run_dir), "--envs", "2",
                                 "--batch-steps", "8", *bus], tmp_path / f"actor{ident}.log"))
        session = _open(make_zenoh_config(BusConfig(connect=[endpoint], run=run)))
        watch = _Watch(session)
        injector = session.declare_publisher("traj/77", congestion_control=zenoh.CongestionControl.BLOCK)

        def done() -> bool:
            return (all(watch.get("learner/0", f"learner/from_actor_{i}") > 0 for i in (1, 2))
                    and watch.get("learner/0", "learner/updates") >= 8
                    and all(watch.get(f"actor/{i}", "policy_version") >= 4 for i in (1, 2))
                    and watch.get("learner/0", "learner/dropped_bad") >= 3)

        deadline, injected = time.monotonic() + 60, False      # returns as soon as done(); slack for a loaded CI box
        while time.monotonic() < deadline and not done():
            assert all(p.poll() is None for p in procs), [(p.args[1:3], p.returncode) for p in procs]
            if not injected and "learner/0" in watch.latest:
                for data in _bad_messages(spec.obs_policy_dim, spec.act_dim):
                    injector.put(data)
                injected = True
            time.sleep(0.2)
        learner = watch.latest.get("learner/0", {})
        assert all(learner.get(f"learner/from_actor_{i}", 0) > 0 for i in (1, 2)), learner
        assert learner.get("learner/updates", 0) >= 8 and learner.get("policy_version", 0) >= 8, learner
        assert learner.get("learner/dropped_bad", 0) >= 3, learner          # all three malformed messages refused
        assert learner.get("learner/from_actor_77", 0) == 0, learner
        for i in (1, 2):
            actor = watch.latest.get(f"actor/{i}", {})
            assert actor.get("policy_version", 0) >= 4 and actor.get("weights_applied", 0) >= 2, actor
        assert np.isfinite(learner["loss/critic"]) and np.isfinite(learner["loss/policy"]), learner
        # App. C.4's ratio across processes: actors pause at the learner's sample budget (4 x samples_per_update
        # ahead of what its gradient steps used); unthrottled, 2 actors outrun the learner by thousands of samples
        used = 64 + -(-learner["learner/updates"] // 4) * 16
        assert learner["learner/samples"] - used <= 64 + 4 * 16, learner
        assert sum(watch.get(f"actor/{i}", "throttled_waits") for i in (1, 2)) > 0, watch.latest
    finally:
        if session is not None:
            session.close()
        _stop(procs)
    assert procs[1].returncode == 0, (tmp_path / "learner.log").read_text()[-3000:]
    assert list((tmp_path / "learner" / "checkpoints").glob("learner_*.pt"))
