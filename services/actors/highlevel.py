"""A high-level SAC actor on the bus (``lsp highlevel actor``; paper Section 3, App. C.4).

It runs ``envs`` instances of a transfer task on the frozen kinematic low level (the VAE decodes each
latent; nothing of the low level trains), acts with the newest ``weights/<policy>`` it holds, and
publishes every ``batch_steps`` env steps one ``transitions`` message on ``traj/<actor>``. While it
holds version 0 (the learner has not updated yet: SAC warm-up, App. C.4) it acts with uniform random
latents in [-1, 1]^D. Newer weights are applied between batches; their version goes with the data.
The learner's schedule (the weights message's ``schedule`` field) carries ``samples_budget``, which keeps
the App. C.4 ratio of samples to gradient steps across processes: at that global sample count the actor
waits (``throttled_waits``) for newer weights. It also carries ``prior_context`` c, how many past latents
condition the prior (Sec. 3), so actor and learner use one value; an env just reset has none, and its prior
queries see the start token only.

Methods (``--method``; the in-process twin is :mod:`lsp_core.highlevel.harness`):

- ``none``: plain SAC; ``explore`` (Sec. 3.1): :class:`~lsp_core.highlevel.integrations.Explore` with the
  prior service as its source (``explore-released``: the released code's variant, whose warm-up is while the actor
  holds version 0); eps is annealed over the *global* sample count, the learner's count
  broadcast in the weights (``schedule["samples"]``) plus this actor's steps since those weights.
- ``options`` (Sec. 3.3) / ``repeat`` (action-repeat baseline): an
  :class:`~lsp_core.highlevel.integrations.OptionController` of length k (the learner's
  ``SACConfig.option_length``, broadcast as ``schedule["option_length"]``) continues the first latent with
  the prior at temperature 0 (or repeats it); transitions are step-conditioned: ``step_index`` i, the
  reward discounted to the option's end and ``discount`` gamma^(k-i), gamma from ``schedule["gamma"]``.
- ``regularize`` (Sec. 3.2): plain acting; each transition carries ``context``, the last c executed
  latents before its observation, and ``context_len`` (how many are real), for the learner's regularizer.

A prior service that is down makes Explore follow the policy and Options repeat the first latent;
both are counted (``explore/prior_failures``, ``options/prior_failures``) and the prior is asked
again after a short back-off (:mod:`services.prior.sources`).
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from lsp_core import wire
from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.methods import DISTRIBUTED_METHODS, method as method_row
from lsp_core.lowlevel.rollout import EpisodeStats
from services.actors.rates import RATE_WINDOW_S, WindowedRate

log = logging.getLogger("lsp.highlevel_actor")
SAC_ARCH = "sac_tanh_gaussian_d2rl"
METHODS = DISTRIBUTED_METHODS


@dataclass(frozen=True)
class HighLevelActorConfig:
    actor_id: int = 0
    task: str = "gototargets"           # App. B transfer task, kinematic version
    envs: int = 2                        # App. C.4: 5 actors in total; each may step several instances
    batch_steps: int = 16                # env steps per transitions message
    seed: int = 0
    max_batches: int | None = None
    method: str = "none"                 # one of METHODS (Section 3)
    context: int | None = None           # c, if given: must equal the learner's prior_context (its schedule)
    explore: integ.ExploreConfig = field(default_factory=integ.ExploreConfig)

    def __post_init__(self) -> None:
        for name in ("envs", "batch_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"HighLevelActorConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.context is not None and self.context < 0:
            raise ValueError(f"HighLevelActorConfig.context must be >= 0, got {self.context}")
        if self.method not in METHODS:
            raise ValueError(f"HighLevelActorConfig.method {self.method!r} is not one of {METHODS}")

    @property
    def needs_prior(self) -> bool:
        return method_row(self.method).actor_prior


def policy_from_weights(msg: dict, reuse=None):
    """The TanhGaussianPolicy a SAC weights message describes (``reuse`` when its shape matches)."""
    import torch

    from lsp_core.highlevel.sac import TanhGaussianPolicy

    arch = dict(msg["arch"])
    if arch.get("net") != SAC_ARCH:
        raise ValueError(f"weights arch net {arch.get('net')!r} is not {SAC_ARCH!r} (is the learner running --algo sac?)")
    shape = (arch["obs_dim"], arch["act_dim"], arch["hidden"], arch["layers"])
    policy = reuse if reuse is not None and reuse.shape == shape else TanhGaussianPolicy(*shape)
    policy.shape = shape
    policy.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in msg["params"].items()})
    return policy.eval()


def weights_validator(task, cfg: HighLevelActorConfig) -> Callable[[dict], None]:
    """``validate(msg)`` for :class:`~services.bus.session.ZenohWeightsSource`: a SAC policy for this task's
    observation and latent sizes (:func:`services.actors.weights_check.check_weights`) with a schedule
    (:func:`learner_schedule`) this actor can follow, every value of it in range."""
    from lsp_core.highlevel.sac import TanhGaussianPolicy
    from services.actors.weights_check import WeightsRefused, check_weights

    expect = {"net": SAC_ARCH, "obs_dim": int(task.obs_dim), "act_dim": int(task.latent_dim)}

    def validate(msg: dict) -> None:
        check_weights(msg, expect, lambda a: TanhGaussianPolicy(a["obs_dim"], a["act_dim"], a["hidden"], a["layers"]))
        sched = learner_schedule(msg, cfg)
        counts = (sched.samples, sched.option_length, sched.prior_context,
                  0 if sched.samples_budget is None else sched.samples_budget)
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= wire.MAX_INT for v in counts) or \
                not (isinstance(sched.gamma, (int, float)) and 0 < sched.gamma <= 1) or not 1 <= sched.option_length <= 1024:
            raise WeightsRefused("schedule", f"{sched} has a value out of range")
    return validate


@dataclass(frozen=True)
class LearnerSchedule:
    """What an actor follows from the learner's weights message (its ``schedule`` field; App. C.4, Sec. 3)."""

    samples: int = 0                     # the learner's sample count (eps annealing)
    gamma: float = 0.99
    option_length: int = 1               # k of the step-conditioned critic
    prior_context: int = 1               # c: past latents that condition the prior
    samples_budget: int | None = None    # None: the learner sets no limit


def learner_schedule(msg: dict, cfg: HighLevelActorConfig) -> LearnerSchedule:
    """The schedule of a weights message; an options/repeat actor needs k > 1 and vice versa, and an actor
    given ``--context`` must agree with the learner's c (ValueError naming both)."""
    given = dict(msg.get("schedule") or {})
    names = {f.name for f in dataclasses.fields(LearnerSchedule)}
    sched = LearnerSchedule(**{k: v for k, v in given.items() if k in names})
    if (method_row(cfg.method).option_length > 1) != (sched.option_length > 1):
        raise ValueError(f"actor method {cfg.method!r} does not match the learner's option_length {sched.option_length} "
                         "(run the learner with --method options/repeat for k > 1)")
    if cfg.context is not None and cfg.context != sched.prior_context:
        raise ValueError(f"actor --context {cfg.context} differs from the learner's prior_context {sched.prior_context} "
                         "(one c for both sides: set it on the learner, --set prior_context=C)")
    return sched


class HighLevelStepper:
    """One actor's envs: the harness's :class:`~lsp_core.highlevel.harness.TransferStepper` (options,
    Explore, history; Sec. 3) plus episode statistics and the packing of transitions messages.

    ``collect(policy, gen, samples)`` -> (transitions fields or None, env steps taken); ``policy`` None acts
    with uniform random latents (warm-up). Rows are emitted when an option (k = 1: every step) ends.
    """

    def __init__(self, cfg: HighLevelActorConfig, task, prior_source, option_length: int, gamma: float,
                 prior_context: int = 1) -> None:
        from lsp_core.highlevel.harness import TransferStepper
        from services.prior.sources import RepeatOnFailure

        n, dim = task.n, task.latent_dim
        row = method_row(cfg.method)
        self.cfg, self.task, self.k, self.gamma, self.context = cfg, task, option_length, gamma, prior_context
        self.continuation = RepeatOnFailure(prior_source) if row.continuation == "prior" else None
        opts = integ.OptionsConfig(option_length, row.continuation)
        explore_seed = cfg.seed + integ.EXPLORE_SEED_OFFSET          # a stream apart from the warm-up latents
        explore_cfg = integ.explore_variant(cfg.explore, row.explore_variant)
        self.explore = integ.Explore(explore_cfg, prior_source, n, dim, explore_seed) if row.integration == "explore" else None
        self.stepper = TransferStepper(task, integ.OptionController(opts, n, dim, self.continuation), self.explore,
                                       prior_context, gamma, [cfg.seed * 100_003 + i for i in range(n)])
        self.episodes = EpisodeStats(n)
        self.rng = np.random.default_rng(cfg.seed)

    def step(self, policy, gen, samples: int) -> list[dict]:
        """One env step of every instance; returns the transitions whose option ended."""
        import torch

        def choose(obs):
            if policy is None:
                return self.rng.uniform(-1.0, 1.0, (len(obs), self.task.latent_dim)).astype(np.float32)
            return policy.act(torch.as_tensor(obs), deterministic=False, generator=gen).numpy()

        rows, reward, ended = self.stepper.step(choose, samples, warmup=policy is None)
        self.episodes.step(reward, ended)
        return rows

    def collect(self, policy, gen, samples: int) -> tuple[dict | None, int]:
        rows, steps = [], 0
        for _ in range(self.cfg.batch_steps):
            rows += self.step(policy, gen, samples + steps)
            steps += self.task.n
        if not rows:
            return None, steps
        out = {"obs": np.stack([r["obs"] for r in rows]), "actions": np.stack([r["actions"] for r in rows]),
               "rewards": np.array([r["rewards"] for r in rows]), "next_obs": np.stack([r["next_obs"] for r in rows]),
               "terminated": np.array([r["terminated"] for r in rows]) > 0.5}
        out = {k: v if k == "terminated" else v.astype(np.float32) for k, v in out.items()}
        if self.k > 1:
            out["step_index"] = np.array([r["step_index"] for r in rows], np.int32)
            out["discount"] = np.array([r["discount"] for r in rows], np.float32)
        if method_row(self.cfg.method).learner_prior:
            out["context"] = np.stack([r["context"] for r in rows]).astype(np.float32)
            out["context_len"] = np.array([r["context_len"] for r in rows], np.int32)
        out["episode_lengths"], out["episode_returns"] = self.episodes.drain()
        return out, steps

    def counts(self, samples: int) -> dict:
        out = {"samples/global": samples}
        if self.explore is not None:
            out.update(self.explore.counts)
            out["explore/eps"] = self.explore.eps(samples)
        if self.continuation is not None:
            out["options/prior_failures"] = self.continuation.failures
        return out


def run_highlevel_actor(cfg: HighLevelActorConfig, task, weights, sink, stop: threading.Event, report=None,
                        prior_source=None) -> int:
    """Act and publish until ``stop`` or ``cfg.max_batches``; apply newer weights between batches. Returns batches sent."""
    import torch

    if cfg.needs_prior and prior_source is None:
        raise ValueError(f"method {cfg.method!r} needs a prior source")
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(cfg.seed)
    stepper, policy, version, sent, applied, steps_rate = None, None, -1, 0, 0, WindowedRate(RATE_WINDOW_S)
    base_samples, own_steps, steps, budget, throttled = 0, 0, 0, None, 0
    held, refused = None, 0
    while not stop.is_set() and (cfg.max_batches is None or sent < cfg.max_batches):
        newest = weights.latest()
        if newest is not None and newest is not held:      # the source keeps only weights that supersede
            held = newest
            try:
                sched = learner_schedule(newest, cfg)
                fixed = (sched.option_length, sched.gamma, sched.prior_context)
                if stepper is not None and (stepper.k, stepper.gamma, stepper.context) != fixed:
                    raise ValueError(f"the learner changed option_length/gamma/prior_context from "
                                     f"{(stepper.k, stepper.gamma, stepper.context)} to {fixed}")
                policy = policy_from_weights(newest, reuse=policy) if newest["version"] > 0 else None   # 0: warm-up
            except (ValueError, RuntimeError, KeyError, TypeError) as exc:   # keep acting with the current weights
                refused += 1
                log.warning("actor %d: weights version %s refused, keeping version %d: %s", cfg.actor_id,
                            newest.get("version"), version, exc)
                continue
            version = int(newest["version"])
            base_samples, budget = sched.samples, sched.samples_budget
            own_steps, applied = 0, applied + 1
            if stepper is None:
                stepper = HighLevelStepper(cfg, task, prior_source, *fixed)
        if version < 0 or not sink.ready():
            stop.wait(0.05)
            continue
        samples = base_samples + own_steps
        if budget is not None and samples >= budget:    # App. C.4 ratio: wait for the learner's gradient steps
            throttled += 1
            stop.wait(0.005)
            continue
        fields, taken = stepper.collect(policy, gen, samples)
        own_steps, steps = own_steps + taken, steps + taken
        if fields is not None:
            sink.put({**fields, "actor_id": cfg.actor_id, "policy_version": version, "seq": sent})
            sent += 1
        now = time.monotonic()
        steps_rate.add(now, steps)
        if report is not None:
            stats = {"batches": sent, "env_steps": steps, **steps_rate.metrics(now, "env_steps_per_s"),
                     "policy_version": version, "weights_applied": applied, "throttled_waits": throttled,
                     "weights_refused": refused + getattr(weights, "refused", 0),
                     **stepper.counts(base_samples + own_steps)}
            report({**stats, **getattr(prior_source, "counts", {})})
    return sent


def serve(cfg: HighLevelActorConfig, bus_cfg, vae_run: str, policy_name: str = "highlevel", task_overrides=None,
          prior_cfg=None) -> int:
    """``lsp highlevel actor``: join the bus, load the frozen VAE, act until stopped.

    ``prior_cfg`` (:class:`~services.prior.sources.PriorSourceConfig`; None or no endpoints): query the
    prior service through this actor's own bus session (same router, same run)."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.models.vae import load_vae
    from services.bus.session import Bus, StopOnSignal, ZenohTrajectorySink, ZenohWeightsSource
    from services.prior.sources import PriorSourceConfig, ResilientPrior

    vae = load_vae(vae_run).requires_grad_(False).eval()
    task = make_kinematic_task(cfg.task, vae, cfg.envs, **(task_overrides or {}))
    with StopOnSignal() as stop, Bus(bus_cfg, "actor", str(cfg.actor_id), stop) as bus:
        source = ZenohWeightsSource(bus, policy_name, weights_validator(task, cfg))
        sink = ZenohTrajectorySink(bus, cfg.actor_id, kind="transitions")
        prior = ResilientPrior(prior_cfg or PriorSourceConfig(run=bus_cfg.run), bus.session) if cfg.needs_prior else None
        while not stop.is_set() and source.latest() is None:
            if not source.fetch(timeout_s=2.0):
                log.info("actor %d: waiting for weights on weights/%s", cfg.actor_id, policy_name)
                stop.wait(0.5)
        last = [0.0]

        def report(stats: dict) -> None:
            if time.monotonic() - last[0] >= 0.5:
                last[0] = time.monotonic()
                bus.publish_metrics(stats)
        try:
            sent = run_highlevel_actor(cfg, task, source, sink, stop, report, prior)
        finally:
            if prior is not None:
                prior.close()
        log.info("actor %d: stopped after %d transition batches (%d bytes)", cfg.actor_id, sent, sink.bytes_sent)
    return 0


def obs_spec(vae_run: str, task: str = "gototargets", task_overrides=None):
    """The learner's ObsSpec for ``task`` on this VAE: policy input = task obs, action = latent."""
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.models.vae import load_vae
    from services.learner.service import ObsSpec

    env = make_kinematic_task(task, load_vae(vae_run).requires_grad_(False).eval(), 1, **(task_overrides or {}))
    return ObsSpec(env.obs_dim, env.obs_dim, env.latent_dim, ("task",))
