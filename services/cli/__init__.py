"""The ``lsp`` command line: :mod:`services.cli.main` builds the parser from the modules in
:mod:`services.cli.commands` (one per topic, each registering its commands)."""
from services.cli.main import build, main

__all__ = ["build", "main"]
