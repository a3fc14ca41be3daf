"""AMC import through dm_control's parse_amc, the clip store, and bad-input handling."""
import json
import shutil

import numpy as np
import pytest

from lsp_core.mocap import ClipStore, MissingLatentsError, StoreError
from lsp_core.mocap.amc import MIN_FRAMES, lowest_foot_height
from lsp_core.mocap.importer import import_clips
from lsp_core.mocap.store import split_of
from services.cli import main as lsp


def test_zero_first_frame_of_09_10_is_dropped(amc_dir, small_store):
    from dm_control.suite.utils import parse_amc

    raw = parse_amc.parse(str(amc_dir / "09_10.amc"))
    zero = np.abs(np.stack(raw)).sum(axis=1) == 0
    assert zero[0]  # the known bad first frame (the file has a few of them)
    kept = int((~zero).sum())
    expected = len(np.arange(0.0, (kept - 1) / 120 + 1e-9, 0.03))
    assert small_store.info("09_10")["frames"] == expected
    assert small_store.qpos("09_10")[0, 2] > 0.5  # a standing root height, not the zero frame


def test_qpos_is_clean_and_on_the_floor(small_store):
    for clip_id in small_store.ids():
        qpos = small_store.qpos(clip_id)
        assert qpos.shape[1] == 63 and np.isfinite(qpos).all()
        assert np.allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1, atol=1e-9)
        assert (np.sum(qpos[1:, 3:7] * qpos[:-1, 3:7], axis=1) > 0).all()  # sign continuity
        assert np.abs(np.diff(qpos[:, 7:], axis=0)).max() < np.pi  # unwrapped hinges
        feet = lowest_foot_height(qpos)
        assert -0.02 < np.percentile(feet, 2) < 0.02, clip_id
        if small_store.info(clip_id)["tag"] == "walk":
            assert np.median(feet) < 0.08, clip_id


def test_hinges_map_by_name(amc_dir):
    """A V2020 hinge equals the suite humanoid_CMU joint of the same name (before resampling)."""
    from dm_control.suite import humanoid_CMU
    from dm_control.suite.utils import parse_amc

    from lsp_core.body import humanoid
    from lsp_core.mocap.amc import _suite_converter

    physics = humanoid_CMU.Physics.from_xml_string(*humanoid_CMU.get_model_and_assets())
    converted = parse_amc.convert(str(amc_dir / "02_01.amc"), physics, 0.03).qpos.T  # dm_control's own route
    from lsp_core.mocap.amc import load_amc

    ours = load_amc(amc_dir / "02_01.amc")
    _, suite_names = _suite_converter()
    n = min(len(converted), len(ours))
    for name in ("lfemurrx", "rtibiarx", "lhumerusrz", "headry"):
        a = ours[:n, 7 + humanoid.hinge_names().index(name)]
        b = converted[:n, 7 + suite_names.index(name)]
        assert np.abs(a - b).max() < 0.05, name  # same angles; resampling differs (spline vs linear)


# The held-out clips among subjects 01-39, trials 01-10 (sha1(id) mod 100 < 15), pinned when the rule was chosen:
# a change of the rule, its salt or its threshold moves clips between train and valid and must be deliberate.
PINNED_VALID = ["01_05", "02_01", "02_04", "02_06", "05_03", "07_01", "07_08", "08_04", "10_01", "10_08", "11_01", "11_03",
                "11_06", "13_03", "13_04", "15_05", "15_06", "16_03", "16_05", "20_04", "20_08", "21_06", "21_10", "22_05",
                "23_01", "23_04", "23_07", "24_04", "25_02", "25_06", "26_02", "26_03", "27_10", "28_06", "30_02", "30_03",
                "30_08", "32_02", "32_07", "33_09", "34_03", "35_04", "36_02", "37_07", "37_10", "38_05", "39_08", "39_10"]


def test_split_ids_are_pinned_and_about_15_percent():
    import hashlib

    ids = [f"{s:02d}_{t:02d}" for s in range(1, 40) for t in range(1, 11)]
    valid = [i for i in ids if split_of(i) == "valid"]
    assert valid == PINNED_VALID
    assert 0.10 < len(valid) / len(ids) < 0.20
    # by hand: sha1("02_01") mod 100 and sha1("09_10") mod 100 against the 15 % threshold
    assert int(hashlib.sha1(b"02_01").hexdigest(), 16) % 100 < 15 <= int(hashlib.sha1(b"09_10").hexdigest(), 16) % 100
    assert (split_of("02_01"), split_of("09_10"), split_of("118_01")) == ("valid", "train", "train")
    assert split_of("09_10", valid_percent=100) == "valid" and split_of("02_01", valid_percent=0) == "train"


def write_bad_clips(src_dir, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    text = (src_dir / "02_01.amc").read_text()
    lines = text.splitlines()
    (bad / "good_02_01.amc").write_text(text)
    (bad / "corrupt.amc").write_text("this is not\nan AMC file at all\n")
    cut = next(i for i, line in enumerate(lines) if line.strip() == "40") + 5
    (bad / "truncated.amc").write_text("\n".join(lines[:cut]) + "\n")  # stops inside frame 40
    nan_lines = list(lines)
    idx = next(i for i, line in enumerate(lines) if line.startswith("lfemur"))
    nan_lines[idx] = "lfemur nan 0 0"
    (bad / "nonfinite.amc").write_text("\n".join(nan_lines) + "\n")
    short_end = next(i for i, line in enumerate(lines) if line.strip() == "20")
    (bad / "short.amc").write_text("\n".join(lines[:short_end]) + "\n")
    return bad


def test_bad_clips_are_skipped_with_reasons(amc_dir, tmp_path, capsys):
    bad = write_bad_clips(amc_dir, tmp_path)
    out = tmp_path / "store"
    report = import_clips([bad], out, progress=False)
    reasons = {name.split("/")[-1]: reason for name, reason in report.skipped}
    assert report.imported == ["good_02_01"]
    assert set(reasons) == {"corrupt.amc", "truncated.amc", "nonfinite.amc", "short.amc"}
    assert "non-finite" in reasons["nonfinite.amc"]
    assert "too short" in reasons["short.amc"] and str(MIN_FRAMES) in reasons["short.amc"]
    assert "truncated" in reasons["truncated.amc"] or "corrupt" in reasons["truncated.amc"]
    printed = capsys.readouterr().out
    assert "skipped" in printed and "corrupt.amc" in printed
    assert sorted(p.name for p in (out / "clips").iterdir()) == ["good_02_01.npz"]  # nothing half-written
    assert not list(out.rglob("*.tmp"))
    assert ClipStore(out).ids() == ["good_02_01"]


def test_interrupted_write_keeps_the_store_whole(amc_dir, tmp_path, monkeypatch):
    out = tmp_path / "store"
    import_clips([amc_dir / "02_01.amc"], out, progress=False)
    before = (out / "index.json").read_text()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated crash while writing")

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(KeyboardInterrupt):
        import_clips([amc_dir / "02_02.amc"], out, progress=False)
    assert (out / "index.json").read_text() == before
    assert sorted(p.name for p in (out / "clips").iterdir()) == ["02_01.npz"]
    assert not list(out.rglob("*.tmp"))


def test_store_errors_name_the_problem(tmp_path, small_store):
    with pytest.raises(StoreError, match="lsp data import"):
        ClipStore(tmp_path)
    with pytest.raises(MissingLatentsError, match="lsp encode"):
        small_store.latents("02_01")
    with pytest.raises(KeyError, match="nope"):
        small_store.qpos("nope")


def test_data_stats_over_the_shared_mocap(amc_dir, tmp_path, capsys):
    store = tmp_path / "all"
    assert lsp(["data", "import", str(amc_dir), "--out", str(store), "--no-progress"]) == 0
    assert lsp(["data", "stats", "--data", str(store), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    print("lsp data stats:", stats)
    assert stats["clips"] >= 40 and stats["minutes"] >= 5
    assert stats["train_clips"] + stats["valid_clips"] == stats["clips"]
    assert set(stats["by_tag"]) == {"walk", "run", "jump", "turn"}
    png = tmp_path / "show.png"
    assert lsp(["data", "show", "16_19", "--data", str(store), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    shutil.rmtree(store)


def test_discover_classifies_every_shared_format(mocap_dir):
    from lsp_core.mocap.importer import discover

    clips, problems = discover([mocap_dir])
    kinds = {}
    for clip in clips:
        kinds[clip.kind] = kinds.get(clip.kind, 0) + 1
    assert not problems
    assert kinds == {"amc": 201, "expmap": 76, "deepmimic": 9}
    deepmimic = next(c for c in clips if c.kind == "deepmimic")
    assert deepmimic.entry()["provenance"] == "deepmimic"
    dup = next(c for c in clips if c.kind == "expmap" and "train/walking/walking_1" in str(c.path))
    assert dup.entry()["duplicate_of"] == "02_01"
