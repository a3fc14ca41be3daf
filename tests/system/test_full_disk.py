"""A real learner on a real full disk (docs/DESIGN.md "Trust"): its run directory on a small tmpfs, filled to the
last byte while it runs, then freed. The learner must stay up, say so once with the free space, and checkpoint
again once space is back. Needs root (mount); LSP_FULL_DISK_S sets how long the disk stays full (default 20 s;
docs/results.md reports a 300 s run)."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.system.proc_helpers import stop_group, until

pytestmark = pytest.mark.slow
SPEC = json.dumps({"obs_policy_dim": 6, "obs_value_dim": 9, "act_dim": 3, "reward_names": ["a", "b"]})


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _fill(folder: Path) -> Path:
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
        try:                                   # the last partial block too
            while True:
                f.write(b"\0" * 512)
        except OSError:
            pass
    return filler


def test_learner_survives_a_full_disk_and_checkpoints_once_space_is_back(small_disk, tmp_path):
    from services.launch.supervisor import free_port

    full_s = float(os.environ.get("LSP_FULL_DISK_S", "20"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir, log_path = small_disk / "run", tmp_path / "learner.log"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    with open(log_path, "wb") as log:
        learner = subprocess.Popen([sys.executable, "-m", "services.cli", "learner", "--preset", "tiny", "--obs-spec", SPEC,
                                    "--set", "hidden=16", "--connect", endpoint, "--namespace", "fulldisk",
                                    "--run-dir", str(run_dir), "--checkpoint-every-s", "1"],
                                   stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        baseline = run_dir / "checkpoints" / "learner_000000000.pt"
        assert until(baseline.exists, 90), log_path.read_text()[-3000:]
        filler = _fill(small_disk)
        time.sleep(full_s)
        assert learner.poll() is None, log_path.read_text()[-3000:]
        text = log_path.read_text()
        assert text.count("not written") == 1 and " free" in text, text[-3000:]
        assert "lsp_core/" not in text and "services/" not in text, text[-3000:]   # no traceback of ours
        filler.unlink()
        freed = time.time()
        assert until(lambda: "written after" in log_path.read_text(), 30), log_path.read_text()[-3000:]
        assert baseline.stat().st_mtime >= freed - 1 and not list(baseline.parent.glob(".*.tmp"))
        assert learner.poll() is None
    finally:
        stop_group(learner)
        stop_group(router)
