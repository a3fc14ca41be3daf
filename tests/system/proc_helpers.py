"""Shared pieces of the tests that run real lsp processes: polling, finding and stopping children."""
from __future__ import annotations

import os
import re
import signal
import subprocess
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
