"""PriorClient at a user's end, as the README promises: it imports without torch (numpy, msgpack and
eclipse-zenoh only), gives up after ``timeout_s`` when no router answers, and names the endpoint and the
namespace when no prior service answers."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from lsp_core.interfaces import PriorUnavailable
from services.bus.prior_client import PriorClient
from services.launch.supervisor import free_port

# torch made unimportable (None in sys.modules makes `import torch` raise ImportError), as in a venv without it
NO_TORCH = """
import json, sys, time
sys.modules["torch"] = None
from services.bus.prior_client import PriorClient, PriorUnavailable
heavy = sorted(m for m in ("torch", "mujoco", "dm_control", "gymnasium", "matplotlib", "scipy") if sys.modules.get(m))
start = time.monotonic()
try:
    PriorClient(connect="tcp/127.0.0.1:{port}", run="nobody", timeout_s=1.0)
    error = None
except PriorUnavailable as exc:
    error = str(exc)
print(json.dumps({{"heavy": heavy, "error": error, "waited_s": time.monotonic() - start}}))
"""


def test_prior_client_imports_and_fails_cleanly_without_torch():
    port = free_port()
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    out = subprocess.run([sys.executable, "-c", NO_TORCH.format(port=port)], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["heavy"] == [], f"importing PriorClient loaded {report['heavy']}"
    assert report["error"] and f"127.0.0.1:{port}" in report["error"]


def test_prior_client_honours_timeout_s_with_no_router():
    port = free_port()
    start = time.monotonic()
    with pytest.raises(PriorUnavailable, match=f"no router at tcp/127.0.0.1:{port} after 1.5s"):
        PriorClient(connect=f"tcp/127.0.0.1:{port}", run="x", timeout_s=1.5)
    waited = time.monotonic() - start
    assert 1.4 <= waited < 5.0, f"waited {waited:.1f}s for timeout_s=1.5"


def test_prior_client_names_namespace_and_endpoint_when_no_service_answers():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
                              env={**os.environ, "PYTHONPATH": os.getcwd()}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        with PriorClient(connect=endpoint, run="wrongname", timeout_s=0.5, open_timeout_s=60.0) as client:
            with pytest.raises(PriorUnavailable) as err:
                client.explore(np.zeros((1, 1, 32), np.float32), 1, 2)
        message = str(err.value)
        assert "'wrongname'" in message and endpoint in message and "prior/sample" in message
        assert "\n" not in message
    finally:
        router.terminate()
        router.wait(20)


def test_integrations_re_exports_the_same_error():
    from lsp_core.highlevel import integrations

    assert integrations.PriorUnavailable is PriorUnavailable
