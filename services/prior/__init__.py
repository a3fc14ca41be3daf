"""The prior service (``lsp serve prior``) and the prior sources that high-level actors and learners use."""
