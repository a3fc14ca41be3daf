"""High-level SAC as a learner plug-in (``lsp learner --algo sac``; paper Section 3, App. C.4).

Actors (:mod:`services.actors.highlevel`) run a transfer task with the frozen low level and publish
``transitions`` messages on ``traj/<actor>``; :class:`~lsp_core.highlevel.feeder.ReplayFeeder` puts them into a uniform replay
and hands the learner one minibatch per gradient step on the App. C.4 schedule: no updates during
the first ``warmup_samples`` samples (actors act with uniform random latents while they hold
version 0), then ``grad_steps`` gradient steps per ``samples_per_update`` samples received.
SAC is off-policy, so there is no staleness bound; the version lag of ingested data is recorded.

Methods (:class:`SACPluginConfig`, ``lsp learner --algo sac --method ...``): ``options`` / ``repeat``
store the step-conditioned fields (``step_index``, ``discount``) and train the step-conditioned critic
of length ``SACConfig.option_length`` (Sec. 3.3); ``regularize`` stores each transition's ``context``
(the last c = ``prior_context`` latents, real ones counted by ``context_len``)
and adds delta * -log pi(z0|s), z0 from the prior (Sec. 3.2; the local prior of ``prior_checkpoint`` or
the prior service), delta annealed over the sample count; ``none`` / ``explore`` train plain SAC
(Explore lives in the actors). Messages that do not carry what the method needs are dropped and counted.

:class:`SACAlgorithm` is what the learner service holds: its ``state_dict`` has the sample count
(``replay.num_added``) and the gradient steps given, and with ``checkpoint_replay`` the replay
contents, so a restarted learner continues warm-up and its schedules (and, through the weights'
``schedule`` field, the actors' eps) where they were. ``schedule()`` is what actors follow: the sample
count, gamma, option length k, the prior context c (one value for both sides, Sec. 3) and the sample budget.
A full paper replay (5M transitions of the
294-float kinematic GoToTargets observation: about 5M x 624 x 4 B = 12.5 GB, twice that while saving) is why
``checkpoint_replay`` defaults to on for the tiny preset only.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.feeder import ReplayFeeder
from lsp_core.highlevel.methods import DISTRIBUTED_METHODS, method as method_row
from lsp_core.highlevel.presets import SAC_PRESETS, sac_preset
from services.prior.sources import PriorSourceConfig

log = logging.getLogger("lsp.learner")

__all__ = ["SAC_PRESETS", "ReplayFeeder", "SACAlgorithm", "SACPluginConfig", "make_sac"]


def sac_config(preset: str, overrides: dict):
    """SACConfig of ``preset`` (paper: App. C.4 values; tiny: the transfer harness's CPU preset) with overrides."""
    from lsp_core.highlevel.sac import SACConfig

    base = sac_preset(preset)
    names = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown SAC config fields {unknown}; known: {sorted(names)}")
    from lsp_core.config_types import check_field_types

    check_field_types(SACConfig, overrides, "--set ")
    return dataclasses.replace(base, **overrides)


@dataclass(frozen=True)
class SACPluginConfig:
    """The learner side of the prior integrations (Section 3) and what its checkpoints hold."""

    method: str = "none"
    checkpoint_replay: bool | None = None    # None: on for the tiny preset, off for paper (12.5 GB replay)
    prior_checkpoint: str | None = None      # regularize: a run dir with prior.pt (local prior) ...
    prior: PriorSourceConfig = field(default_factory=PriorSourceConfig)   # ... else the prior service
    regularize: integ.RegularizeConfig = field(default_factory=integ.RegularizeConfig)
    prior_context: int = 1                   # c (Sec. 4: {1, 4, 8}); broadcast to actors in the schedule
    # App. C.4 schedule across processes: actors pause once the samples received run this far ahead of
    # what the learner's gradient steps have used (None: 4 x samples_per_update; 0: no limit)
    samples_ahead: int | None = None

    def __post_init__(self) -> None:
        if self.samples_ahead is not None and self.samples_ahead < 0:
            raise ValueError(f"SACPluginConfig.samples_ahead must be >= 0 (0: no limit), got {self.samples_ahead}")
        if self.method not in DISTRIBUTED_METHODS:
            raise ValueError(f"SACPluginConfig.method {self.method!r} is not one of {DISTRIBUTED_METHODS}")
        if self.method == "regularize" and self.prior_context < 1:
            raise ValueError("SACPluginConfig.prior_context must be >= 1 for regularize on the bus "
                             "(actors send the last c latents)")
        if self.prior_context < 0:
            raise ValueError(f"SACPluginConfig.prior_context must be >= 0, got {self.prior_context}")


PLUGIN_KEYS = ("method", "checkpoint_replay", "prior_checkpoint", "prior_connect", "prior_run", "prior_timeout_s",
               "prior_zenoh_config", "delta_start", "delta_anneal_samples", "context", "prior_context", "samples_ahead")


def plugin_config(preset: str, options: dict) -> SACPluginConfig:
    """SACPluginConfig from flat ``--set``/flag keys (:data:`PLUGIN_KEYS`); regularize and the prior context
    default to the preset's (``context`` is an older name of ``prior_context``)."""
    from lsp_core.highlevel.harness import preset as harness_preset

    reg = {k: options[k] for k in ("delta_start", "delta_anneal_samples") if k in options}
    context = int(options.get("prior_context", options.get("context", harness_preset(preset).prior_context)))
    connect = options.get("prior_connect") or ()
    prior = {"connect": (connect,) if isinstance(connect, str) else tuple(connect), "run": options.get("prior_run", "default")}
    if options.get("prior_zenoh_config"):        # the prior session takes the service's identity (TLS, login)
        prior["zenoh_config"] = str(options["prior_zenoh_config"])
    if "prior_timeout_s" in options:
        prior["timeout_s"] = float(options["prior_timeout_s"])
    return SACPluginConfig(method=options.get("method", "none"), checkpoint_replay=options.get("checkpoint_replay"),
                           prior_checkpoint=options.get("prior_checkpoint"), prior=PriorSourceConfig(**prior),
                           regularize=dataclasses.replace(harness_preset(preset).regularize, **reg),
                           prior_context=context, samples_ahead=options.get("samples_ahead"))


class SACAlgorithm:
    """The learner service's algorithm (services.learner.service.Algorithm): SAC plus its feeder's schedule state.

    ``state_dict`` = the SACLearner's plus ``feeder`` (sample count, gradient steps given, optionally
    the replay) and ``method``; ``schedule()`` (the weights message's ``schedule`` field) holds ``samples``,
    ``gamma``, ``option_length``, ``prior_context`` and ``samples_budget`` so actors anneal eps on the
    global count, build step-conditioned transitions with the learner's k and condition the prior on c.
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
        return self.learner.policy_weights()

    def schedule(self) -> dict:
        out = {"samples": int(self.feeder.samples), "gamma": float(self.learner.cfg.gamma),
               "option_length": int(self.learner.cfg.option_length), "prior_context": int(self.plugin.prior_context)}
        ahead = self.plugin.samples_ahead
        ahead = 4 * self.learner.cfg.samples_per_update if ahead is None else ahead
        if ahead > 0:      # actors stop at this global sample count until newer weights raise it (App. C.4 ratio)
            out["samples_budget"] = int(self.feeder.samples_used() + ahead)
        return out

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
        raise ValueError("method 'regularize' needs --prior-run-dir DIR or --prior-connect ENDPOINT")
    return ResilientPrior(plugin.prior)


def make_sac(spec, preset: str, overrides: dict, max_version_lag: int, seed: int = 0, device: str = "cpu"):
    """(SACAlgorithm, ReplayFeeder) for ``spec``: obs_policy_dim is the task observation, act_dim the latent size.

    ``overrides`` holds SACConfig fields and the plug-in's :data:`PLUGIN_KEYS` (method, prior, ...)."""
    from lsp_core.highlevel.sac import SACLearner

    sac_overrides = {k: v for k, v in overrides.items() if k not in PLUGIN_KEYS}
    plugin = plugin_config(preset, {k: v for k, v in overrides.items() if k in PLUGIN_KEYS})
    row = method_row(plugin.method, distributed=True)
    if row.option_length > 1:
        sac_overrides.setdefault("option_length", row.option_length)
    cfg = sac_config(preset, sac_overrides)
    if (row.option_length > 1) != (cfg.option_length > 1):
        raise ValueError(f"method {plugin.method!r} does not go with option_length {cfg.option_length} "
                         "(options/repeat need k > 1, the other methods k = 1)")
    regularize = None
    if row.learner_prior:
        regularize = integ.Regularize(plugin.regularize, make_prior_source(plugin, spec.act_dim))
    context = plugin.prior_context if row.learner_prior else 0
    feeder = ReplayFeeder(cfg, spec.obs_policy_dim, spec.act_dim, seed, context=context, regularize=regularize)
    keep_replay = plugin.checkpoint_replay if plugin.checkpoint_replay is not None else preset == "tiny"
    learner = SACLearner(cfg, spec.obs_policy_dim, spec.act_dim, seed, device)
    return SACAlgorithm(learner, feeder, plugin, keep_replay), feeder
