"""The demo's distributed low-level stage on a busy machine: with 2 processes spinning on the CPUs beside it,
`lsp demo --quick` still makes its whole budget of learner updates (work, not wall seconds) and passes, and with
its output piped it prints a progress line at least every 10 s."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from services.cli.commands.bus import DEMO_LOWLEVEL_UPDATES
from services.cli.common import QUICK_DEMO_SCALE

ROOT = Path(__file__).resolve().parents[2]


def test_demo_lowlevel_stage_passes_with_both_cores_busy(small_store, tmp_path):
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        out = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--quick", "--data", str(small_store.path),
                              "--only", "distributed low-level", "--run-dir", str(tmp_path / "demo"), "--json"],
                             capture_output=True, text=True, timeout=900, cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        for proc in spinners:
            proc.kill()
            proc.wait()
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    stage = next(v for k, v in summary["steps"].items() if "low-level" in k)
    assert stage["learner_updates"] >= int(DEMO_LOWLEVEL_UPDATES * QUICK_DEMO_SCALE), stage
    assert_progress_every_10_s(out.stdout)


def assert_progress_every_10_s(stdout: str) -> None:
    """Each stage that took more than 10 s printed a `.. TITLE: still running` line for every 10 s it ran."""
    for title, seconds in re.findall(r"^-- (.+): done in ([\d.]+) s$", stdout, re.M):
        beats = stdout.count(f".. {title}: still running")
        assert beats >= int(float(seconds) // 10) - 1, f"{title}: {beats} progress lines in {seconds} s"
