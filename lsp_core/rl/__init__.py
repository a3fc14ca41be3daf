"""Reinforcement learning (DESIGN.md "lsp_core/rl"): V-MPO for the low-level policy.

An algorithm plugs into the learner service as an object with ``step(batch) -> metrics``,
``state_dict()``, ``load_state_dict()``, ``version`` and ``policy_weights() -> (arch, params)``.
"""
from lsp_core.rl.vmpo import Unroll, VMPOConfig, VMPOLearner

__all__ = ["Unroll", "VMPOConfig", "VMPOLearner"]
