"""The README's "Paper -> code" and "Processes -> files" tables point at code that exists: every
``path.py:name`` (or ``path.py:Class.method``) names a top-level function or class (or a method of it) in that
file, a bare ``name`` after it in the same cell names one in the same file, and every path exists."""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _section(text: str, title: str) -> str:
    start = text.index(f"## {title}")
    nxt = text.find("\n## ", start + 1)
    return text[start:nxt if nxt >= 0 else None]


def _names(path: Path) -> set[str]:
    """Top-level functions and classes of ``path`` and ``Class.method`` for their methods."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out.add(node.name)
        if isinstance(node, ast.ClassDef):
            out.update(f"{node.name}.{item.name}" for item in node.body if isinstance(item, ast.FunctionDef))
    return out


def _cells(section: str):
    for line in section.splitlines():
        if line.startswith("|") and not line.startswith("|---"):
            yield from (cell.strip() for cell in line.strip("|").split("|"))


def test_paper_to_code_targets_exist():
    checked, missing = 0, []
    for cell in _cells(_section((ROOT / "README.md").read_text(), "Paper -> code")):
        module = None
        for span in re.findall(r"`([^`]+)`", cell):
            m = re.fullmatch(r"([\w/]+\.py):([\w.]+)", span)
            if m:
                module, name = ROOT / m.group(1), m.group(2)
            elif module is not None and re.fullmatch(r"[\w.]+", span):
                name = span
            else:
                continue
            checked += 1
            if not module.exists() or name not in _names(module):
                missing.append(f"{module.relative_to(ROOT)}:{name}")
    assert checked >= 30, checked
    assert not missing, missing


def test_process_files_exist():
    paths = [span for cell in _cells(_section((ROOT / "README.md").read_text(), "Processes -> files"))
             for span in re.findall(r"`([\w/.]+/[\w.]*)`", cell)]
    assert len(paths) >= 12, paths
    assert [p for p in paths if not (ROOT / p).exists()] == []
