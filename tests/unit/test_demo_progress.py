"""The demo's short stages on a busy machine: progress lines while a stage runs with output not a terminal,
and a failing low-level stage that quotes the lines of the logs it names."""
from __future__ import annotations

import contextlib
import io
import time

import pytest

from services.cli.commands import demo
from services.launch.lowlevel_runs import _check_progress, log_excerpt


def test_progress_lines_every_interval_while_a_stage_runs(tmp_path):
    assert demo.PROGRESS_EVERY_S <= 10.0
    (tmp_path / "run").mkdir()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        with demo.progress_lines("a stage", tmp_path, every_s=0.4, enabled=True):
            (tmp_path / "run" / "metrics.jsonl").write_text('{"step": 7, "loss": 1.0}\n')
            time.sleep(1.5)
    lines = out.getvalue().splitlines()
    assert len(lines) >= 3, lines
    assert all(line.startswith(".. a stage: still running, ") for line in lines)
    assert lines[-1].endswith("step 7 (run/metrics.jsonl)"), lines


def test_progress_lines_default_on_only_without_a_terminal(tmp_path):
    out = io.StringIO()                        # not a terminal: the default is on
    with contextlib.redirect_stdout(out):
        with demo.progress_lines("piped", tmp_path, every_s=0.2):
            time.sleep(0.5)
    assert "piped: still running" in out.getvalue()


def _logs(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "learner.log").write_text("INFO starting\nMuJoCo ready\nTraceback (most recent call last):\n"
                                      "  File x\nValueError: TrackingConfig.store: bad\n")
    (logs / "actor-0.log").write_text("INFO actor 0: starting at policy version 0\nINFO still waiting\n")
    return logs


def test_log_excerpt_quotes_error_lines_else_the_last_ones(tmp_path):
    text = log_excerpt(_logs(tmp_path))
    assert "learner.log: Traceback (most recent call last):" in text
    assert "learner.log: ValueError: TrackingConfig.store: bad" in text
    assert "learner.log: MuJoCo ready" not in text                  # error lines, not start-up noise
    assert "actor-0.log: INFO still waiting" in text                 # no error line: its last lines


def test_a_run_short_of_its_updates_at_the_hang_guard_is_an_error_naming_why(tmp_path):
    _logs(tmp_path)
    with pytest.raises(RuntimeError) as err:
        _check_progress(tmp_path, {"learner_updates": 3, "num_actors_alive": 2}, 25, 600.0, hang_guard=True)
    message = str(err.value)
    assert "3 of its 25 learner updates before the 600 s hang guard" in message
    assert str(tmp_path / "logs") in message and "ValueError: TrackingConfig.store: bad" in message
    _check_progress(tmp_path, {"learner_updates": 25}, 25, 600.0, hang_guard=True)      # reached: no error
    _check_progress(tmp_path, {"learner_updates": 3}, 25, 600.0, hang_guard=False)      # --seconds was the budget
