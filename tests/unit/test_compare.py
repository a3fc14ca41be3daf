"""`lsp compare` (App. C.4 protocol): summary numbers hand-computed, a short real run of the command
(JSON keyed by method with mean_return, PNG written), and the paper's central claim as a slow check."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lsp_core.highlevel.compare import summarise
from services import cli

torch.set_num_threads(1)


def test_summarise_hand_computed():
    curves = {"a": [[{"samples": 0, "mean_return": 0.0}, {"samples": 10, "mean_return": 2.0}],
                    [{"samples": 0, "mean_return": 1.0}, {"samples": 10, "mean_return": 4.0}]]}
    row = summarise(curves)["a"]
    assert row["mean_return"] == 3.0 and row["std_return"] == 1.0 and row["auc_return"] == 1.75 and row["samples"] == 10


def test_compare_command_short_run(tiny_models, tmp_path, capsys):
    run = tiny_models[0]
    code = cli.main(["compare", "--vae-run-dir", str(run), "--task", "gototargets", "--methods", "none,explore",
                     "--seeds", "1", "--samples", "2100", "--run-dir", str(tmp_path), "--json"])
    assert code == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last) >= {"none", "explore"} and all(np.isfinite(last[m]["mean_return"]) for m in ("none", "explore"))
    assert (tmp_path / "plots" / "compare_gototargets.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "curves.json").read_text())
    assert saved["curves"]["explore"][0][-1]["explore/prior_steps"] > 0


def test_compare_refuses_unknown_method_and_missing_prior(tiny_models, tmp_path):
    with pytest.raises(ValueError, match="method 'bogus'"):
        cli.main(["compare", "--vae-run-dir", str(tiny_models[0]), "--methods", "bogus", "--seeds", "1", "--samples", "10",
                  "--run-dir", str(tmp_path)])
    with pytest.raises(ValueError, match="LSTM prior"):
        cli.main(["compare", "--vae-run-dir", str(tiny_models[0]), "--methods", "explore-lstm", "--seeds", "1",
                  "--samples", "10", "--run-dir", str(tmp_path)])


@pytest.mark.slow
def test_explore_beats_no_prior_over_three_seeds(tiny_models, tmp_path, capsys):
    """The paper's central claim at a CPU budget: z-prior Explore's mean return exceeds no prior's."""
    code = cli.main(["compare", "--vae-run-dir", str(tiny_models[0]), "--methods", "none,explore", "--seeds", "3",
                     "--samples", "30000", "--run-dir", str(tmp_path), "--json"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and last["explore"]["mean_return"] > last["none"]["mean_return"], last


def test_trainer_resumed_mid_run_keeps_replay_and_annealing(tiny_models, tmp_path):
    """A trainer restored from a checkpoint file (weights_only) holds the same replay, sample count and
    annealed eps / delta, and keeps training from there instead of refilling its replay."""
    from lsp_core.highlevel import harness
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.highlevel.integrations import LocalPrior
    from lsp_core.runio import load_torch, save_torch

    _, vae, prior = tiny_models
    base = harness.preset("tiny", method="explore", total_samples=3000, num_envs=4, eval_episodes=2, eval_every=3000)
    sac = harness.SACConfig(**{**base.sac.__dict__, "warmup_samples": 200, "hidden": 16, "grad_steps": 2, "batch_size": 32})

    def make_task(n):
        return make_kinematic_task("gototargets", vae, n, area_m=4.0, max_steps=50)

    for method in ("explore", "regularize"):
        cfg = harness.HighLevelConfig(**{**base.__dict__, "method": method, "sac": sac})
        first = harness.HighLevelTrainer(cfg, make_task, 0, LocalPrior(prior), log=lambda m: None)
        first.run(800)
        save_torch(tmp_path / f"{method}.pt", first.state_dict())
        second = harness.HighLevelTrainer(cfg, make_task, 0, LocalPrior(prior), log=lambda m: None)
        assert len(second.replay) == 0
        second.load_state_dict(load_torch(tmp_path / f"{method}.pt"))
        assert second.samples == first.samples == 800 and len(second.replay) == len(first.replay) > 0
        assert np.array_equal(second.replay.data["obs"][:len(first.replay)], first.replay.data["obs"][:len(first.replay)])
        if method == "explore":
            assert second.explore.eps(second.samples) == pytest.approx(0.1 * (1 - 800 / 3000))
            assert second.explore.counts == first.explore.counts and second.explore.counts["explore/segments"] > 0
        else:
            assert second.regularize.delta(second.samples) == pytest.approx(0.01 * (1 - 800 / 3000))
        version = second.learner.version
        second.run(1000)
        assert second.samples == 1000 and second.learner.version > version  # updates go on at once: replay was kept
        assert len(second.replay) > len(first.replay)
