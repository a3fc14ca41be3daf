"""Real ``lsp up`` / ``lsp actors`` / ``lsp status`` processes: bad flags fail before anything starts, a
child that exits with the configuration-error code stops the launcher (non-zero, with the child's log
tail) instead of being restarted forever, no-router commands fail in one line after ``--timeout``, and
``kill -9`` of the launcher takes every child with it."""
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from services.cli.common import EXIT_CONFIG
from services.launch.supervisor import free_port
from tests.system.proc_helpers import stop_group, until

LSP = [sys.executable, "-m", "services.cli"]


def _lsp(*args, timeout_s=120, cwd=None):
    return subprocess.run([*LSP, *args], capture_output=True, text=True, timeout=timeout_s, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": os.getcwd()})


@pytest.mark.parametrize("flags, expect", [
    (["--algo", "ppo"], "--algo 'ppo' is not one of vmpo, sac"),
    (["--algo", "sac", "--preset", "small", "--vae-run", "."], "--preset 'small' is not one of paper, tiny"),
    (["--actors", "-1"], "--actors must be >= 0, got -1"),
    (["--envs-per-actor", "0"], "--envs-per-actor must be >= 1, got 0"),
    (["--method", "explore"], "--method 'explore' applies to --algo sac only"),
    (["--algo", "sac", "--task", "gotomars", "--vae-run-dir", "."], "--task 'gotomars' is not one of"),
    (["--algo", "sac"], "give --vae-run-dir"),
    (["--task", "gotomars"], "--task 'gotomars' is not one of"),
    (["--listen", "localhost7447"], "is not an endpoint like tcp/127.0.0.1:7447"),
])
def test_up_rejects_bad_flags_before_starting_anything(tmp_path, flags, expect):
    run_dir = tmp_path / "run"
    out = _lsp("up", "--run-dir", str(run_dir), "--data", str(tmp_path), *flags, timeout_s=60)
    assert out.returncode == EXIT_CONFIG, out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[-1].startswith("lsp up: ") and expect in lines[-1], out.stderr
    assert "Traceback" not in out.stderr and not run_dir.exists()          # nothing started, nothing written


def test_up_rejects_a_missing_data_folder_and_a_taken_port(tmp_path):
    out = _lsp("up", "--data", str(tmp_path / "nowhere"), "--run-dir", str(tmp_path / "r"), timeout_s=60)
    assert out.returncode == EXIT_CONFIG and "nowhere does not exist" in out.stderr and "Traceback" not in out.stderr
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = _lsp("up", "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", str(tmp_path / "r"), timeout_s=60)
    assert out.returncode == EXIT_CONFIG and "cannot listen there" in out.stderr and "--no-router" in out.stderr


def test_up_rejects_an_unknown_preset_at_parse_time(tmp_path):
    out = _lsp("up", "--preset", "tinyy", "--run-dir", str(tmp_path / "run"), timeout_s=60)
    assert out.returncode == EXIT_CONFIG and "invalid choice: 'tinyy'" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1                      # one line, not the usage dump
    assert not (tmp_path / "run").exists()


def test_actors_rejects_a_negative_count(tmp_path):
    out = _lsp("actors", "--count", "-2", timeout_s=60)
    assert out.returncode == EXIT_CONFIG
    assert out.stderr.strip().splitlines()[-1] == "lsp actors: --count must be >= 1, got -2"


@pytest.mark.parametrize("command", [["status"], ["prior", "sample"]])
def test_no_router_fails_after_timeout_with_one_line(command):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start = time.monotonic()
    out = _lsp(*command, "--connect", endpoint, "--timeout", "1", timeout_s=60)
    assert out.returncode == 1
    assert time.monotonic() - start < 20                                     # not the 60 s it used to take
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and endpoint in lines[0] and "no router" in lines[0], out.stderr
    assert out.stdout == ""


def test_up_stops_when_a_child_has_a_configuration_error(small_store, tmp_path):
    """The learner cannot parse its --set value: it exits with EXIT_CONFIG once, the launcher stops everything,
    exits with that code and prints the learner's last log lines (which name the flag)."""
    run_dir = tmp_path / "run"
    start = time.monotonic()
    out = _lsp("up", "--preset", "tiny", "--data", str(small_store.path), "--actors", "1", "--envs-per-actor", "1",
               "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{free_port()}", "--namespace", "failfast",
               "--learner-arg=--set", "--learner-arg=lr=abc", timeout_s=180)
    assert out.returncode == EXIT_CONFIG, out.stderr[-2000:]
    assert "learner exited with code 78" in out.stderr and "restarting in" not in out.stderr
    assert f"last lines of {run_dir / 'logs' / 'learner.log'}" in out.stderr
    assert "--set 'lr=abc': the value must be JSON" in out.stderr
    assert (run_dir / "logs" / "learner.log").read_text().count("lsp learner: --set") == 1   # started once
    assert time.monotonic() - start < 120


def test_kill_9_of_the_launcher_takes_its_children_along(small_store, tmp_path):
    proc = subprocess.Popen([*LSP, "up", "--preset", "tiny", "--data", str(small_store.path), "--actors", "2",
                             "--envs-per-actor", "1", "--run-dir", str(tmp_path / "run"), "--namespace", "kill9",
                             "--listen", f"tcp/127.0.0.1:{free_port()}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    children = None
    try:
        children = until(lambda: (kids := psutil.Process(proc.pid).children()) and len(kids) == 4 and kids, 60)
        assert children, "lsp up did not start router, learner and 2 actors"
        assert all(psutil.Process(c.pid).ppid() == proc.pid for c in children)
        assert {os.getsid(c.pid) for c in children}.isdisjoint({os.getsid(proc.pid)})   # own sessions (Ctrl-C)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        gone, alive = psutil.wait_procs(children, timeout=15)
        assert not alive, f"children outlived the launcher: {[p.pid for p in alive]}"
    finally:
        stop_group(proc, 5)
        for c in children or []:
            if c.is_running():
                c.kill()
