"""The linter is part of the suite (ruff, line 127, mccabe <= 15; pyproject.toml)."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_ruff_is_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (pip install -e '.[test]')")
    result = subprocess.run([ruff, "check", "lsp_core", "services", "tests"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_lsp_core_never_imports_services_or_zenoh():
    """lsp_core is the library: no bus, no processes (docs/DESIGN.md "lsp_core")."""
    import re
    pattern = re.compile(r"^\s*(import|from)\s+(services|zenoh)\b", re.M)
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "lsp_core").rglob("*.py") if pattern.search(p.read_text())]
    assert offenders == []
