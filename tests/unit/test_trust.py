"""Defence in depth without the bus (DESIGN.md "Trust"): poisoned data leaves the learners finite, damaged
checkpoints are moved aside and the newest sound one is used, actors refuse weights that do not fit their network,
and a learner identity decides who may supersede the held weights."""
import time

import numpy as np
import pytest
import torch

from lsp_core.lowlevel.vmpo import Unroll
from lsp_core.runio import CorruptCheckpoint, load_checked, save_checked
from services.actors.weights_check import WeightsRefused, check_weights
from services.bus.session import replaces
from services.learner.service import Checkpoints, LearnerConfig, LearnerCore, ObsSpec

torch.set_num_threads(1)
SPEC = ObsSpec(6, 9, 3, ("a", "b"))


def _unroll(version=0, batch=16, seed=0, value=None):
    rng = np.random.default_rng(seed)
    msg = {"kind": "unroll", "actor_id": 0, "policy_version": version, "seq": 0, "reward_names": ["a", "b"],
           "obs_policy": rng.standard_normal((5, batch, 6), dtype=np.float32),
           "obs_value_extra": rng.standard_normal((5, batch, 3), dtype=np.float32),
           "actions": rng.standard_normal((4, batch, 3), dtype=np.float32),
           "rewards": rng.random((4, batch, 2), dtype=np.float32),
           "terminated": np.zeros((4, batch), bool), "truncated": np.zeros((4, batch), bool),
           "episode_lengths": [], "episode_returns": []}
    if value is not None:
        for name in ("obs_policy", "obs_value_extra", "actions", "rewards"):
            msg[name] = np.full_like(msg[name], value)
    return msg


def _finite(module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in module.state_dict().values())


def test_five_poisoned_unrolls_leave_the_vmpo_policy_finite(tmp_path):
    core = LearnerCore(LearnerConfig(preset="tiny"), SPEC, tmp_path, {"hidden": 16})
    core.ingest([_unroll(value=3e38, seed=i) for i in range(5)])          # finite float32, absurd magnitude
    assert core.counts["dropped_bounds"] == 5 and core.counts["unrolls"] == 0
    before = {k: v.clone() for k, v in core.algo.policy.state_dict().items()}
    poisoned = Unroll.from_arrays([_unroll(value=3e38)])                   # past every bound: straight to the algorithm
    metrics = core.algo.step(poisoned)
    assert metrics["train/skipped_nonfinite"] == 1 and core.algo.version == 0
    assert all(torch.equal(v, before[k]) for k, v in core.algo.policy.state_dict().items())
    for i in range(2):                                                     # and it still learns from good data
        core.ingest([_unroll(version=core.algo.version, seed=10 + i)])
        assert core.train_once() is not None
    assert core.algo.version == 2 and _finite(core.algo.policy) and core.weights_sound()
    assert core.save() is not None


def test_poisoned_transitions_leave_the_sac_policy_finite(tmp_path):
    spec = ObsSpec(5, 5, 2, ("task",))
    core = LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path, {"hidden": 16, "warmup_samples": 0,
                                                                                  "batch_size": 8})
    rng = np.random.default_rng(0)

    def batch(value=None):
        msg = {"kind": "transitions", "actor_id": 0, "policy_version": 0, "seq": 0,
               "obs": rng.standard_normal((16, 5), dtype=np.float32),
               "next_obs": rng.standard_normal((16, 5), dtype=np.float32),
               "actions": rng.uniform(-1, 1, (16, 2)).astype(np.float32), "rewards": rng.random(16, dtype=np.float32),
               "terminated": np.zeros(16, bool), "episode_lengths": [], "episode_returns": []}
        if value is not None:
            msg.update(obs=np.full_like(msg["obs"], value), rewards=np.full_like(msg["rewards"], value))
        return msg
    core.ingest([batch(3e38) for _ in range(12)])
    assert core.counts["dropped_bounds"] == 12
    learner = core.algo.learner
    before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    core.ingest([batch() for _ in range(2)])
    good = core.feeder.replay.sample(8, rng)
    poisoned = {k: torch.full_like(v, 3e38) if k in ("obs", "rewards", "next_obs") else v for k, v in good.items()}
    assert learner.step(poisoned)["train/skipped_nonfinite"] == 1 and learner.version == 0
    assert all(torch.equal(v, before[k]) for k, v in learner.policy.state_dict().items())
    assert "train/skipped_nonfinite" not in learner.step(good) and learner.version == 1 and _finite(learner.policy)


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def test_bit_flipped_newest_checkpoint_is_moved_aside_and_the_older_sound_one_used(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=3)
    for version in (0, 10, 20):
        ckpts.save({"version": version, "w": torch.full((64,), float(version))}, version)
    _flip_a_byte(tmp_path / "learner_000000020.pt")
    state, path = ckpts.load_latest()
    assert path.name == "learner_000000010.pt" and state["version"] == 10
    assert (tmp_path / "learner_000000020.pt.corrupt").exists() and not (tmp_path / "learner_000000020.pt").exists()
    with pytest.raises(CorruptCheckpoint, match="SHA-256"):
        load_checked(tmp_path / "learner_000000020.pt.corrupt")


def test_all_checkpoints_corrupt_start_fresh_and_the_rotation_keeps_the_new_save(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=2)
    for version in (40, 50):
        ckpts.save({"version": version, "w": torch.ones(8)}, version)
    _flip_a_byte(tmp_path / "learner_000000040.pt")
    (tmp_path / "learner_000000050.pt").write_bytes(b"torn write from outside")
    torch.save({"version": 60, "w": torch.full((8,), float("nan"))}, tmp_path / "learner_000000060.pt")  # no checksum, NaN
    assert ckpts.load_latest() is None and len(ckpts.moved_aside) == 3
    ckpts.save({"version": 3, "w": torch.ones(8)}, 3)                     # the restarted learner's first save
    ckpts.save({"version": 5, "w": torch.ones(8)}, 5)
    ckpts.save({"version": 7, "w": torch.ones(8)}, 7)
    assert [p.name for p in ckpts.paths()] == ["learner_000000007.pt", "learner_000000005.pt"]
    assert ckpts.load_latest()[0]["version"] == 7
    with pytest.raises(ValueError, match="non-finite"):
        save_checked(tmp_path / "x.pt", {"w": torch.tensor([1.0, float("inf")])})
    assert not (tmp_path / "x.pt").exists()


def _policy_msg(hidden=8, **changes):
    from lsp_core.models.d2rl import GaussianPolicy

    policy = GaussianPolicy(6, 3, hidden, 4)
    params = {k: v.detach().numpy().copy() for k, v in policy.state_dict().items()}
    msg = {"version": 1, "arch": policy.arch(), "params": params}
    msg["arch"].update(changes)
    return msg


def _check(msg):
    from lsp_core.models.d2rl import policy_from_arch

    check_weights(msg, {"net": "gaussian_d2rl", "in_dim": 6, "act_dim": 3}, policy_from_arch)


@pytest.mark.parametrize("mutate, field", [
    (lambda m: m["params"].pop(next(iter(m["params"]))), "params."),            # a parameter key missing
    (lambda m: m["params"].update(extra=np.zeros(1, np.float32)), "params.extra"),
    (lambda m: m["arch"].update(hidden=10**7), "arch.hidden"),                  # must not allocate 10**7-wide layers
    (lambda m: m["arch"].update(hidden=16), "params."),                         # arch and params disagree
    (lambda m: m["arch"].update(in_dim=7), "arch.in_dim"),                      # not this actor's env
    (lambda m: m["arch"].update(layers=True), "arch.layers"),
    (lambda m: next(iter(m["params"].values())).fill(np.nan), "params."),
    (lambda m: m["params"].update({k: v.astype(np.float64) for k, v in m["params"].items()}), "params."),
])
def test_actors_refuse_weights_that_do_not_fit_their_network(mutate, field):
    _check(_policy_msg())                                                       # the genuine message fits
    msg = _policy_msg()
    mutate(msg)
    start = time.monotonic()
    with pytest.raises(WeightsRefused) as err:
        _check(msg)
    assert err.value.field.startswith(field) and time.monotonic() - start < 1.0


def test_only_the_same_learner_supersedes_and_a_new_incarnation_needs_a_restart():
    held = {"version": 40, "learner_id": "run", "incarnation": "a"}
    assert replaces(None, held)
    assert replaces(held, {**held, "version": 41}) and not replaces(held, {**held, "version": 40})
    assert not replaces(held, {**held, "learner_id": "intruder", "version": 10**9})
    assert not replaces(held, {**held, "incarnation": "forged", "version": 10**9})      # no restart seen
    assert replaces(held, {**held, "incarnation": "b", "version": 31}, restarted=True)  # resumed from its checkpoint
