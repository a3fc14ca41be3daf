"""Networks (docs/DESIGN.md "lsp_core"): D2RL skip MLPs for policies and critics."""
from lsp_core.models.d2rl import D2RLMLP, GaussianPolicy, MultiHeadValue

__all__ = ["D2RLMLP", "GaussianPolicy", "MultiHeadValue"]
