"""The high-level methods, one table (paper Section 3, App. C.4, App. "SAC and Action Repeat").

Every path that takes a ``--method`` reads :data:`METHODS`: the in-process harness
(:mod:`~lsp_core.highlevel.harness`), the distributed actor and learner (``services/actors/highlevel.py``,
``services/learner/sac.py``) and the launcher (``services/launch/highlevel.py``). A row says what the
method is built from, so no caller keeps its own list:

- ``integration``: which Sec. 3 mechanism runs (``explore`` Sec. 3.1, ``regularize`` Sec. 3.2, ``options``
  Sec. 3.3, ``repeat`` the action-repeat baseline, ``none`` plain SAC);
- ``actor_prior`` / ``learner_prior``: whether the acting side (Explore, Options) or the learning side
  (Regularize) queries the prior;
- ``prior_kind``: which prior answers (the Transformer of App. C.2, the LSTM or the dataset baseline);
- ``option_length``: the default k of the step-conditioned critic (1: one-step SAC; Sec. 3.3 default 2;
  action repeat x2);
- ``distributed``: whether ``lsp up --algo sac`` runs it (the prior-kind ablations and raw-action SAC are
  in-process only);
- ``raw_actions``: SAC on the 56 actuator commands without pi_lo (physics tasks only);
- ``explore_variant``: how Explore reads Sec. 3.1 (:func:`~lsp_core.highlevel.integrations.explore_variant`):
  ``paper``, the paper's text (the default), or ``released``, the authors' released code (prior segments
  through the warm-up and at every episode start, length Poisson(lambda) + 1 capped at 64).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """One row of the method table (see the module docstring for the columns)."""

    name: str
    integration: str
    actor_prior: bool = False
    learner_prior: bool = False
    prior_kind: str | None = None
    option_length: int = 1
    distributed: bool = True
    raw_actions: bool = False
    explore_variant: str = "paper"
    help: str = ""

    @property
    def needs_prior(self) -> bool:
        return self.actor_prior or self.learner_prior

    @property
    def continuation(self) -> str:
        """How an option continues its first latent: the prior (Sec. 3.3) or repetition (baseline)."""
        return "prior" if self.integration == "options" else "repeat"


_ROWS = (
    Method("none", "none", help="plain SAC in the latent space"),
    Method("explore", "explore", actor_prior=True, prior_kind="prior", help="Sec. 3.1: follow prior samples"),
    Method("explore-released", "explore", actor_prior=True, prior_kind="prior", explore_variant="released",
           help="Sec. 3.1 as the released code: prior segments in warm-up and at each episode start, Pois+1 <= 64"),
    Method("regularize", "regularize", learner_prior=True, prior_kind="prior",
           help="Sec. 3.2: delta * -log pi(z0|s), z0 from the prior"),
    Method("options", "options", actor_prior=True, prior_kind="prior", option_length=2,
           help="Sec. 3.3: the prior continues the policy's first latent for k-1 steps"),
    Method("repeat", "repeat", option_length=2, help="action-repeat baseline: every latent k times"),
    Method("explore-lstm", "explore", actor_prior=True, prior_kind="lstm", distributed=False,
           help="Explore with the LSTM prior"),
    Method("explore-dataset", "explore", actor_prior=True, prior_kind="dataset", distributed=False,
           help="Explore with demonstration snippets"),
    Method("raw", "none", distributed=False, raw_actions=True, help="SAC on raw actions, no pi_lo (physics tasks)"),
)
METHODS: dict[str, Method] = {row.name: row for row in _ROWS}
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)
DISTRIBUTED_METHODS: tuple[str, ...] = tuple(name for name, row in METHODS.items() if row.distributed)
NO_PRIOR_METHODS: tuple[str, ...] = tuple(name for name, row in METHODS.items() if not row.needs_prior)


def method(name: str, distributed: bool = False) -> Method:
    """The row of ``name``; ValueError naming the choices (only distributed ones with ``distributed``)."""
    choices = DISTRIBUTED_METHODS if distributed else METHOD_NAMES
    if name not in choices:
        where = "distributed " if distributed else ""
        raise ValueError(f"unknown {where}high-level method {name!r}; choose from {list(choices)}")
    return METHODS[name]
