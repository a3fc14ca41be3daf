"""Orchestration: the supervisor of ``lsp up``, what the high-level launch starts, measured low-level runs."""
