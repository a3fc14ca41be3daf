"""Training and evaluating a high-level SAC policy on a transfer task (Section 3, App. C.4).

One process steps ``num_envs`` task instances in lockstep (the kinematic low level is cheap enough);
the distributed version runs the same pieces in actors and a learner. Per step: the policy (or uniform
random latents during warm-up) decides for envs whose option ended, the option controller executes
(k = 1 for plain SAC), Explore may substitute prior latents, the task steps. Transitions enter the
replay with the step-conditioned fields of Sec. 3.3 (step index i, reward sum to the option's end,
discount gamma^(k-i)); every ``samples_per_update`` samples SAC takes ``grad_steps`` steps.
Evaluation (App. C.4): every ``eval_every`` samples, ``eval_episodes`` instances with fixed
per-instance seeds, deterministic policy, one episode each; the mean return is the curve point. Each point also
carries ``train/reward_per_sample``, the task reward of every training step so far (prior segments of Explore and
the warm-up's uniform latents included) over the samples: what exploration collects, not what the policy does.

Tasks: the kinematic character (:mod:`~lsp_core.highlevel.kinematic_tasks`) or the physics humanoid with a frozen
pi_lo (:mod:`~lsp_core.highlevel.physics_tasks`); method ``raw`` (App. "SAC and Action Repeat": SAC on raw
actions) needs a physics task built without pi_lo (``raw_actions``), and such a task takes no other method.
``state_dict`` holds the learner, the replay, the counters and the random states, so a resumed run continues
with the same replay and annealing (eps, delta follow the sample count); episodes in flight restart.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from lsp_core.hardware import floats
from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel.methods import METHOD_NAMES, method as method_row
from lsp_core.highlevel.replay import ReplayBuffer
from lsp_core.highlevel.sac import SACConfig, SACLearner, grad_steps_due

METHODS = METHOD_NAMES  # the table in lsp_core.highlevel.methods
EVAL_SEED_BASE = 1_000_000  # evaluation instance i uses seed EVAL_SEED_BASE + i, the same for every run


@dataclass(frozen=True)
class HighLevelConfig:
    """A transfer run (App. C.4); ``preset("tiny")`` shrinks budgets, never code paths."""

    method: str = "none"
    total_samples: int = 20_000_000  # App. C.4 curves span 20M samples
    eval_every: int = 100_000  # App. C.4: "every 100k samples"
    eval_episodes: int = 50  # App. C.4: "50 task instances using fixed, per-instance seeds"
    num_envs: int = 5  # App. C.4: 5 actors
    prior_context: int = 1  # Sec. 4: c in {1, 4, 8} past latents condition the prior (Explore, Regularize,
    #                          Options alike); Fig. 5's fixed choice is c = 1
    sac: SACConfig = field(default_factory=SACConfig)
    explore: integ.ExploreConfig = field(default_factory=integ.ExploreConfig)
    regularize: integ.RegularizeConfig = field(default_factory=integ.RegularizeConfig)
    options: integ.OptionsConfig = field(default_factory=integ.OptionsConfig)
    repeat: int = 2  # App. "SAC and Action Repeat": every action twice
    task_overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"HighLevelConfig.method {self.method!r} is not one of {METHODS}")
        if self.prior_context < 0:
            raise ValueError(f"HighLevelConfig.prior_context must be >= 0, got {self.prior_context}")
        for name in ("total_samples", "eval_every", "eval_episodes", "num_envs", "repeat"):
            if getattr(self, name) < 1:
                raise ValueError(f"HighLevelConfig.{name} must be >= 1, got {getattr(self, name)}")

    def task_settings(self, task: str) -> dict:
        """The ``task_overrides`` that ``task``'s config has (e.g. GoToSphere has no ``area_m``); an unknown
        task gets none here and is named by the task factory."""
        from lsp_core.envs import config as task_config

        cls = task_config.CONFIGS.get(task)
        names = {f.name for f in dataclasses.fields(cls)} if cls is not None else set()
        return {k: v for k, v in self.task_overrides.items() if k in names}

    @property
    def option_length(self) -> int:
        return {"options": self.options.length, "repeat": self.repeat}.get(self.method, 1)


def preset(name: str, **overrides) -> HighLevelConfig:
    """The HighLevelConfig of preset ``name`` (values in :mod:`lsp_core.highlevel.presets`) with ``overrides``."""
    from lsp_core.highlevel.presets import transfer_values

    return HighLevelConfig(**{**transfer_values(name, overrides.pop("total_samples", None)), **overrides})


class OptionSteps:
    """Per-env steps of the current option, emitted as step-conditioned transitions when it ends (Sec. 3.3);
    shared by the in-process trainer and the distributed high-level actor."""

    def __init__(self, n: int) -> None:
        self.rows: list[list[tuple]] = [[] for _ in range(n)]

    def add(self, i: int, obs, action, step_index: int, reward: float, context, context_len: int) -> None:
        self.rows[i].append((obs, action, step_index, reward, context, context_len))

    def flush(self, i: int, next_obs, terminated: bool, gamma: float) -> list[dict]:
        steps, self.rows[i] = self.rows[i], []
        out, ret = [], 0.0
        for back, (obs, action, step_index, reward, context, context_len) in enumerate(reversed(steps), 1):
            ret = reward + gamma * ret
            out.append({"obs": obs, "actions": action, "step_index": step_index, "rewards": ret, "next_obs": next_obs,
                        "terminated": float(terminated), "discount": gamma ** back, "context": context,
                        "context_len": context_len})
        return out


def make_replay(cfg: HighLevelConfig, obs_dim: int, dim: int) -> ReplayBuffer:
    return ReplayBuffer(min(cfg.sac.replay_size, cfg.total_samples), {
        "obs": (obs_dim,), "actions": (dim,), "rewards": (), "next_obs": (obs_dim,), "terminated": (), "discount": (),
        "step_index": (), "context": (cfg.prior_context, dim), "context_len": ()})


def make_controller(cfg: HighLevelConfig, n: int, dim: int, prior_source) -> integ.OptionController:
    continuation = method_row(cfg.method).continuation
    return integ.OptionController(integ.OptionsConfig(cfg.option_length, continuation), n, dim, prior_source)


@torch.no_grad()
def evaluate(policy, task, cfg: HighLevelConfig, prior_source=None, latents_out: list | None = None) -> dict:
    """App. C.4 protocol: one episode per fixed-seed instance, deterministic policy -> mean return etc.

    ``latents_out``, when given, receives each instance's executed latents [T_i, D] (the steps of its episode)."""
    n, dim = task.n, task.latent_dim
    obs = task.reset([EVAL_SEED_BASE + i for i in range(n)])
    ctrl = make_controller(cfg, n, dim, prior_source)
    history = integ.LatentHistory(n, cfg.prior_context, dim)
    returns, alive, successes = np.zeros(n), np.ones(n, bool), np.zeros(n)
    executed: list[list[np.ndarray]] = [[] for _ in range(n)]
    while alive.any():
        rows = np.flatnonzero(ctrl.needs_decision)
        if len(rows):
            first = policy.act(torch.as_tensor(obs[rows]), deterministic=True).numpy()
            ctrl.begin(rows, first, history.latents[rows], history.lengths[rows])
        z, _ = ctrl.next()
        obs, reward, term, trunc, info = task.step(z)
        returns += reward * alive
        successes += info.get("success", np.zeros(n)) * alive
        if latents_out is not None:
            for i in np.flatnonzero(alive):
                executed[i].append(np.array(z[i], np.float32))
        history.push(z)
        ended = term | trunc
        ctrl.end(np.flatnonzero(ended))
        alive &= ~ended
    if latents_out is not None:
        latents_out.extend(np.stack(rows) for rows in executed)
    return {"mean_return": float(returns.mean()), "std_return": float(returns.std()), "success_rate": float(successes.mean())}


@torch.no_grad()
def prior_log_prob(prior, sequences: list[np.ndarray]) -> dict:
    """The prior log-probability of latent sequences (paper App. "Coverage of Demonstration Data", at small scale):
    per sequence [T_i, D] the mean over its steps of log pi_0(z_t | z_<t) (teacher forcing from the start token),
    then the mean and standard deviation over sequences. On the kinematic stand-in low level the executed latents
    are the latents of the motion they produce (the decoder plays them), so this scores the motion as the paper
    does with the VAE encoding of the physics humanoid's episode."""
    per_sequence = [float(prior.log_prob(torch.as_tensor(seq, dtype=torch.float32)[None]).mean()) for seq in sequences]
    if not per_sequence:
        raise ValueError("prior_log_prob needs at least one latent sequence")
    return {"prior_log_prob": float(np.mean(per_sequence)), "prior_log_prob_std": float(np.std(per_sequence)),
            "prior_log_prob_sequences": len(per_sequence)}


def check_task_fits_method(task, method: str) -> None:
    """Method ``raw`` needs a raw-action physics task, and a raw-action task takes only ``raw`` (ValueError)."""
    raw_task = bool(getattr(task, "raw_actions", False))
    if method == "raw" and not raw_task:
        raise ValueError(f"method 'raw' (SAC on raw actions) needs the physics low level without pi_lo "
                         f"(--low-level physics); got a {type(task).__name__}")
    if raw_task and method != "raw":
        raise ValueError(f"a raw-action task (no pi_lo) takes only method 'raw', not {method!r}")


class TransferStepper:
    """One step of every env of a transfer task with options, Explore and the latent history (Sec. 3),
    shared by :class:`HighLevelTrainer` and the distributed high-level actor.

    ``step(choose, samples, warmup)``: envs whose option ended get a first latent ``choose(obs [m,O]) -> [m,D]``,
    the option controller executes, Explore may substitute prior latents (eps at ``samples``; ``warmup``: the
    high level acts without a policy yet, App. C.4), the task steps; returns (step-conditioned transitions of
    the options that ended, reward [n], ended [n]).
    ``history`` (:class:`~lsp_core.highlevel.integrations.LatentHistory`) holds the last ``context`` latents;
    an env that was just reset has none, so its prior queries see the start token only.
    """

    def __init__(self, task, controller: integ.OptionController, explore: integ.Explore | None, context: int,
                 gamma: float, seeds) -> None:
        n, dim = task.n, task.latent_dim
        self.task, self.ctrl, self.explore, self.gamma = task, controller, explore, gamma
        self.k = controller.cfg.length
        self.pending = OptionSteps(n)
        self.history = integ.LatentHistory(n, context, dim)
        self.obs = task.reset(seeds)

    def step(self, choose, samples: int, warmup: bool = False) -> tuple[list[dict], np.ndarray, np.ndarray]:
        rows = np.flatnonzero(self.ctrl.needs_decision)
        if len(rows):
            self.ctrl.begin(rows, choose(self.obs[rows]), self.history.latents[rows], self.history.lengths[rows])
        decision = self.ctrl.plan[:, 0].copy()
        z, step_index = self.ctrl.next()
        if self.explore is not None:
            z, _ = self.explore.select(z, self.history.latents, samples, self.history.lengths, warmup)
        stored = z if self.k == 1 else decision
        obs2, reward, term, trunc, info = self.task.step(z)
        ended = term | trunc
        for i in range(self.task.n):
            self.pending.add(i, self.obs[i], stored[i], int(step_index[i]), float(reward[i]), self.history.latents[i],
                             int(self.history.lengths[i]))
        self.history.push(z)
        transitions = []
        for i in np.flatnonzero(ended | (self.ctrl.index >= self.k)):
            transitions += self.pending.flush(i, info["final_obs"][i], bool(term[i]), self.gamma)
        ended_rows = np.flatnonzero(ended)
        self.ctrl.end(ended_rows)
        self.history.reset(ended_rows)
        if self.explore is not None:
            self.explore.reset(ended_rows)
        self.obs = obs2
        return transitions, reward, ended


class HighLevelTrainer:
    """Holds the learner, replay, integrations and counters; ``run(until_samples)`` trains and evaluates."""

    def __init__(self, cfg: HighLevelConfig, make_task, seed: int = 0, prior_source=None, log=print) -> None:
        self.cfg, self.seed, self.log = cfg, seed, log
        self.task = make_task(cfg.num_envs)
        self.eval_task = make_task(cfg.eval_episodes)
        n, dim = self.task.n, self.task.latent_dim
        check_task_fits_method(self.task, cfg.method)
        row = method_row(cfg.method)
        if row.needs_prior and prior_source is None:
            raise ValueError(f"method {cfg.method!r} needs a prior source")
        self.prior = prior_source
        sac_cfg = dataclasses.replace(cfg.sac, option_length=cfg.option_length)
        self.learner = SACLearner(sac_cfg, self.task.obs_dim, dim, seed)
        self.replay = make_replay(cfg, self.task.obs_dim, dim)
        self.explore = None
        if row.integration == "explore":   # its own stream, as the distributed actor's (not the warm-up latents')
            self.explore = integ.Explore(integ.explore_variant(cfg.explore, row.explore_variant), prior_source, n, dim,
                                         seed + integ.EXPLORE_SEED_OFFSET)
        self.regularize = integ.Regularize(cfg.regularize, prior_source) if row.integration == "regularize" else None
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.stepper = TransferStepper(self.task, make_controller(cfg, n, dim, prior_source), self.explore,
                                       cfg.prior_context, cfg.sac.gamma, [seed * 100_003 + i for i in range(n)])
        self.samples, self.grad_steps_taken, self.next_eval = 0, 0, 0
        self.train_reward = 0.0  # task reward summed over every training step of every env (exploration included)
        self.curve: list[dict] = []
        self.metrics: dict = {}

    def _choose(self, obs: np.ndarray) -> np.ndarray:
        """First latents of new options: uniform random during warm-up (App. C.4), else the policy's sample."""
        if self.samples < self.cfg.sac.warmup_samples:
            return self.rng.uniform(-1, 1, size=(len(obs), self.task.latent_dim)).astype(np.float32)
        return self.learner.policy.act(torch.as_tensor(obs), False, self.generator).numpy()

    def _env_step(self) -> None:
        rows, reward, _ = self.stepper.step(self._choose, self.samples, self.samples < self.cfg.sac.warmup_samples)
        self.train_reward += float(np.sum(reward))
        if rows:
            self.replay.add(**{k: np.stack([r[k] for r in rows]) for k in rows[0]})
        self.samples += self.task.n

    def _update(self) -> None:
        """Take the gradient steps the App. C.4 schedule (:func:`~lsp_core.highlevel.sac.grad_steps_due`) has due."""
        sac = self.cfg.sac
        due = grad_steps_due(self.samples, sac)
        if len(self.replay) < sac.batch_size:  # a resume from a checkpoint without the replay refills it first
            self.grad_steps_taken = due
            return
        while self.grad_steps_taken < due:
            self.grad_steps_taken += 1
            batch = self.replay.sample(sac.batch_size, self.rng)
            if self.regularize is not None:
                batch = self.regularize.augment(batch, self.samples)
            self.metrics = self.learner.step(batch)

    def run(self, until_samples: int | None = None, progress=None) -> list[dict]:
        """Train up to ``until_samples`` (default: the config's total), evaluating on schedule."""
        until = self.cfg.total_samples if until_samples is None else until_samples
        start = time.time()
        while self.samples < until:
            if self.samples >= self.next_eval:
                self._evaluate(start)
            self._env_step()
            self._update()
            if progress is not None:
                progress(self.samples)
        finished = self.samples >= self.cfg.total_samples and (not self.curve or self.curve[-1]["samples"] < self.samples)
        if self.samples >= self.next_eval or finished:  # the curve's last point is the final policy
            self._evaluate(start)
        return self.curve

    def _evaluate(self, start: float) -> None:
        point = {"samples": self.samples, **evaluate(self.learner.policy, self.eval_task, self.cfg, self.prior),
                 "time/elapsed_s": round(time.time() - start, 2),
                 "train/reward_per_sample": self.train_reward / max(1, self.samples),
                 **{k: v for k, v in floats(self.metrics).items() if "/" in k}}
        if self.explore is not None:
            point.update(self.explore.counts)
        self.curve.append(point)
        self.next_eval = self.samples + self.cfg.eval_every
        self.log(f"[{self.cfg.method} seed {self.seed}] samples {self.samples}: mean return {point['mean_return']:.3f}")

    def state_dict(self) -> dict:
        """Learner, replay, counters, curve and random states (numpy states as JSON text: weights_only loads)."""
        state = {"learner": self.learner.state_dict(), "replay": self.replay.state_dict(), "samples": self.samples,
                 "grad_steps_taken": self.grad_steps_taken, "next_eval": self.next_eval, "curve": self.curve,
                 "train_reward": self.train_reward,
                 "rng": json.dumps(self.rng.bit_generator.state), "generator": self.generator.get_state()}
        if self.explore is not None:
            state["explore"] = {"counts": dict(self.explore.counts), "rng": json.dumps(self.explore.rng.bit_generator.state)}
        return state

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.samples = int(state["samples"])
        # older checkpoints kept the sample count of the last update instead: everything due then was taken
        self.grad_steps_taken = int(state["grad_steps_taken"]) if "grad_steps_taken" in state else \
            grad_steps_due(int(state["last_update"]), self.cfg.sac)
        self.next_eval, self.curve = int(state["next_eval"]), list(state["curve"])
        self.train_reward = float(state.get("train_reward", 0.0))  # older checkpoints did not count it
        if "replay" in state:  # checkpoints before the replay was saved refill it instead
            self.replay.load_state_dict(state["replay"])
        if "rng" in state:
            self.rng.bit_generator.state = json.loads(state["rng"])
            self.generator.set_state(state["generator"])
        if self.explore is not None and "explore" in state:
            self.explore.counts.update(state["explore"]["counts"])
            self.explore.rng.bit_generator.state = json.loads(state["explore"]["rng"])
