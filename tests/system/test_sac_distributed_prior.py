"""The prior integrations on the distributed SAC path (Sec. 3) with real processes:
a router, ``lsp serve prior``, ``lsp learner --algo sac --method ...`` and ``lsp highlevel actor --method
...``. Explore actors keep running while the prior service is killed and use it again when it is back;
a learner killed with SIGKILL resumes its sample count, replay and schedules from its checkpoint; options
actors' step-conditioned transitions are accepted and malformed extensions are dropped and counted.
In-process checks cover Regularize's batches and the resumed warm-up, which timing makes hard to see
from outside."""
import dataclasses
import json
import time

import numpy as np
import pytest
from test_sac_distributed import _open, _spawn, _stop, _Watch

from lsp_core import wire
from services.launch.supervisor import free_port

zenoh = pytest.importorskip("zenoh")
SMALL_SAC = ["--preset", "tiny", "--policy", "highlevel", "--publish-every", "2", "--set", "warmup_samples=64",
             "--set", "batch_size=32", "--set", "samples_per_update=16", "--set", "grad_steps=4", "--set", "hidden=32"]


def _wait(predicate, timeout_s: float, procs=(), what: str = "") -> None:
    start = time.monotonic()
    while not predicate():
        assert all(p.poll() is None for p in procs), [(p.args[1:3], p.returncode) for p in procs]
        assert time.monotonic() < start + timeout_s, f"timed out after {timeout_s}s waiting for {what}"
        time.sleep(0.2)
    print(f"{what}: {time.monotonic() - start:.1f}s")          # phase timings, shown when a test fails


class _Cluster:
    """Router + prior service + SAC learner + high-level actors as ``lsp`` processes, and a watching session."""

    def __init__(self, tmp_path, run_dir, run: str) -> None:
        from services.bus.session import BusConfig, make_zenoh_config
        from services.actors.highlevel import obs_spec

        self.tmp, self.run_dir = tmp_path, run_dir
        self.spec = obs_spec(str(run_dir), "gototargets")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.bus = ["--connect", endpoint, "--namespace", run]
        self.procs = {"router": _spawn(["router", "--listen", endpoint], tmp_path / "router.log")}
        self.session = _open(make_zenoh_config(BusConfig(connect=[endpoint], run=run)))
        self.watch = _Watch(self.session)

    def start(self, name: str, argv: list[str]) -> None:
        self.procs[name] = _spawn([*argv, *self.bus], self.tmp / f"{name}.log")

    def start_prior(self) -> None:
        self.start("prior", ["serve", "prior", "--run-dir", str(self.run_dir), "--workers", "1", "--metrics-every-s",
                             "0.5"])

    def start_learner(self, method: str, *extra: str) -> None:
        self.start("learner", ["learner", "--algo", "sac", "--method", method, "--run-dir", str(self.tmp / "learner"),
                               "--obs-spec", json.dumps(dataclasses.asdict(self.spec)), *SMALL_SAC, *extra])

    def start_actor(self, ident: int, method: str, *extra: str) -> None:
        self.start(f"actor{ident}", ["highlevel", "actor", "--id", str(ident), "--vae-run-dir", str(self.run_dir), "--envs",
                                     "2", "--batch-steps", "8", "--method", method, *extra])

    def kill(self, name: str) -> None:
        self.procs[name].kill()                    # SIGKILL: no final checkpoint, no goodbye
        self.procs[name].wait()

    def get(self, who: str, key: str, default=0):
        return self.watch.get(who, key, default)

    def close(self) -> None:
        self.session.close()
        _stop(list(self.procs.values())[::-1])


def test_explore_actors_fall_back_while_the_prior_service_is_down(tiny_models, tmp_path):
    c = _Cluster(tmp_path, tiny_models[0], "sacexplore")
    try:
        c.start_prior()
        c.start_learner("explore")
        for i in (1, 2):
            c.start_actor(i, "explore", "--eps-start", "0.5", "--eps-anneal-samples", "20000", "--prior-timeout-s", "0.5",
                          "--prior-retry-s", "0.5")
        actors = [c.procs["actor1"], c.procs["actor2"]]
        segments = {i: (lambda i=i: c.get(f"actor/{i}", "explore/segments")) for i in (1, 2)}
        failures = {i: (lambda i=i: c.get(f"actor/{i}", "explore/prior_failures")) for i in (1, 2)}
        _wait(lambda: all(segments[i]() >= 5 for i in (1, 2)), 45, actors, "prior segments")
        failed_before = {i: failures[i]() for i in (1, 2)}
        c.kill("prior")
        _wait(lambda: all(failures[i]() >= failed_before[i] + 3 for i in (1, 2)), 20, actors, "fallbacks counted")
        steps_down = {i: c.get(f"actor/{i}", "env_steps") for i in (1, 2)}
        segments_down = {i: segments[i]() for i in (1, 2)}
        _wait(lambda: all(c.get(f"actor/{i}", "env_steps") > steps_down[i] + 64 for i in (1, 2)), 20, actors,
              "actors acting on the policy while the prior is down")
        c.start_prior()
        _wait(lambda: all(segments[i]() >= segments_down[i] + 5 for i in (1, 2)), 45, actors, "prior segments again")
        for i in (1, 2):
            stats = c.watch.latest[f"actor/{i}"]
            assert stats["explore/prior_steps"] > 0 and stats["explore/policy_steps"] > 0, stats
            assert stats["samples/global"] > stats["env_steps"], stats     # eps runs on the learner's count of both
            assert stats["explore/eps"] == pytest.approx(0.5 * (1 - stats["samples/global"] / 20000)), stats
        assert c.get("learner/0", "learner/from_actor_1") > 0 and c.get("learner/0", "learner/from_actor_2") > 0
    finally:
        c.close()


def _option_fields(obs_dim: int, act_dim: int, n: int = 4) -> dict:
    return dict(actor_id=77, policy_version=0, seq=0, obs=np.zeros((n, obs_dim), np.float32),
                actions=np.zeros((n, act_dim), np.float32), rewards=np.zeros(n, np.float32),
                next_obs=np.zeros((n, obs_dim), np.float32), terminated=np.zeros(n, bool), episode_lengths=[],
                episode_returns=[], step_index=np.array([0, 1, 0, 1], np.int32)[:n], discount=np.full(n, 0.9, np.float32))


def _bad_extensions(obs_dim: int, act_dim: int) -> list[bytes]:
    good = _option_fields(obs_dim, act_dim)
    return [wire.encode("transitions", **{**good, "step_index": np.array([0, -1, 0, 1], np.int32)}),
            wire.encode("transitions", **{**good, "discount": np.full(4, 1.5, np.float32)}),
            wire.encode("transitions", **{**good, "context": np.full((4, 1, act_dim), np.nan, np.float32)})]


def _newest(ckpts) -> dict:
    """The newest checkpoint's state (one being rotated away while we look reads as empty)."""
    from lsp_core.runio import load_torch

    try:
        return load_torch(ckpts.paths()[0])
    except (FileNotFoundError, IndexError):
        return {"feeder": {"num_added": 0}}


def test_options_learner_killed_resumes_samples_replay_and_schedule(tiny_models, tmp_path):
    from services.learner.service import Checkpoints

    c = _Cluster(tmp_path, tiny_models[0], "sacoptions")
    try:
        c.start_prior()
        c.start_learner("options", "--checkpoint-every-s", "1")
        _wait(lambda: "prior/0" in c.watch.latest, 45, list(c.procs.values()), "the prior service")
        c.start_actor(1, "options")
        injector = c.session.declare_publisher("traj/77", congestion_control=zenoh.CongestionControl.BLOCK)
        procs = list(c.procs.values())
        _wait(lambda: c.get("learner/0", "learner/updates") >= 8, 45, procs, "options learner updates")
        for data in _bad_extensions(c.spec.obs_policy_dim, c.spec.act_dim):
            injector.put(data)
        poisoned = _option_fields(c.spec.obs_policy_dim, c.spec.act_dim)
        for _ in range(12):       # finite float32 of absurd size: once 27,616 of 28,864 parameters went NaN
            injector.put(wire.encode("transitions", **{**poisoned, "obs": np.full_like(poisoned["obs"], 3e38),
                                                        "rewards": np.full(4, 3e38, np.float32)}))
        plain = {k: v for k, v in _option_fields(c.spec.obs_policy_dim, c.spec.act_dim).items()
                 if k not in ("step_index", "discount")}
        injector.put(wire.encode("transitions", **{**plain, "actor_id": 78}))   # one-step data: no step fields
        _wait(lambda: c.get("learner/0", "learner/dropped_bad") >= 3 + 12
              and c.get("learner/0", "learner/dropped_no_step_fields") >= 1, 15, procs, "malformed extensions counted")
        learner = dict(c.watch.latest["learner/0"])
        assert learner["learner/from_actor_1"] > 0 and "learner/from_actor_77" not in learner, learner
        assert "learner/from_actor_78" not in learner and learner.get("learner/dropped_step_index", 0) == 0, learner
        assert c.get("actor/1", "options/prior_failures", -1) == 0           # continuations came from the prior
        assert c.get("prior/0", "prior/queries") > 0
        ckpts = Checkpoints(tmp_path / "learner" / "checkpoints", 3)
        _wait(lambda: _newest(ckpts)["feeder"]["num_added"] > 64, 15, procs, "a checkpoint past warm-up")
        c.kill("learner")
        state = _newest(ckpts)
        saved = state["feeder"]
        assert saved["replay"]["size"] == saved["num_added"] and saved["replay"]["data"]["step_index"].max() == 1
        del c.watch.latest["learner/0"]
        c.start_learner("options", "--checkpoint-every-s", "1")
        _wait(lambda: "learner/0" in c.watch.latest, 30, [c.procs["learner"]], "the restarted learner's metrics")
        first = dict(c.watch.latest["learner/0"])
        assert first["learner/samples"] >= saved["num_added"] and first["learner/replay_size"] >= saved["replay"]["size"]
        assert first["policy_version"] >= state["version"], (first, state["version"])
        weights = next(r.ok for r in c.session.get("weights/highlevel", timeout=5.0) if r.ok is not None)
        decoded = wire.decode(weights.payload.to_bytes(), expect="weights")
        assert all(np.isfinite(v).all() for v in decoded["params"].values())
        schedule = decoded["schedule"]
        assert schedule["samples"] >= saved["num_added"] and schedule["option_length"] == 2, schedule
        _wait(lambda: c.get("learner/0", "policy_version") >= state["version"] + 8, 30, [c.procs["learner"]],
              "training after the restart")
    finally:
        c.close()


def test_regularize_learner_queries_the_prior_service_and_trains_on_without_it(tiny_models, tmp_path):
    c = _Cluster(tmp_path, tiny_models[0], "sacregularize")
    try:
        c.start_prior()
        c.start_learner("regularize", "--prior-timeout-s", "0.5", "--set", "prior_context=2")   # prior: bus, same run
        c.start_actor(1, "regularize", "--context", "2")                   # agrees with the learner's c
        procs = list(c.procs.values())
        _wait(lambda: np.isfinite(c.get("learner/0", "loss/regularize_nll", np.nan))
              and c.get("learner/0", "policy_version") >= 8, 45, procs, "regularized updates")
        learner = dict(c.watch.latest["learner/0"])
        assert 0 < learner["regularize/delta"] <= 0.01 and learner.get("learner/dropped_context", 0) == 0, learner
        c.kill("prior")
        version = c.get("learner/0", "policy_version")
        _wait(lambda: c.get("learner/0", "learner/regularize_prior_failures") >= 3
              and c.get("learner/0", "policy_version") >= version + 8, 30, [c.procs["learner"]], "updates without prior")
    finally:
        c.close()


def test_repeat_actor_rows_are_step_conditioned_against_a_hand_rollout(tiny_models):
    """Sec. 3.3 by hand: an option of k = 2 executes its latent twice; row i holds the reward discounted to
    the option's end, discount gamma^(k-i) and the observation after the option."""
    import torch

    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from services.actors.highlevel import HighLevelActorConfig, HighLevelStepper

    vae, gamma = tiny_models[1], 0.5
    cfg = HighLevelActorConfig(envs=2, batch_steps=4, method="repeat", seed=3)
    stepper = HighLevelStepper(cfg, make_kinematic_task("gotosphere", vae, 2), None, option_length=2, gamma=gamma)
    fields, steps = stepper.collect(None, torch.Generator(), samples=0)
    msg = wire.decode(wire.encode("transitions", **fields, actor_id=1, policy_version=0, seq=0), expect="transitions")
    assert steps == 8 and len(msg["obs"]) == 8 and (msg["rewards"] != 0).all()    # dense: -distance
    ref = make_kinematic_task("gotosphere", vae, 2)
    obs = ref.reset([cfg.seed * 100_003 + i for i in range(2)])
    rows = iter(range(8))
    for _ in range(2):                                                    # two options of two steps each
        order = [next(rows) for _ in range(4)]                            # per env: row i=1, then row i=0
        z = np.stack([msg["actions"][order[1 + 2 * e]] for e in range(2)])
        start = obs
        obs, r_a, *_ = ref.step(z)
        obs, r_b, *_ = ref.step(z)
        for e in range(2):
            last, first = order[2 * e], order[2 * e + 1]
            assert (msg["step_index"][last], msg["step_index"][first]) == (1, 0)
            np.testing.assert_allclose(msg["rewards"][[last, first]], [r_b[e], r_a[e] + gamma * r_b[e]], rtol=1e-5)
            np.testing.assert_allclose(msg["discount"][[last, first]], [gamma, gamma ** 2])
            np.testing.assert_allclose(msg["next_obs"][[last, first]], [obs[e], obs[e]], rtol=1e-5)
            np.testing.assert_allclose(msg["obs"][first], start[e], rtol=1e-5)
            np.testing.assert_array_equal(msg["actions"][last], msg["actions"][first])


def _message(n: int, obs_dim: int, act_dim: int, seed: int, context: int | None = 1) -> dict:
    rng = np.random.default_rng(seed)
    msg = dict(kind="transitions", actor_id=1, policy_version=0, seq=seed,
               obs=rng.standard_normal((n, obs_dim), dtype=np.float32),
               actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32), rewards=rng.random(n, dtype=np.float32),
               next_obs=rng.standard_normal((n, obs_dim), dtype=np.float32), terminated=np.zeros(n, bool),
               episode_lengths=[], episode_returns=[])
    if context:
        msg["context"] = rng.uniform(-1, 1, (n, context + 1, act_dim)).astype(np.float32)
    return msg


def test_regularize_batches_and_resume_skip_warmup(tiny_models, tmp_path):
    from lsp_core.models.prior import load_prior
    from lsp_core.highlevel import integrations as integ
    from services.learner.service import LearnerConfig, LearnerCore, ObsSpec

    run_dir, _, prior = tiny_models
    dim = prior.latent_dim
    spec = ObsSpec(3, 3, dim, ("task",))
    overrides = {"method": "regularize", "prior_checkpoint": str(run_dir), "warmup_samples": 40, "batch_size": 8,
                 "samples_per_update": 10, "grad_steps": 2, "hidden": 16, "delta_start": 0.5,
                 "delta_anneal_samples": 200}
    core = LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path, overrides)
    core.ingest([_message(10, 3, dim, seed) for seed in range(6)])
    core.ingest([_message(10, 3, dim, 99, context=None)])              # no context: dropped, counted
    assert core.feeder.counts["dropped_context"] == 1 and core.feeder.samples == 60
    reference = integ.LocalPrior(load_prior(run_dir), seed=0)           # the learner's prior, same seed
    batch = core.feeder.next_batch(0)
    expected = reference.sample(batch["context"].numpy(), 1)[:, 0]
    np.testing.assert_allclose(batch["prior_z0"].numpy(), expected, atol=1e-6)
    assert float(batch["reg_weight"]) == pytest.approx(0.5 * (1 - 60 / 200))
    metrics = core.algo.step(batch)
    assert np.isfinite(metrics["loss/regularize_nll"]) and metrics["regularize/delta"] == pytest.approx(0.35)
    while core.train_once() is not None:
        pass
    # App. C.4 schedule by hand: 2 steps at warm-up's end (40 samples), 2 more at 50 and at 60
    assert core.algo.version == 6 and core.feeder.given == 6
    core.save()

    resumed = LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path, overrides)
    resumed.resume()
    assert (resumed.feeder.samples, len(resumed.feeder.replay), resumed.feeder.given) == (60, 60, 6)
    np.testing.assert_array_equal(resumed.feeder.replay.data["context"][:60], core.feeder.replay.data["context"][:60])
    fresh = LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path / "fresh", overrides)
    for learner in (resumed, fresh):
        learner.ingest([_message(10, 3, dim, 7)])                     # 10 new samples: fewer than the warm-up
    assert fresh.train_once() is None                                  # a fresh learner is still warming up
    steps = 0
    while resumed.train_once() is not None:
        steps += 1
    assert steps == 2 and resumed.last_metrics["regularize/delta"] == pytest.approx(0.5 * (1 - 70 / 200))
    assert resumed.algo.version == core.algo.version + 2


def test_prior_sources_back_off_and_options_repeat_without_a_service():
    from lsp_core.highlevel import integrations as integ
    from services.prior.sources import PriorSourceConfig, RepeatOnFailure, ResilientPrior

    now = [0.0]
    nowhere = ResilientPrior(PriorSourceConfig(connect=(f"tcp/127.0.0.1:{free_port()}",), timeout_s=0.3, retry_s=5.0),
                             clock=lambda: now[0])
    context = np.random.default_rng(0).uniform(-1, 1, (3, 2, 4)).astype(np.float32)
    with pytest.raises(integ.PriorUnavailable):
        nowhere.sample(context, 2)
    start = time.monotonic()
    with pytest.raises(integ.PriorUnavailable, match="retrying"):   # inside the back-off window: no query at all
        nowhere.sample(context, 2)
    assert time.monotonic() - start < 0.1
    now[0] = 6.0
    ctrl = integ.OptionController(integ.OptionsConfig(3, "prior"), 3, 4, RepeatOnFailure(nowhere))
    first = np.full((3, 4), 0.25, np.float32)
    ctrl.begin(np.arange(3), first, context)
    z = np.stack([ctrl.next()[0] for _ in range(3)], axis=1)
    np.testing.assert_array_equal(z, np.repeat(first[:, None], 3, axis=1))    # the option repeats its first latent
    assert ctrl.prior.failures == 3
    assert nowhere.counts == {"prior/queries": 2, "prior/failures": 2, "prior/skipped": 1, "prior/refused": 0}


def test_mismatched_methods_are_refused_with_named_errors(tmp_path):
    from services.actors.highlevel import learner_schedule
    from services.learner.service import LearnerConfig, LearnerCore, ObsSpec
    from services.learner.sac import make_sac

    spec = ObsSpec(3, 3, 2, ("task",))
    with pytest.raises(ValueError, match="option_length 1"):
        make_sac(spec, "tiny", {"method": "options", "option_length": 1}, 0)
    with pytest.raises(ValueError, match="--prior-run-dir DIR or --prior-connect"):
        make_sac(spec, "tiny", {"method": "regularize"}, 0)
    with pytest.raises(ValueError, match="prior_context must be >= 1 for regularize"):
        make_sac(spec, "tiny", {"method": "regularize", "context": 0, "prior_connect": "tcp/127.0.0.1:1"}, 0)
    LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path, {"method": "options", "hidden": 8}).save()
    plain = LearnerCore(LearnerConfig(algo="sac", preset="tiny"), spec, tmp_path, {"hidden": 8})
    with pytest.raises(ValueError, match="option_length 2, this learner 1"):
        plain.resume()
    from services.actors.highlevel import HighLevelActorConfig, LearnerSchedule

    got = learner_schedule({"schedule": {"samples": 5, "gamma": 0.9, "option_length": 2}},
                           HighLevelActorConfig(method="options"))
    assert got == LearnerSchedule(samples=5, gamma=0.9, option_length=2, prior_context=1)
    with pytest.raises(ValueError, match="does not match the learner's option_length 1"):
        learner_schedule({"schedule": {"option_length": 1}}, HighLevelActorConfig(method="repeat"))
    with pytest.raises(ValueError, match="--context 4 differs from the learner's prior_context 1"):
        learner_schedule({"schedule": {"prior_context": 1}}, HighLevelActorConfig(context=4))
