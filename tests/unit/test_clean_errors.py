"""Bad input to ``lsp data import``, ``lsp train vae``, ``lsp train lowlevel`` and ``lsp render`` ends in one line
naming what was wrong, a non-zero exit and nothing half-written (DESIGN.md "Stages and the artifacts between them")."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lsp_core.mocap.store import split_of, write_clip, write_feature_stats, write_index
from services.cli.main import main

ROOT = Path(__file__).resolve().parents[2]


def _store(path: Path, clips=("01_01", "01_02", "01_03")) -> Path:
    """A real (tiny) store: standing poses written by the importer's own writers."""
    qpos = np.zeros((60, 63))
    qpos[:, 2], qpos[:, 3] = 0.9, 1.0                 # root height, identity root quaternion
    entries = []
    for clip_id in clips:
        write_clip(path, clip_id, qpos)
        entries.append({"id": clip_id, "tag": "stand", "provenance": "cmu", "file": f"{clip_id}.amc", "frames": 60,
                        "seconds": 1.8, "split": split_of(clip_id)})
    write_index(path, entries, 0.03)
    write_feature_stats(path)
    return path


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("case", ["empty", "all_bad", "missing"])
def test_data_import_without_a_clip_names_the_folder_and_writes_nothing(tmp_path, capsys, case):
    src = tmp_path / case
    if case != "missing":
        src.mkdir()
    if case == "all_bad":
        (src / "a.amc").write_text("not a motion file\n")
        (src / "b.amc").write_bytes(b"\xff\xfe\x00")
    out = tmp_path / "store"
    assert main(["data", "import", str(src), "--out", str(out), "--no-progress"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("lsp data import: no clips imported from ") and str(src) in line
    assert not out.exists()                                  # no empty clips/ folder left behind


def test_data_import_into_an_existing_store_keeps_it(tmp_path, capsys):
    store = _store(tmp_path / "store")
    before = sorted(p.name for p in (store / "clips").iterdir())
    (tmp_path / "empty").mkdir()
    assert main(["data", "import", str(tmp_path / "empty"), "--out", str(store), "--no-progress"]) == 1
    assert sorted(p.name for p in (store / "clips").iterdir()) == before


@pytest.mark.parametrize("damage", ["garbage_index", "binary_index", "list_index", "truncated_clip"])
def test_train_vae_on_a_damaged_store_names_the_file_and_leaves_no_run_dir(tmp_path, capsys, damage):
    store = _store(tmp_path / "store")
    if damage == "garbage_index":
        bad = store / "index.json"
        bad.write_text("{garbage")
    elif damage == "binary_index":
        bad = store / "index.json"
        bad.write_bytes(b"\x89PNG\xff\xfe")
    elif damage == "list_index":
        bad = store / "index.json"
        bad.write_text("[1, 2]")
    else:
        bad = store / "clips" / "01_02.npz"
        bad.write_bytes(bad.read_bytes()[:300])
    run = tmp_path / "vae"
    code = main(["train", "vae", "--data", str(store), "--out", str(run), "--preset", "tiny", "--steps", "2",
                 "--no-progress"])
    assert code != 0
    line = _one_line(capsys.readouterr().err)
    assert str(bad) in line
    assert not run.exists()                                 # no config.json from a run that never started


def test_new_run_dir_removes_a_fresh_dir_only_when_nothing_was_saved(tmp_path):
    from lsp_core.runio import new_run_dir, write_json

    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError), new_run_dir(fresh):
        write_json(fresh / "config.json", {})
        raise RuntimeError("data went bad")
    assert not fresh.exists()
    saved = tmp_path / "saved"
    with pytest.raises(RuntimeError), new_run_dir(saved):
        (saved / "vae.pt").parent.mkdir(parents=True)
        (saved / "vae.pt").write_bytes(b"x")
        raise RuntimeError("crash after a checkpoint")
    assert (saved / "vae.pt").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(RuntimeError), new_run_dir(existing):
        raise RuntimeError("a resumed run failing")
    assert existing.is_dir()


def test_render_mp4_without_ffmpeg_writes_a_gif_and_says_so(tmp_path):
    """Fresh process with a PATH that has no ffmpeg: the GIF fallback is announced before simulating."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    out = tmp_path / "ep.mp4"
    env = {**os.environ, "PATH": str(bindir), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "services.cli", "render", "--task", "gototargets", "--out", str(out),
                           "--steps", "4"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    if "skipped" in proc.stdout:
        pytest.skip(proc.stdout.strip())
    lines = proc.stdout.strip().splitlines()
    assert "ffmpeg is not on PATH" in lines[0] and str(out.with_suffix(".gif")) in lines[0]
    assert lines[-1].startswith(f"wrote {out.with_suffix('.gif')}")
    from PIL import Image

    with Image.open(out.with_suffix(".gif")) as gif:
        assert gif.n_frames >= 2
    assert not out.exists()


def test_render_rejects_an_unknown_suffix_before_simulating(capsys, tmp_path):
    from lsp_core.envs.render import gl_available

    if not gl_available()[0]:
        pytest.skip("no GL: lsp render skips before checking --out")
    assert main(["render", "--task", "gototargets", "--out", str(tmp_path / "ep.avi"), "--steps", "2"]) == 78
    assert "use .png (a strip of frames), .gif or .mp4" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("item, named", [("lr_decay=5", "lr_decay"), ("lr=fast", "'lr=fast'"), ("lr", "KEY=VALUE"),
                                         ("lr_final_fraction=2", "lr_final_fraction")])
def test_train_lowlevel_names_a_bad_set_override_before_starting_anything(tmp_path, capsys, item, named):
    from services.cli.common import EXIT_CONFIG

    rc = main(["train", "lowlevel", "--preset", "cpu", "--run-dir", str(tmp_path / "run"), "--set", item])
    assert rc == EXIT_CONFIG
    assert named in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "run").exists()


def test_long_horizon_training_is_refused_in_one_line_before_anything_starts(capsys, tmp_path):
    """`lsp train lowlevel --long-horizon` needs a VAE (which decodes the continuations) and a prior (which samples
    them); without either it stops with one line naming the missing piece, before a process starts."""
    store = _store(tmp_path / "store")
    assert main(["train", "lowlevel", "--preset", "tiny", "--data", str(store), "--long-horizon",
                 "--run-dir", str(tmp_path / "low")]) == 78
    assert "--long-horizon needs --vae-run-dir" in _one_line(capsys.readouterr().err)
    vae_run = tmp_path / "vae"
    vae_run.mkdir()
    assert main(["train", "lowlevel", "--preset", "tiny", "--data", str(store), "--long-horizon", "--vae-run-dir",
                 str(vae_run), "--run-dir", str(tmp_path / "low")]) == 78
    assert f"no prior.pt in {vae_run}" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "low").exists()
