"""The README's main job: `lsp demo` runs every stage end to end on real mocap. CI runs it as `--quick` (each
training budget at a quarter, services/cli/common.py QUICK_DEMO_SCALE): every stage, its outputs and the summary are
the same code as the full demo, which took 332 s of the suite's 825 s when run here (the full demo is run by hand
before each stop)."""
import json
import os
import subprocess
import sys
from pathlib import Path

from tests.system.test_demo_busy import ROOT, assert_progress_every_10_s


def test_demo_runs_every_stage_and_writes_its_outputs(mocap_dir, tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, LSP_DATA=str(mocap_dir))
    result = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--quick", "--run-dir", str(out), "--json"],
                            capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert (out / "summary.json").exists()
    steps = summary["steps"]
    assert len(steps) >= 7 and not any("error" in s for s in steps.values())
    pngs = sorted(p.name for p in out.rglob("*.png"))
    assert {"prior_samples.png", "vae_reconstruction.png", "lowlevel_learning_curve.png"} <= set(pngs)
    store = Path(steps["mocap clip store"]["store"])      # the one default store of --data DIR: runs/data/<name>
    assert store == (ROOT / "runs" / "data" / mocap_dir.name).resolve() and (store / "index.json").exists()
    assert not (out / "store").exists()
    assert any((out / "models" / "latents").glob("*.npz"))  # latents belong to the VAE run
    assert_progress_every_10_s(result.stdout)         # output piped: a progress line at least every 10 s
