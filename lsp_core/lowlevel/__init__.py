"""The low level (paper Sec. 2.3, App. C.3): the policy pi_lo(a | s, z_{t+k}) that re-enacts latents on the
physical humanoid, trained with V-MPO. An algorithm plugs into the learner service as an object with
``step(batch) -> metrics``, ``state_dict()``, ``load_state_dict()``, ``version`` and ``policy_weights()``."""
from lsp_core.lowlevel.vmpo import Unroll, VMPOConfig, VMPOLearner

__all__ = ["Unroll", "VMPOConfig", "VMPOLearner"]
