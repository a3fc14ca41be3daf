"""High-level SAC as a learner plug-in (``lsp learner --algo sac``; paper Section 3, App. C.4).

Actors (:mod:`services.actors.highlevel`) run a transfer task with the frozen low level and publish
``transitions`` messages on ``traj/<actor>``; :class:`ReplayFeeder` puts them into a uniform replay
and hands the learner one minibatch per gradient step on the App. C.4 schedule: no updates during
the first ``warmup_samples`` samples (actors act with uniform random latents while they hold
version 0), then ``grad_steps`` gradient steps per ``samples_per_update`` samples received.
SAC is off-policy, so there is no staleness bound; the version lag of ingested data is recorded.

Methods (:class:`SACPluginConfig`, ``lsp learner --algo sac --method ...``): ``options`` / ``repeat``
store the step-conditioned fields (``step_index``, ``discount``) and train the step-conditioned critic
of length ``SACConfig.option_length`` (Sec. 3.3); ``regularize`` stores each transition's ``context``
and adds delta * -log pi(z0|s), z0 from the prior (Sec. 3.2; the local prior of ``prior_checkpoint`` or
the prior service), delta annealed over the sample count; ``none`` / ``explore`` train plain SAC
(Explore lives in the actors). Messages that do not carry what the method needs are dropped and counted.

:class:`SACAlgorithm` is what the learner service holds: its ``state_dict`` has the sample count
(``replay.num_added``) and the gradient steps given, and with ``checkpoint_replay`` the replay
contents, so a restarted learner continues warm-up and its schedules (and, through the weights'
``arch["samples"]``, the actors' eps) where they were. A full paper replay (5M transitions of a
~40-float task observation: about 5M x 116 x 4 B = 2.3 GB, twice that while saving) is why
``checkpoint_replay`` defaults to on for the tiny preset only.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from lsp_core.highlevel import integrations as integ
from services.prior.sources import PriorSourceConfig

log = logging.getLogger("lsp.learner")

SAC_PRESETS = ("paper", "tiny")
METHODS = ("none", "explore", "options", "repeat", "regularize")
DEFAULT_OPTION_LENGTH = {"options": 2, "repeat": 2}   # Sec. 3.3 default k = 2; App. action repeat x2


def sac_config(preset: str, overrides: dict):
    """SACConfig of ``preset`` (paper: App. C.4 values; tiny: the transfer harness's CPU preset) with overrides."""
    from lsp_core.highlevel.harness import preset as harness_preset
    from lsp_core.highlevel.sac import SACConfig

    if preset not in SAC_PRESETS:
        raise ValueError(f"unknown SAC preset {preset!r}; choose from {list(SAC_PRESETS)}")
    base = SACConfig() if preset == "paper" else harness_preset("tiny").sac
    names = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown SAC config fields {unknown}; known: {sorted(names)}")
    return dataclasses.replace(base, **overrides)


@dataclass(frozen=True)
class SACPluginConfig:
    """The learner side of the prior integrations (Section 3) and what its checkpoints hold."""

    method: str = "none"
    checkpoint_replay: bool | None = None    # None: on for the tiny preset, off for paper (2.3 GB replay)
    prior_checkpoint: str | None = None      # regularize: a run dir with prior.pt (local prior) ...
    prior: PriorSourceConfig = field(default_factory=PriorSourceConfig)   # ... else the prior service
    regularize: integ.RegularizeConfig = field(default_factory=integ.RegularizeConfig)
    # App. C.4 schedule across processes: actors pause once the samples received run this far ahead of
    # what the learner's gradient steps have used (None: 4 x samples_per_update; 0: no limit)
    samples_ahead: int | None = None

    def __post_init__(self) -> None:
        if self.samples_ahead is not None and self.samples_ahead < 0:
            raise ValueError(f"SACPluginConfig.samples_ahead must be >= 0 (0: no limit), got {self.samples_ahead}")
        if self.method not in METHODS:
            raise ValueError(f"SACPluginConfig.method {self.method!r} is not one of {METHODS}")
        if self.method == "regularize" and self.regularize.context < 1:
            raise ValueError("SACPluginConfig.regularize.context must be >= 1 on the bus (actors send the last c latents)")


PLUGIN_KEYS = ("method", "checkpoint_replay", "prior_checkpoint", "prior_connect", "prior_run", "prior_timeout_s",
               "delta_start", "delta_anneal_samples", "context", "samples_ahead")


def plugin_config(preset: str, options: dict) -> SACPluginConfig:
    """SACPluginConfig from flat ``--set``/flag keys (:data:`PLUGIN_KEYS`); regularize defaults from the preset."""
    from lsp_core.highlevel.harness import preset as harness_preset

    reg = {k: options[k] for k in ("delta_start", "delta_anneal_samples", "context") if k in options}
    connect = options.get("prior_connect") or ()
    prior = {"connect": (connect,) if isinstance(connect, str) else tuple(connect), "run": options.get("prior_run", "default")}
    if "prior_timeout_s" in options:
        prior["timeout_s"] = float(options["prior_timeout_s"])
    return SACPluginConfig(method=options.get("method", "none"), checkpoint_replay=options.get("checkpoint_replay"),
                           prior_checkpoint=options.get("prior_checkpoint"), prior=PriorSourceConfig(**prior),
                           regularize=dataclasses.replace(harness_preset(preset).regularize, **reg),
                           samples_ahead=options.get("samples_ahead"))


class ReplayFeeder:
    """Transitions messages -> replay buffer -> one SAC minibatch per allowed gradient step (App. C.4).

    With ``cfg.option_length`` k > 1 the replay holds ``step_index`` and ``discount`` (Sec. 3.3); with
    ``context`` c > 0 it holds the last c latents before each observation, and ``regularize`` (an
    :class:`~lsp_core.highlevel.integrations.Regularize`) adds the prior term to each batch (Sec. 3.2).
    """

    message_kind = "transitions"

    def __init__(self, cfg, obs_dim: int, act_dim: int, seed: int = 0, context: int = 0, regularize=None) -> None:
        from lsp_core.highlevel.replay import ReplayBuffer

        self.cfg, self.obs_dim, self.act_dim, self.context = cfg, obs_dim, act_dim, context
        fields = {"obs": (obs_dim,), "action": (act_dim,), "reward": (), "next_obs": (obs_dim,), "done": ()}
        if cfg.option_length > 1:
            fields.update(step_index=(), discount=())
        if context > 0:
            fields["context"] = (context, act_dim)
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
        rows = dict(obs=msg["obs"], action=msg["actions"], reward=msg["rewards"], next_obs=msg["next_obs"],
                    done=msg["terminated"].astype(np.float32))
        if self.cfg.option_length > 1:
            rows.update(step_index=msg["step_index"].astype(np.float32), discount=msg["discount"])
        if self.context:
            rows["context"] = msg["context"][:, msg["context"].shape[1] - self.context:]
        self.replay.add(**rows)
        self.counts[f"from_actor_{msg['actor_id']}"] += len(msg["obs"])
        self.counts["samples"], self.counts["replay_size"] = self.replay.num_added, len(self.replay)
        self.lags.append(self.latest_version - msg["policy_version"])

    def allowed_steps(self) -> int:
        """Gradient steps the samples so far allow: grad_steps per samples_per_update after warm-up."""
        after = self.replay.num_added - self.cfg.warmup_samples
        return 0 if after < 0 else (after // self.cfg.samples_per_update) * self.cfg.grad_steps

    def samples_used(self) -> int:
        """Samples the gradient steps taken so far account for: warm-up plus samples_per_update per block
        of grad_steps (a started block counts whole)."""
        blocks = -(-self.given // self.cfg.grad_steps)
        return self.cfg.warmup_samples + blocks * self.cfg.samples_per_update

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


class SACAlgorithm:
    """The learner service's algorithm (services.learner.service.Algorithm): SAC plus its feeder's schedule state.

    ``state_dict`` = the SACLearner's plus ``feeder`` (sample count, gradient steps given, optionally
    the replay) and ``method``; ``policy_weights`` adds ``samples``, ``gamma`` and ``option_length`` to
    the arch so actors anneal eps on the global count and build step-conditioned transitions.
    """

    def __init__(self, learner, feeder: ReplayFeeder, plugin: SACPluginConfig, checkpoint_replay: bool) -> None:
        self.learner, self.feeder, self.plugin, self.checkpoint_replay = learner, feeder, plugin, checkpoint_replay

    @property
    def version(self) -> int:
        return self.learner.version

    def step(self, batch) -> dict:
        metrics = self.learner.step(batch)
        if self.feeder.regularize is not None:
            metrics["regularize/delta"] = self.feeder.regularize.delta(self.feeder.samples)
        return metrics

    def policy_weights(self) -> tuple[dict, dict]:
        arch, params = self.learner.policy_weights()
        arch.update(samples=int(self.feeder.samples), gamma=float(self.learner.cfg.gamma),
                    option_length=int(self.learner.cfg.option_length))
        ahead = self.plugin.samples_ahead
        ahead = 4 * self.learner.cfg.samples_per_update if ahead is None else ahead
        if ahead > 0:      # actors stop at this global sample count until newer weights raise it (App. C.4 ratio)
            arch["samples_budget"] = int(self.feeder.samples_used() + ahead)
        return arch, params

    def state_dict(self) -> dict:
        return {**self.learner.state_dict(), "method": self.plugin.method,
                "feeder": self.feeder.state_dict(self.checkpoint_replay)}

    def load_state_dict(self, state: dict) -> None:
        saved_k = state.get("config", {}).get("option_length", 1)
        if saved_k != self.learner.cfg.option_length:
            raise ValueError(f"SAC checkpoint has option_length {saved_k}, this learner {self.learner.cfg.option_length} "
                             f"(method {state.get('method', '?')!r} vs {self.plugin.method!r}); use another --run-dir")
        self.learner.load_state_dict(state)
        if "feeder" in state:
            self.feeder.load_state_dict(state["feeder"])


def make_prior_source(plugin: SACPluginConfig, act_dim: int):
    """Regularize's prior: the local prior of ``plugin.prior_checkpoint``, else the prior service."""
    from services.prior.sources import ResilientPrior

    if plugin.prior_checkpoint:
        from lsp_core.models.prior import load_prior

        return integ.LocalPrior(load_prior(plugin.prior_checkpoint, expect_latent_dim=act_dim).requires_grad_(False))
    if not plugin.prior.connect:
        raise ValueError("method 'regularize' needs --prior-checkpoint RUN_DIR or --prior-connect ENDPOINT")
    return ResilientPrior(plugin.prior)


def make_sac(spec, preset: str, overrides: dict, max_version_lag: int, seed: int = 0, device: str = "cpu"):
    """(SACAlgorithm, ReplayFeeder) for ``spec``: obs_policy_dim is the task observation, act_dim the latent size.

    ``overrides`` holds SACConfig fields and the plug-in's :data:`PLUGIN_KEYS` (method, prior, ...)."""
    from lsp_core.highlevel.sac import SACLearner

    sac_overrides = {k: v for k, v in overrides.items() if k not in PLUGIN_KEYS}
    plugin = plugin_config(preset, {k: v for k, v in overrides.items() if k in PLUGIN_KEYS})
    if plugin.method in DEFAULT_OPTION_LENGTH:
        sac_overrides.setdefault("option_length", DEFAULT_OPTION_LENGTH[plugin.method])
    cfg = sac_config(preset, sac_overrides)
    if (plugin.method in DEFAULT_OPTION_LENGTH) != (cfg.option_length > 1):
        raise ValueError(f"method {plugin.method!r} does not go with option_length {cfg.option_length} "
                         "(options/repeat need k > 1, the other methods k = 1)")
    regularize = None
    if plugin.method == "regularize":
        regularize = integ.Regularize(plugin.regularize, make_prior_source(plugin, spec.act_dim))
    context = plugin.regularize.context if plugin.method == "regularize" else 0
    feeder = ReplayFeeder(cfg, spec.obs_policy_dim, spec.act_dim, seed, context=context, regularize=regularize)
    keep_replay = plugin.checkpoint_replay if plugin.checkpoint_replay is not None else preset == "tiny"
    learner = SACLearner(cfg, spec.obs_policy_dim, spec.act_dim, seed, device)
    return SACAlgorithm(learner, feeder, plugin, keep_replay), feeder
