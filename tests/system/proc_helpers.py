"""Shared pieces of the tests that run real lsp processes: polling, finding and stopping children."""
from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time

import psutil


def until(predicate, timeout_s: float):
    """Poll ``predicate`` every 0.2 s until it returns something truthy (returned) or ``timeout_s`` passes (None)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    return None


def child(parent: subprocess.Popen, pattern: str):
    """The direct child process of ``parent`` whose command line matches ``pattern`` (psutil.Process), or None."""
    for proc in psutil.Process(parent.pid).children():
        try:
            if re.search(pattern, " ".join(proc.cmdline())):
                return proc
        except psutil.NoSuchProcess:
            continue
    return None


def service(snap: dict, role: str, ident: str = "0") -> dict:
    """The entry of ``role``/``ident`` in an ``lsp status`` snapshot ({} when absent)."""
    return next((s for s in snap["services"] if s["role"] == role and s["id"] == ident), {})


def stop_group(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGTERM the process group of ``proc`` (started with start_new_session), SIGKILL it after ``timeout_s``."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return proc.returncode


@contextlib.contextmanager
def lowlevel_pool(store_path, run_dir, namespace: str, peer_name: str):
    """A real ``lsp up`` low-level pool (router, V-MPO learner, 2 actors x 2 envs, tiny preset, checkpoints every
    second) on a free loopback port, and a bus session of this test on its namespace. Yields
    ``(proc, bus, monitor, endpoint)``; afterwards stops the pool and kills anything it left behind."""
    from services.bus.session import Bus, BusConfig
    from services.launch.supervisor import StatusMonitor, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "services.cli", "up", "--namespace", namespace, "--listen", endpoint, "--actors", "2",
            "--envs-per-actor", "2", "--preset", "tiny", "--data", str(store_path), "--latents", "no",
            "--run-dir", str(run_dir), "--learner-arg=--checkpoint-every-s", "--learner-arg=1"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with Bus(BusConfig(connect=[endpoint], run=namespace, open_timeout_s=60), "status", peer_name) as bus:
            yield proc, bus, StatusMonitor(bus), endpoint
    finally:
        stop_group(proc)
        for leftover in psutil.Process().children(recursive=True):   # nothing may outlive the test
            leftover.kill()


def open_session_retrying(cfg, namespace: bool = True, deadline_s: float = 30.0):
    """A Zenoh session for a test client (``cfg``: a services.bus BusConfig), retried until the router
    answers or ``deadline_s`` passes (then the last ZError is raised)."""
    import zenoh

    from services.bus.session import make_zenoh_config

    deadline = time.monotonic() + deadline_s
    while True:
        try:
            return zenoh.open(make_zenoh_config(cfg, namespace))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)
