"""Low-level training pieces without the bus: the actor loop on a real tracking BatchEnv with
in-memory weights and sink, the V-MPO feeder, checkpoints and resume, the fixed-seed evaluation;
then a short ``lsp train lowlevel`` run through the router (the learning check itself is slow)."""
import copy
import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from lsp_core import wire
from lsp_core.lowlevel.vmpo import Unroll
from services.actors.lowlevel import ActorConfig, InMemorySink, InMemoryWeights, make_envs, obs_spec_from_env, run_actor
from services.learner.service import Checkpoints, LearnerConfig, LearnerCore, TrajectoryBatcher, make_vmpo
from services.launch.lowlevel_runs import compare_policies, rollout_rewards

torch.set_num_threads(1)
REWARD_TERMS = ("appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination")


@pytest.fixture(scope="module")
def envs_factory(small_store):
    return lambda n, seed=0: make_envs("tracking", n, seed, str(small_store.path), use_latents=False)


@pytest.fixture(scope="module")
def spec(envs_factory):
    return obs_spec_from_env(envs_factory(1))


def _weights(spec, version=0, seed=0):
    learner, _ = make_vmpo(spec, "tiny", {}, 10, seed=seed)
    arch, params = learner.policy_weights()
    return {"version": version, "arch": arch, "params": params}


class _SwapWeightsSink(InMemorySink):
    """Publishes version 5 of the weights after the first unroll arrives (a learner update)."""

    def __init__(self, source, newer):
        super().__init__()
        self.source, self.newer = source, newer

    def put(self, unroll):
        super().put(unroll)
        if len(self.unrolls) == 1:
            self.source.set(**self.newer)


def test_lowlevel_spec_reads_tracking_layout(spec):
    assert spec.obs_policy_dim == 218 + 32 + 2                 # proprio + z_{t+k} + reference X/Y offset (App. C.3)
    assert spec.obs_value_dim == spec.obs_policy_dim + 15      # + future relative root positions
    assert spec.act_dim == 56 and spec.reward_names == REWARD_TERMS


def test_lowlevel_actor_unrolls_carry_versions_and_sum_to_the_env_reward(spec, envs_factory):
    source = InMemoryWeights()
    source.set(**_weights(spec, version=0))
    sink = _SwapWeightsSink(source, _weights(spec, version=5, seed=1))
    cfg = ActorConfig(actor_id=3, envs_per_actor=3, unroll_len=8, max_unrolls=3)
    assert run_actor(cfg, envs_factory(3, cfg.env_seed), source, sink, threading.Event()) == 3
    assert [u["policy_version"] for u in sink.unrolls] == [0, 5, 5]
    assert [u["seq"] for u in sink.unrolls] == [0, 1, 2] and all(u["actor_id"] == 3 for u in sink.unrolls)
    first = sink.unrolls[0]
    assert first["obs_policy"].shape == (9, 3, spec.obs_policy_dim) and first["actions"].shape == (8, 3, 56)
    assert first["rewards"].shape == (8, 3, 5) and first["reward_names"] == list(REWARD_TERMS)
    # consecutive unrolls chain: the last observation of one is the first of the next
    assert np.array_equal(sink.unrolls[0]["obs_policy"][-1], sink.unrolls[1]["obs_policy"][0])
    # the same seed replays the same episode's reward with a fresh env and the same actions
    replay = envs_factory(3, cfg.env_seed)
    replay.reset()
    _, reward, _, _, _ = replay.step(np.clip(first["actions"][0], -1, 1))
    assert np.allclose(first["rewards"][0].sum(-1), reward, atol=1e-5)
    decoded = wire.decode(wire.encode("unroll", **first), expect="unroll")
    assert np.array_equal(decoded["actions"], first["actions"])


def test_lowlevel_actor_episode_stats_match_terminations(spec, envs_factory):
    source, sink = InMemoryWeights(), InMemorySink()
    source.set(**_weights(spec))
    cfg = ActorConfig(actor_id=0, envs_per_actor=4, unroll_len=16, max_unrolls=2)
    run_actor(cfg, envs_factory(4), source, sink, threading.Event())
    done = sum(int((u["terminated"] | u["truncated"]).sum()) for u in sink.unrolls)
    lengths = [n for u in sink.unrolls for n in u["episode_lengths"]]
    assert done == len(lengths) and done > 0 and all(n >= 1 for n in lengths)


def _message(spec, version, batch, seed=0):
    rng = np.random.default_rng(seed)
    return {"actor_id": 0, "policy_version": version, "seq": 0, "reward_names": list(spec.reward_names),
            "obs_policy": rng.standard_normal((5, batch, spec.obs_policy_dim), dtype=np.float32),
            "obs_value_extra": rng.standard_normal((5, batch, spec.obs_value_dim - spec.obs_policy_dim), dtype=np.float32),
            "actions": rng.standard_normal((4, batch, spec.act_dim), dtype=np.float32),
            "rewards": rng.random((4, batch, len(spec.reward_names)), dtype=np.float32),
            "terminated": np.zeros((4, batch), bool), "truncated": np.zeros((4, batch), bool),
            "episode_lengths": [], "episode_returns": []}


def test_lowlevel_batcher_splits_columns_and_bounds_staleness(spec):
    batcher = TrajectoryBatcher(spec, batch_trajectories=5, max_version_lag=2)
    batcher.add(_message(spec, version=0, batch=3, seed=1))
    assert batcher.next_batch(version=1) is None                       # 3 < 5 trajectories
    second = _message(spec, version=1, batch=4, seed=2)
    batcher.add(second)
    batch = batcher.next_batch(version=1)
    assert isinstance(batch, Unroll) and batch.batch_size == 5
    assert torch.equal(batch.actions[:, 3:], torch.from_numpy(second["actions"][:, :2].copy()))
    assert batch.obs_value.shape[-1] == spec.obs_value_dim
    batcher.add(_message(spec, version=1, batch=4, seed=3))            # 2 left over + 4 = 6 columns, but ...
    assert batcher.next_batch(version=4) is None                       # ... lag 3 > 2: both dropped
    assert batcher.counts["dropped_stale"] == 2 and sorted(batcher.lags) == [0, 1]
    bad = _message(spec, version=4, batch=2)
    bad["reward_names"] = ["reward"]
    bad["rewards"] = bad["rewards"][..., :1]
    batcher.add(bad)
    assert batcher.counts["dropped_shape"] == 1 and not batcher.buffer


def test_lowlevel_batcher_memory_is_bounded_keeping_the_freshest(spec):
    batcher = TrajectoryBatcher(spec, batch_trajectories=4, max_version_lag=1000, max_buffered_batches=2)
    for seq in range(10):
        batcher.add({**_message(spec, version=seq, batch=4, seed=seq), "seq": seq})
    assert batcher.buffered == 8 and [m["seq"] for m in batcher.buffer] == [8, 9]
    assert batcher.counts["dropped_buffer_full"] == 8


def test_lowlevel_checkpoints_keep_baseline_and_skip_damaged(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=2)
    for version in (0, 10, 20, 30):
        ckpts.save({"version": version}, version)
    assert [p.name for p in ckpts.paths()] == ["learner_000000030.pt", "learner_000000020.pt", "learner_000000000.pt"]
    (tmp_path / "learner_000000040.pt").write_bytes(b"torn write from outside")
    state, path = ckpts.load_latest()
    assert state["version"] == 30 and path.name == "learner_000000030.pt"


def test_lowlevel_learner_core_resume_continues_training(spec, tmp_path):
    cfg = LearnerConfig(preset="tiny", max_version_lag=100)
    core = LearnerCore(cfg, spec, tmp_path)
    assert core.resume() == 0
    for i in range(4):
        core.ingest([_message(spec, version=core.algo.version, batch=16, seed=i)])
        assert core.train_once() is not None
    core.save()
    expected = copy.deepcopy(core.algo.policy.state_dict())
    again = LearnerCore(cfg, spec, tmp_path)
    assert again.resume() == 4
    for key, value in again.algo.policy.state_dict().items():
        assert torch.equal(value, expected[key])
    summary = core.summary()
    assert summary["learner/updates"] == 4 and summary["learner/env_steps"] == 4 * 4 * 16 and "loss/policy" in summary


def test_lowlevel_evaluation_is_deterministic_on_fixed_seeds(spec, small_store):
    weights = _weights(spec)
    store, kwargs = str(small_store.path), {"use_latents": False}
    (r0, a0), (r1, a1) = (rollout_rewards(weights, store, kwargs, num_envs=3, max_steps=30) for _ in range(2))
    assert np.array_equal(r0, r1) and np.array_equal(a0, a1) and a0[0].all()
    same = compare_policies(weights, weights, store, kwargs, num_envs=3, max_steps=30)
    assert same["before"] == {**same["after"], "version": 0} and not same["improved"]


def _train(small_store, tmp_path, *extra):
    argv = [sys.executable, "-m", "services.cli", "train", "lowlevel", "--preset", "tiny", "--data", str(small_store.path),
            "--latents", "no", "--run-dir", str(tmp_path / "run"), "--json", *extra]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=900, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    return out, json.loads(out.stdout.strip().splitlines()[-1])


def test_lowlevel_train_command_short_run(small_store, tmp_path):
    """Short version of the learning check: 2 actors through the router, a few updates, evaluation, plot; a
    ``--set`` override reaches the learner's config (the tiny preset's lr is 1e-3)."""
    out, result = _train(small_store, tmp_path, "--updates", "6", "--envs-per-actor", "4", "--set", "lr=0.0005")
    assert result["final_version"] >= 6 and result["before"]["version"] == 0, out.stderr[-2000:]
    assert result["learning_curve_png"] and os.path.getsize(result["learning_curve_png"]) > 0
    assert (tmp_path / "run" / "logs" / "actor-1.log").exists()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["algo_config"]["lr"] == 0.0005


def test_vmpo_in_process_improves_tracking_over_the_untrained_policy(spec, small_store):
    """Short learning check (CI): the tiny V-MPO learner fed by an in-process actor loop (real tracking envs, the
    actors' own collect_unroll) for 80 updates of 16 envs x 8 steps (10k samples, about 35 s on 2 loaded cores)
    tracks better than its own untrained policy on the fixed evaluation seeds: longer episodes before early
    termination and a higher per-step reward on the steps both lived. Measured for learner seeds 0 / 1 / 2
    (loaded): episode length 5.69 -> 7.44, 5.19 -> 5.56, 7.06 -> 7.63; paired reward per step +0.019, +0.023,
    +0.021; the test runs seed 0 and asks for half of the smallest gain. (Unrolls of 8 steps, not App. C.3's 32:
    more updates for the same samples.)"""
    from lsp_core.lowlevel.rollout import EpisodeStats, collect_unroll

    store, kwargs, n = str(small_store.path), {"use_latents": False}, 16
    learner, _ = make_vmpo(spec, "tiny", {"batch_trajectories": n, "unroll_len": 8}, 10, seed=0)

    def weights():
        arch, params = learner.policy_weights()
        return {"version": learner.version, "arch": arch, "params": params}

    before = weights()
    cfg = ActorConfig(envs_per_actor=n, unroll_len=8)
    envs = make_envs("tracking", n, cfg.env_seed, store, **kwargs)
    obs, gen, episodes = envs.reset(), torch.Generator().manual_seed(0), EpisodeStats(n)
    while learner.version < 80:
        unroll, obs = collect_unroll(cfg, envs, learner.policy, obs, gen, episodes)
        learner.step(Unroll.from_arrays([unroll]))
    result = compare_policies(before, weights(), store, kwargs, max_steps=100, num_envs=16)
    b, a = result["before"], result["after"]
    assert a["episode_length"] > b["episode_length"], result
    assert a["reward_per_step_paired"] >= b["reward_per_step_paired"] + 0.01, result


@pytest.mark.slow
def test_lowlevel_vmpo_improves_tracking_over_the_untrained_policy(small_store, tmp_path):
    out, result = _train(small_store, tmp_path, "--seconds", "150")
    before, after = result["before"], result["after"]
    assert after["episode_length"] >= 1.3 * before["episode_length"], result
    assert after["reward_per_step_paired"] >= before["reward_per_step_paired"] + 0.03, result
    assert result["improved"]


def test_windowed_rate_is_the_last_window_and_lifetime_is_kept():
    """Hand-computed: 100 steps/s for 20 s, then nothing for 5 s (an outage), then 50 steps/s."""
    from services.actors.rates import WindowedRate

    rate = WindowedRate(10.0, start=0.0)
    for t in range(1, 21):
        rate.add(float(t), 100 * t)
        if t == 4:
            assert rate.rate(4.0) == 400 / 4         # younger than the window: over the time since the start
    assert rate.rate(20.0) == 1000 / 10               # (2000 - 1000) over the last 10 s
    assert rate.rate(25.0) == 500 / 10                # 5 silent seconds: halved at once...
    assert rate.lifetime(25.0) == 2000 / 25           # ...while the lifetime average hardly moves
    for t in range(26, 31):
        rate.add(float(t), 2000 + 50 * (t - 25))
    assert rate.rate(30.0) == 250 / 10                # 2250 - 2000 (t=20) over 10 s
    assert len(rate._points) <= 12                    # memory stays bounded by the window
    with pytest.raises(ValueError, match="window_s"):
        WindowedRate(0.0)
