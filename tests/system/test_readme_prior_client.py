"""The README's "Query the prior from your program" example runs as written against a real `lsp router`
and `lsp serve prior` (only the router host and the run name are substituted), and prints the shapes
the README's comments promise."""
from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from lsp_core.highlevel.integrations import PriorUnavailable
from services.bus.prior_client import PriorClient
from services.launch.supervisor import free_port
from tests.system.proc_helpers import stop_group

README = Path(__file__).resolve().parents[2] / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text[text.index("### Query the prior from your program"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_prior_client_example_runs_against_a_local_service(tiny_models, tmp_path):
    run_dir, _, _ = tiny_models
    port = free_port()
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-m", "services.cli", *argv], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
             for argv in (["router", "--listen", f"tcp/127.0.0.1:{port}"],
                          ["serve", "prior", "--run-dir", str(run_dir), "--namespace", "readme",
                           "--connect", f"tcp/127.0.0.1:{port}"])]
    try:
        with PriorClient(connect=f"tcp/127.0.0.1:{port}", run="readme", timeout_s=2.0, open_timeout_s=60.0) as probe:
            deadline = time.monotonic() + 120
            while True:
                try:
                    probe.explore(np.zeros((1, 1, 32), np.float32), 1, 1)
                    break
                except PriorUnavailable:
                    assert time.monotonic() < deadline, "lsp serve prior did not come up"
                    time.sleep(0.5)
        code = _example().replace("ROUTER_HOST", "127.0.0.1").replace(":7447", f":{port}")
        assert 'run="myrun"' in code
        code = code.replace('run="myrun"', 'run="readme"')
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, "README.md", "exec"), {})
        assert out.getvalue().strip() == "(4, 8, 16, 32) (4, 2, 32) (4, 16) (4, 64, 16, 2)"
    finally:
        for proc in reversed(procs):
            stop_group(proc, 10)
