"""metrics.jsonl and its TensorBoard twin (lsp_core/runio.py): bad lines skipped and counted, a restarted
writer starts a fresh line, event files hold the same values (read back with TensorBoard's own reader),
and every writer leaves a learning-curve PNG."""
import json
import sys

import pytest

from lsp_core.runio import MetricsWriter, curve_keys, read_metrics, read_metrics_counted


def test_read_metrics_skips_and_counts_bad_lines(tmp_path, caplog):
    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"step": 1, "loss/x": 0.5}\n\xff\xfe garbage\n[1, 2]\n3\n"text"\n\n{"step": 2, "loss/x": 0.25}\n'
                     b'{"step": 3, "loss/')
    rows, bad = read_metrics_counted(path)
    assert rows == [{"step": 1, "loss/x": 0.5}, {"step": 2, "loss/x": 0.25}]
    assert bad == 5                                   # invalid UTF-8, a list, a number, a string, a cut-off object
    with caplog.at_level("WARNING", logger="lsp.runio"):
        assert read_metrics(path) == rows
    assert any("skipped 5 unreadable line(s)" in r.getMessage() for r in caplog.records)


def test_writer_restarted_after_a_crash_starts_a_fresh_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "loss/x": 1.0}\n{"step": 2, "loss/')        # the crashed writer's half line
    writer = MetricsWriter(path, tensorboard=False, curve_png=None)
    writer.write({"step": 3, "loss/x": 0.5})
    writer.close()
    rows, bad = read_metrics_counted(path)
    assert [r["step"] for r in rows] == [1, 3] and bad == 1
    writer = MetricsWriter(path, tensorboard=False, curve_png=None)          # a clean file gets no blank line
    writer.write({"step": 4})
    writer.close()
    assert path.read_text().count("\n\n") == 0 and read_metrics_counted(path) == (rows + [read_metrics(path)[-1]], 1)


def test_tensorboard_events_hold_the_same_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    writer = MetricsWriter(tmp_path / "metrics.jsonl")
    rows = [{"learner/updates": 10, "loss/policy": 0.5, "rollout/episode_return": 3.0, "note": "text"},
            {"learner/updates": 20, "loss/policy": 0.25, "rollout/episode_return": 4.5}]
    for row in rows:
        writer.write(row)
    writer.close()
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"loss/policy", "rollout/episode_return"}
    assert [(e.step, e.value) for e in acc.Scalars("loss/policy")] == [(10, 0.5), (20, 0.25)]
    assert [(e.step, e.value) for e in acc.Scalars("rollout/episode_return")] == [(10, 3.0), (20, 4.5)]
    assert (tmp_path / "plots" / "learning_curve.png").stat().st_size > 1000


def test_writer_without_tensorboard_warns_once_and_keeps_the_jsonl(tmp_path, monkeypatch, caplog):
    import lsp_core.runio as runio

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)        # as if the package were not installed
    monkeypatch.setattr(runio, "_TB_WARNED", False)
    with caplog.at_level("WARNING", logger="lsp.runio"):
        for name in ("a", "b"):
            writer = MetricsWriter(tmp_path / name / "metrics.jsonl", curve_png=None)
            writer.write({"step": 1, "loss/x": 2.0})
            writer.close()
    warnings = [r.getMessage() for r in caplog.records if "TensorBoard" in r.getMessage()]
    assert len(warnings) == 1 and "pip install tensorboard" in warnings[0]
    assert json.loads((tmp_path / "b" / "metrics.jsonl").read_text())["loss/x"] == 2.0
    assert not (tmp_path / "a" / "tensorboard").exists()


def test_curve_keys_pick_losses_returns_and_rates():
    rows = [{"time": 1.0, "learner/updates": 1, "learner/bytes": 9, "policy_version": 1, "loss/policy": 0.1,
             "rollout/episode_return": 2.0, "env_steps_per_s": 100.0, "time/elapsed_s": 3.0, "vae/kl": 0.2}]
    assert curve_keys(rows) == ["loss/policy", "rollout/episode_return", "env_steps_per_s", "vae/kl"]
