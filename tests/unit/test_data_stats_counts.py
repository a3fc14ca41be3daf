"""`lsp data stats` starts with the count `lsp data import` reported (every clip in the store), then says how
many of them the default training set (CMU, no duplicates) holds and why the rest are left out."""
from __future__ import annotations

import re

from services.cli import main


def test_data_stats_counts_agree_with_the_import(mocap_dir, tmp_path, capsys):
    amc = sorted((mocap_dir / "cmu_amc").glob("*.amc"))[:3]
    deepmimic = sorted((mocap_dir / "deepmimic").glob("*.txt"))[:1]      # non-CMU: outside the default training set
    assert len(amc) == 3 and len(deepmimic) == 1
    store = tmp_path / "store"
    assert main(["data", "import", *map(str, amc + deepmimic), "--out", str(store), "--no-progress"]) == 0
    imported = int(re.search(r"imported (\d+) clips", capsys.readouterr().out).group(1))
    assert imported == 4
    assert main(["data", "stats", "--data", str(store)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.search(rf": {imported} clips \(as imported\); default training set 3 clips", line), line
    assert "left out of it: 1 non-CMU, 0 duplicates" in line
