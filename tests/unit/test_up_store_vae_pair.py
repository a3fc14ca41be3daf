"""`lsp up` refuses a clip store and a VAE run whose latents were encoded from another store before it starts
anything, naming both real paths and the `lsp encode` command that fixes it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

from services.cli import main
from services.launch.supervisor import free_port


def test_lsp_up_refuses_latents_of_another_store_before_starting(small_store, tmp_path):
    vae_run = tmp_path / "vae"                                 # a real (2-step) VAE run, its latents from small_store
    assert main(["train", "vae", "--preset", "tiny", "--data", str(small_store.path), "--run-dir", str(vae_run),
                 "--steps", "2", "--no-progress"]) == 0
    assert main(["encode", "--run-dir", str(vae_run), "--data", str(small_store.path), "--no-progress"]) == 0
    other = tmp_path / "other_store"
    shutil.copytree(small_store.path, other)                  # a real store at another path
    run_dir = tmp_path / "up"
    argv = [sys.executable, "-m", "services.cli", "up", "--algo", "vmpo", "--preset", "tiny", "--actors", "1",
            "--envs-per-actor", "1", "--data", str(other), "--vae-run-dir", str(vae_run), "--seconds", "30",
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run_dir)]
    start = time.monotonic()
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": os.getcwd()})
    took = time.monotonic() - start
    message = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.stdout
    assert out.returncode == 78, out.stdout[-2000:] + out.stderr[-2000:]
    assert str(other.resolve()) in message and str(small_store.path) in message, message
    assert f"lsp encode --run-dir {vae_run.resolve()} --data {other.resolve()}" in message, message
    assert "RUN " not in message.replace("VAE_RUN", "")
    assert not (run_dir / "logs" / "router.log").exists(), "children were started before the refusal"
    assert took < 60, f"refused after {took:.0f} s"
