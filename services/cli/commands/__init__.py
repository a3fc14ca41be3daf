"""Command modules of the ``lsp`` CLI (see services/cli/main.py)."""
