"""The README's "Gymnasium environments" section: it lists exactly the registered ids, its Tracking example runs
as written (only the store and VAE run paths substituted), and the module-qualified id it names works in a
program that imports nothing but gymnasium."""
from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
from pathlib import Path

from lsp_core.envs.gym_env import GYM_IDS
from services.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _section() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("### Gymnasium environments")
    return text[start:text.index("\n### ", start + 1)]


def test_readme_lists_every_gymnasium_id():
    listed = re.findall(r"^\| `(lsp/[A-Za-z]+-v\d+)` \|", _section(), re.M)
    assert sorted(listed) == sorted(GYM_IDS)


def test_readme_tracking_example_runs_as_written(small_store, tmp_path):
    vae_run = tmp_path / "vae"         # a real (2-step) VAE run with the store's latents, as the demo leaves one
    assert main(["train", "vae", "--preset", "tiny", "--data", str(small_store.path), "--run-dir", str(vae_run),
                 "--steps", "2", "--no-progress"]) == 0
    assert main(["encode", "--run-dir", str(vae_run), "--data", str(small_store.path), "--no-progress"]) == 0
    code = re.search(r"```python\n(.*?)```", _section(), re.S).group(1)
    assert '"runs/data/mocap"' in code and '"runs/demo/models"' in code
    code = code.replace('"runs/data/mocap"', repr(str(small_store.path))).replace('"runs/demo/models"', repr(str(vae_run)))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), {})
    assert out.getvalue().strip() == "100000 (218,) ['appendages', 'body_quaternions', 'center_of_mass']"


def test_module_qualified_id_works_with_only_gymnasium_imported():
    script = ('import sys, gymnasium as gym\nassert "lsp_core" not in sys.modules\n'
              'env = gym.make("lsp_core.envs:lsp/GoToTargets-v0")\nobs, _ = env.reset(seed=0)\n'
              'print(env.spec.id, env.spec.max_episode_steps, sorted(obs))')
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1].startswith("lsp/GoToTargets-v0 1000 ")
