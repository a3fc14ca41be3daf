"""The README as a newcomer reads it: one spelling of the commands (`.venv/bin/lsp`, as the set-up block
installs it), one default clip store that the demo, the README and the commands' examples agree on, and where
TensorBoard finds every run's metrics."""
from __future__ import annotations

import inspect
import re
from pathlib import Path

from lsp_core.runio import MetricsWriter

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
BARE = re.compile(r"(?<![\w/.\-\[])lsp (?=[a-z\-])")        # `lsp up` typed without the venv's path


def _code() -> list[str]:
    """Every inline code span and code-block line of the README."""
    spans = [line for block in re.findall(r"```\w*\n(.*?)```", README, re.S) for line in block.splitlines()]
    prose = re.sub(r"```\w*\n.*?```", "", README, flags=re.S)
    return spans + re.findall(r"`([^`]+)`", prose)


def test_readme_spells_every_command_one_way():
    bare = [code for code in _code() if BARE.search(code)]
    assert not bare, bare
    assert sum(".venv/bin/lsp " in code for code in _code()) >= 40


def test_readme_demo_and_command_examples_agree_on_the_default_store(tmp_path):
    from services.cli.commands.data import demo_data

    assert "cache_dir" not in inspect.getsource(demo_data)      # the demo takes open_store's default, as commands do
    assert "runs/store" not in README
    assert "`runs/data/<name>/`" in README and "clip store is `runs/data/mocap`" in README.replace("\n", " ")
    examples = [line for path in sorted((ROOT / "services" / "cli" / "commands").glob("*.py"))
                for line in path.read_text().splitlines() if "example=" in line and "--data " in line]
    stores = ("--data runs/data/", "--data ../shared/data/mocap ")     # a store, or the raw folder that makes it
    assert len(examples) >= 10 and all(any(s in line for s in stores) for line in examples), examples


def test_readme_names_the_tensorboard_folder_the_writer_uses(tmp_path):
    writer = MetricsWriter(tmp_path / "metrics.jsonl")
    writer.write({"loss/x": 1.0, "step": 1})
    writer.close()
    assert any((tmp_path / "tensorboard").iterdir())
    assert "`<run>/tensorboard/`" in README and "tensorboard --logdir runs/" in README
