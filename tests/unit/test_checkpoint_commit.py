"""Checkpoints survive kills and full disks (docs/DESIGN.md "Trust"): one commit point per save, no leftover temp
files after a restart, and a save that fails for lack of space is reported, counted and retried while the learner
keeps training."""
import contextlib
import logging
import os
import random
import resource
import signal
import time

import numpy as np
import pytest
import torch

from lsp_core.checkpoint_io import DIGEST_KEY, checksum_path, state_digest
from lsp_core.runio import CorruptCheckpoint, load_checked, save_checked
from services.learner.service import Checkpoints, LearnerConfig, LearnerCore, ObsSpec

torch.set_num_threads(1)
SPEC = ObsSpec(6, 9, 3, ("a", "b"))


def test_resaving_a_version_with_a_stale_side_file_beside_it_still_loads(tmp_path):
    # the old format renamed the new .sha256 before the new .pt: a kill between them left a sound checkpoint beside
    # a digest of the previous bytes, and the sound file was moved aside as corrupt
    ckpts = Checkpoints(tmp_path, keep=3)
    ckpts.save({"version": 7, "w": torch.zeros(32)}, 7)
    stale = checksum_path(tmp_path / "learner_000000007.pt")
    stale.write_text("0" * 64 + "\n")                             # a digest of other bytes, as a killed writer leaves it
    ckpts.save({"version": 7, "w": torch.ones(32)}, 7)               # the same version saved again
    stale.write_text("0" * 64 + "\n")
    state, path = ckpts.load_latest()
    assert path.name == "learner_000000007.pt" and torch.equal(state["w"], torch.ones(32)) and not ckpts.moved_aside
    assert DIGEST_KEY not in state


def test_the_digest_inside_catches_changed_contents(tmp_path):
    state = {"version": 3, "w": torch.arange(64, dtype=torch.float32), "opt": {"step": 5, "m": [torch.ones(2)]}}
    save_checked(tmp_path / "a.pt", state)
    assert not checksum_path(tmp_path / "a.pt").exists()            # one file, one commit point
    assert load_checked(tmp_path / "a.pt")["opt"]["step"] == 5
    raw = torch.load(tmp_path / "a.pt", weights_only=True)
    raw["w"][10] = 1e-3                                             # a finite, loadable, wrong value
    torch.save(raw, tmp_path / "b.pt")
    with pytest.raises(CorruptCheckpoint, match="SHA-256"):
        load_checked(tmp_path / "b.pt")
    assert state_digest({"a": torch.zeros(2)}) != state_digest({"a": torch.zeros(2, dtype=torch.float64)})
    assert state_digest({"a": torch.zeros(2)}) != state_digest({"a": torch.zeros(1, 2)})


def test_an_older_checkpoint_with_its_side_file_still_loads_and_is_checked(tmp_path):
    from lsp_core.checkpoint_io import file_sha256

    path = tmp_path / "learner_000000004.pt"
    torch.save({"version": 4, "w": torch.ones(4)}, path)
    checksum_path(path).write_text(file_sha256(path) + "\n")
    assert load_checked(path)["version"] == 4
    checksum_path(path).write_text("f" * 64 + "\n")
    with pytest.raises(CorruptCheckpoint, match="SHA-256"):
        load_checked(path)


def _saver(directory, seed):
    """Child of a fork: save checkpoints forever, alternating a new version and the same version saved again."""
    rng = np.random.default_rng(seed)
    ckpts = Checkpoints(directory, keep=3)
    version = 100 + 10 * seed
    while True:
        for again in (False, True):
            version += 0 if again else 1
            ckpts.save({"version": version, "w": torch.from_numpy(rng.standard_normal(1 << 20, dtype=np.float32))},
                       version)


def test_fifty_kills_during_saves_flag_no_sound_checkpoint_and_leave_no_temp_file(tmp_path):
    rnd = random.Random(0)
    kills_mid_write = kill = 0
    # at least 50 kills, and on until 10 of them have landed inside a write (how many do depends on the host's speed:
    # 9-21 of 50 measured); at most 200
    while kill < 200 and (kill < 50 or kills_mid_write < 10):
        kill += 1
        pid = os.fork()
        if pid == 0:                                                 # the child writes until it is killed
            with contextlib.suppress(BaseException):
                _saver(tmp_path, kill)
            os._exit(1)
        time.sleep(rnd.uniform(0.02, 0.25))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        kills_mid_write += bool(list(tmp_path.glob(".*.tmp")))
        ckpts = Checkpoints(tmp_path, keep=3)                        # the restarted learner
        ckpts.remove_leftovers()
        assert not list(tmp_path.glob(".*.tmp"))
        found = ckpts.load_latest()
        assert not ckpts.moved_aside, f"kill {kill}: a sound checkpoint was flagged corrupt: {ckpts.moved_aside}"
        assert found is None or found[0]["version"] == int(found[1].stem.split("_")[1])
    assert kills_mid_write >= 10, kills_mid_write                    # the kills did land inside writes


@contextlib.contextmanager
def file_size_limit(num_bytes):
    """Writes past ``num_bytes`` fail with EFBIG in this process, as on a full disk (restored afterwards)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (num_bytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


def _unroll(version, seed):
    rng = np.random.default_rng(seed)
    return {"kind": "unroll", "actor_id": 0, "policy_version": version, "seq": seed, "reward_names": ["a", "b"],
            "obs_policy": rng.standard_normal((5, 16, 6), dtype=np.float32),
            "obs_value_extra": rng.standard_normal((5, 16, 3), dtype=np.float32),
            "actions": rng.standard_normal((4, 16, 3), dtype=np.float32),
            "rewards": rng.random((4, 16, 2), dtype=np.float32),
            "terminated": np.zeros((4, 16), bool), "truncated": np.zeros((4, 16), bool),
            "episode_lengths": [], "episode_returns": []}


def test_a_full_disk_at_saves_is_reported_once_and_training_goes_on_until_a_save_works(tmp_path, caplog):
    core = LearnerCore(LearnerConfig(preset="tiny"), SPEC, tmp_path, {"hidden": 16})
    core.resume()
    assert core.save() is not None
    with caplog.at_level(logging.ERROR, logger="lsp.learner"), file_size_limit(4096):
        for step in range(3):
            core.ingest([_unroll(core.algo.version, step)])
            assert core.train_once() is not None                    # the learner keeps learning
            assert core.save() is None                              # the save fails, and the learner lives
    errors = [r.getMessage() for r in caplog.records if "not written" in r.getMessage()]
    assert len(errors) == 1 and " free" in errors[0]                # one line, naming the free space
    assert core.counts["checkpoint_failures"] == 3 and core.save_failing
    assert not list((tmp_path / "checkpoints").glob(".*.tmp"))
    assert core.summary()["learner/checkpoint_failures"] == 3
    path = core.save()                                              # space is back
    assert path is not None and not core.save_failing and load_checked(path)["version"] == core.algo.version == 3
    assert core.summary()["learner/checkpoint_age_s"] < 5


def test_metrics_writer_drops_rows_on_a_full_disk_and_writes_again_afterwards(tmp_path):
    from lsp_core.runio import MetricsWriter, read_metrics

    writer = MetricsWriter(tmp_path / "metrics.jsonl", tensorboard=False, curve_png=None)
    writer.write({"step": 0, "loss/x": 1.0})
    size = (tmp_path / "metrics.jsonl").stat().st_size
    with file_size_limit(size + 8):
        for step in range(1, 4):
            writer.write({"step": step, "loss/x": 1.0})
    assert writer.failed_rows >= 1
    writer.write({"step": 9, "loss/x": 2.0})
    writer.close()
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")][-1] == 9


def test_run_identity_on_a_full_disk_still_gives_this_process_an_identity(tmp_path):
    from lsp_core.runio import run_identity

    with file_size_limit(0):
        ident = run_identity(tmp_path)
    assert len(ident) == 32 and not (tmp_path / "learner_id").exists() and not list(tmp_path.glob(".*.tmp"))
    assert run_identity(tmp_path) != ident == ident                # written once space is back (a new one)
    assert run_identity(tmp_path) == (tmp_path / "learner_id").read_text().strip()


def test_digest_covers_an_expanded_tensor(tmp_path):
    """A tensor whose size-1 dims have stride 0 (an expand) is hashed by its values, like its dense copy."""
    import torch

    from lsp_core.checkpoint_io import load_checked, save_checked

    expanded = torch.tensor(3.0).expand(1, 1)
    save_checked(tmp_path / "a.pt", {"x": expanded})
    save_checked(tmp_path / "b.pt", {"x": expanded.clone()})
    assert state_digest({"x": expanded}) == state_digest({"x": expanded.clone()})
    assert float(load_checked(tmp_path / "a.pt")["x"]) == 3.0
