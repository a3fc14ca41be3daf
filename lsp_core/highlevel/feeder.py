"""The distributed high-level learner's feeder: transitions messages -> replay -> minibatches (App. C.4).

Bus-free learning logic: ``services/learner/sac.py`` holds one as the learner service's feeder
(``add(msg)``, ``next_batch(version)``); the schedule is :func:`~lsp_core.highlevel.sac.grad_steps_due`, the
same function the in-process :class:`~lsp_core.highlevel.harness.HighLevelTrainer` steps by. Messages use
the field names of the ``transitions`` wire kind (:mod:`lsp_core.wire`).
"""
from __future__ import annotations

import collections
import logging

import numpy as np

from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.replay import ReplayBuffer
from lsp_core.highlevel.sac import grad_steps_due, samples_when_due

log = logging.getLogger("lsp.learner")


class ReplayFeeder:
    """Transitions messages -> replay buffer -> one SAC minibatch per allowed gradient step (App. C.4).

    With ``cfg.option_length`` k > 1 the replay holds ``step_index`` and ``discount`` (Sec. 3.3); with
    ``context`` c > 0 it holds the last c latents before each observation and how many of them are real
    (``context_len``; 0 after a reset: the prior sees its start token), and ``regularize`` (an
    :class:`~lsp_core.highlevel.integrations.Regularize`) adds the prior term to each batch (Sec. 3.2).
    """

    message_kind = "transitions"

    def __init__(self, cfg, obs_dim: int, act_dim: int, seed: int = 0, context: int = 0, regularize=None) -> None:
        self.cfg, self.obs_dim, self.act_dim, self.context = cfg, obs_dim, act_dim, context
        fields = {"obs": (obs_dim,), "actions": (act_dim,), "rewards": (), "next_obs": (obs_dim,), "terminated": ()}
        if cfg.option_length > 1:
            fields.update(step_index=(), discount=())
        if context > 0:
            fields.update(context=(context, act_dim), context_len=())
        self.replay = ReplayBuffer(cfg.replay_size, fields)
        self.regularize = regularize
        self.rng = np.random.default_rng(seed)
        self.counts = collections.Counter()
        self.lags: list[int] = []
        self.latest_version = 0
        self.given = 0                   # minibatches handed out (gradient steps), restored on resume

    @property
    def samples(self) -> int:
        """Environment samples ever received (the schedules' clock; restored on resume)."""
        return self.replay.num_added

    def _refusal(self, msg: dict) -> str | None:
        """Why this learner cannot use ``msg`` (a counter name), or None."""
        dims = (msg["obs"].shape[1], msg["actions"].shape[1] if msg["actions"].ndim == 2 else None)
        if dims != (self.obs_dim, self.act_dim):
            return "dropped_shape"
        k = self.cfg.option_length
        if k > 1 and ("step_index" not in msg or "discount" not in msg):
            return "dropped_no_step_fields"          # one-step data cannot train a step-conditioned critic
        if k > 1 and (msg["step_index"] >= k).any():
            return "dropped_step_index"
        if k == 1 and "step_index" in msg and (msg["step_index"] > 0).any():
            return "dropped_option_data"             # option steps need the step-conditioned critic
        if self.context and ("context" not in msg or msg["context"].shape[1] < self.context):
            return "dropped_context"
        return None

    def add(self, msg: dict) -> None:
        reason = self._refusal(msg)
        if reason is not None:
            self.counts[reason] += 1
            log.warning("%s: transitions from actor %s (fields %s) do not fit this learner (obs/act %s, k %d, c %d)",
                        reason, msg["actor_id"], sorted(k for k in msg if isinstance(msg[k], np.ndarray)),
                        (self.obs_dim, self.act_dim), self.cfg.option_length, self.context)
            return
        rows = dict(obs=msg["obs"], actions=msg["actions"], rewards=msg["rewards"], next_obs=msg["next_obs"],
                    terminated=msg["terminated"].astype(np.float32))
        if self.cfg.option_length > 1:
            rows.update(step_index=msg["step_index"].astype(np.float32), discount=msg["discount"])
        if self.context:
            width = msg["context"].shape[1]
            rows["context"] = msg["context"][:, width - self.context:]
            given = msg["context_len"] if "context_len" in msg else np.full(len(msg["obs"]), width)
            rows["context_len"] = np.minimum(given, self.context).astype(np.float32)
        self.replay.add(**rows)
        self.counts[f"from_actor_{msg['actor_id']}"] += len(msg["obs"])
        self.counts["samples"], self.counts["replay_size"] = self.replay.num_added, len(self.replay)
        self.lags.append(self.latest_version - msg["policy_version"])

    def allowed_steps(self) -> int:
        """Gradient steps the samples so far allow (App. C.4 schedule, :func:`grad_steps_due`)."""
        return grad_steps_due(self.replay.num_added, self.cfg)

    def samples_used(self) -> int:
        """The sample count at which the next gradient step falls due (:func:`samples_when_due`)."""
        return samples_when_due(self.given, self.cfg)

    def next_batch(self, version: int):
        self.latest_version = version
        if self.given >= self.allowed_steps() or len(self.replay) < self.cfg.batch_size:
            return None
        self.given += 1
        batch = self.replay.sample(self.cfg.batch_size, self.rng)
        if self.regularize is not None:
            try:
                batch = self.regularize.augment(batch, self.samples)
            except integ.PriorUnavailable as exc:    # no prior: this step is plain SAC, counted
                self.counts["regularize_prior_failures"] += 1
                log.debug("regularize without prior this step: %s", exc)
        return batch

    def state_dict(self, include_replay: bool) -> dict:
        return {"num_added": self.replay.num_added, "given": self.given,
                "replay": self.replay.state_dict() if include_replay else None}

    def load_state_dict(self, state: dict) -> None:
        if state.get("replay") is not None:
            self.replay.load_state_dict(state["replay"])
        self.replay.num_added = max(self.replay.num_added, int(state["num_added"]))
        self.given = int(state["given"])
        self.counts["samples"], self.counts["replay_size"] = self.replay.num_added, len(self.replay)
