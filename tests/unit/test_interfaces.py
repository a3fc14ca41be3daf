"""The contracts of lsp_core/interfaces.py: the real implementations satisfy them (runtime_checkable), and the
in-process ones go through each contract's call sequence (hand-checked results)."""
from __future__ import annotations

import collections

import numpy as np
import torch

from lsp_core import interfaces as api
from lsp_core.highlevel.feeder import ReplayFeeder
from lsp_core.highlevel.integrations import LocalPrior
from lsp_core.highlevel.sac import SACConfig, SACLearner
from lsp_core.lowlevel.batcher import TrajectoryBatcher
from services.actors.lowlevel import InMemorySink, InMemoryWeights
from services.bus.prior_client import PriorClient
from services.bus.session import ZenohTrajectorySink, ZenohWeightsSource
from services.learner.sac import SACAlgorithm, SACPluginConfig
from services.prior.sources import RepeatOnFailure, ResilientPrior

torch.set_num_threads(1)


def test_bus_adapters_and_clients_have_the_protocol_methods():
    # classes, not instances: the Zenoh ones need a live session; issubclass checks the methods exist
    for cls, proto in ((ZenohWeightsSource, api.WeightsSource), (ZenohTrajectorySink, api.TrajectorySink),
                       (PriorClient, api.PriorSource), (ResilientPrior, api.PriorSource), (RepeatOnFailure, api.PriorSource)):
        assert all(callable(getattr(cls, name, None)) for name in _methods(proto)), (cls, proto)


def _methods(proto) -> list[str]:
    return [n for n, v in vars(proto).items() if callable(v) and not n.startswith("_")]


def test_weights_source_and_sink_call_sequence():
    weights, sink = InMemoryWeights(), InMemorySink()
    assert isinstance(weights, api.WeightsSource) and isinstance(sink, api.TrajectorySink)
    assert weights.latest() is None
    weights.set(3, {"net": "x"}, {"w": np.zeros(2, np.float32)})
    held = weights.latest()
    assert held["version"] == 3 and weights.latest() is held           # same object until superseded
    assert sink.ready()
    sink.put({"policy_version": 3})
    assert sink.unrolls == [{"policy_version": 3}]


def test_feeder_and_learner_algorithm_call_sequence():
    """ReplayFeeder + SACAlgorithm: add transitions, take the App. C.4 number of steps, publish, save, restore."""
    cfg = SACConfig(batch_size=4, samples_per_update=5, grad_steps=2, warmup_samples=10, hidden=8, layers=2)
    feeder = ReplayFeeder(cfg, obs_dim=3, act_dim=2, seed=0)
    algo = SACAlgorithm(SACLearner(cfg, 3, 2, 0), feeder, SACPluginConfig(), checkpoint_replay=True)
    assert isinstance(feeder, api.Feeder) and isinstance(algo, api.LearnerAlgorithm)
    rng = np.random.default_rng(0)
    msg = dict(actor_id=1, policy_version=0, obs=rng.normal(size=(15, 3)).astype(np.float32),
               actions=rng.uniform(-1, 1, (15, 2)).astype(np.float32), rewards=np.ones(15, np.float32),
               next_obs=rng.normal(size=(15, 3)).astype(np.float32), terminated=np.zeros(15, bool))
    feeder.add(msg)
    steps = 0
    while (batch := feeder.next_batch(algo.version)) is not None:
        metrics = algo.step(batch)
        steps += 1
    assert steps == 4 and algo.version == 4 and all(np.isfinite(float(v)) for v in metrics.values())   # 2 at 10, 2 at 15
    arch, params = algo.policy_weights()
    assert arch["obs_dim"] == 3 and params
    restored = SACAlgorithm(SACLearner(cfg, 3, 2, 1), ReplayFeeder(cfg, 3, 2), SACPluginConfig(), True)
    restored.load_state_dict(algo.state_dict())
    assert restored.version == 4 and restored.feeder.given == 4 and len(restored.feeder.replay) == 15


def test_vmpo_batcher_is_a_feeder_and_local_prior_a_prior_source(tiny_models):
    spec = api.ObsSpec(3, 4, 2, ("a", "b"))
    batcher = TrajectoryBatcher(spec, batch_trajectories=2, max_version_lag=1)
    assert isinstance(batcher, api.Feeder) and isinstance(batcher.counts, collections.Counter)
    assert batcher.next_batch(0) is None
    prior = LocalPrior(tiny_models[2], seed=0)
    assert isinstance(prior, api.PriorSource)
    out = prior.sample(np.zeros((2, 1, 32), np.float32), 3, lengths=np.array([0, 1]), seed=5)
    np.testing.assert_array_equal(out, prior.sample(np.zeros((2, 1, 32), np.float32), 3, lengths=np.array([0, 1]), seed=5))
    assert out.shape == (2, 3, 32) and (np.abs(out) < 1).all()
