"""`lsp compare` (App. C.4 protocol): summary numbers hand-computed, a short real run of the command
(JSON keyed by method with mean_return, PNG written), and the paper's central claim as a slow check."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lsp_core.highlevel.compare import late_return, summarise
from services import cli

torch.set_num_threads(1)


def test_summarise_hand_computed():
    curves = {"a": [[{"samples": 0, "mean_return": 0.0}, {"samples": 10, "mean_return": 2.0}],
                    [{"samples": 0, "mean_return": 1.0}, {"samples": 10, "mean_return": 4.0}]]}
    row = summarise(curves)["a"]
    assert row["mean_return"] == 3.0 and row["std_return"] == 1.0 and row["auc_return"] == 1.75 and row["samples"] == 10


def test_late_return_is_the_mean_over_the_second_half_of_the_curve():
    run = [{"samples": s, "mean_return": r} for s, r in ((0, 9.0), (10, 1.0), (20, 2.0), (30, 4.0), (40, 6.0))]
    assert late_return(run) == 5.0                         # the points past 20 of 40 samples: 4 and 6
    curves = {"none": [run, [{**p, "mean_return": 0.0} for p in run]], "explore": [run, run]}
    summary = summarise(curves)
    assert summary["none"]["seed_late"] == [5.0, 0.0] and summary["explore"]["late_vs_none"]["per_seed"] == [0.0, 5.0]


def test_summarise_pairs_each_method_with_none_by_seed():
    curves = {"none": [[{"samples": 10, "mean_return": r}] for r in (1.0, 2.0, 3.0)],
              "explore": [[{"samples": 10, "mean_return": r}] for r in (2.0, 4.0, 6.0)]}
    summary = summarise(curves)
    assert "vs_none" not in summary["none"]
    assert summary["explore"]["vs_none"]["per_seed"] == [1.0, 2.0, 3.0] and summary["explore"]["vs_none"]["mean"] == 2.0
    assert "train_vs_none" not in summary["explore"]  # these curves carry no training reward
    trained = {m: [[{**p, "train/reward_per_sample": p["mean_return"] / 100} for p in run] for run in runs]
               for m, runs in curves.items()}
    row = summarise(trained)["explore"]
    assert row["seed_train_reward"] == [0.02, 0.04, 0.06]
    assert row["train_vs_none"]["per_seed"] == pytest.approx([0.01, 0.02, 0.03])


def test_paired_difference_hand_computed():
    """Differences 1, 2, 3: mean 2, sd 1, 95% t-interval 2 +- t_{0.975, 2} / sqrt(3) = 2 +- 4.3027 / 1.7321
    = [-0.484, 4.484] (not significant); differences 1, 1.1, 0.9, 1, 1: the interval excludes 0."""
    from lsp_core.highlevel.compare import describe_difference, paired_difference

    diff = paired_difference([2.0, 4.0, 6.0], [1.0, 2.0, 3.0])
    assert diff["mean"] == 2.0 and diff["seeds"] == 3
    assert diff["t_interval"] == pytest.approx([2 - 2.4842, 2 + 2.4842], abs=1e-3) and not diff["significant"]
    low, high = diff["bootstrap_interval"]
    assert 1.0 <= low < 2.0 < high <= 3.0  # resampled means of {1, 2, 3} lie in [1, 3]
    sure = paired_difference([1.0, 1.1, 0.9, 1.0, 1.0], [0.0] * 5)
    assert sure["significant"] and sure["t_interval"][0] > 0.8
    worse = paired_difference([0.0] * 5, [1.0, 1.1, 0.9, 1.0, 1.0])
    assert worse["significant"] and worse["t_interval"][1] < -0.8
    one = paired_difference([1.0], [0.0])
    assert one["t_interval"] is None and not one["significant"] and "no interval" in describe_difference("a", "b", one)
    assert "not significant" in describe_difference("explore", "none", diff)
    with pytest.raises(ValueError, match="equal-length"):
        paired_difference([1.0, 2.0], [1.0])


def test_compare_command_short_run(tiny_models, tmp_path, capsys):
    run = tiny_models[0]
    code = cli.main(["compare", "--vae-run-dir", str(run), "--task", "gototargets", "--methods", "none,explore",
                     "--seeds", "1", "--samples", "2100", "--eval-episodes", "5", "--run-dir", str(tmp_path), "--json"])
    assert code == 0
    printed = capsys.readouterr().out
    last = json.loads(printed.strip().splitlines()[-1])
    assert set(last) >= {"none", "explore"} and all(np.isfinite(last[m]["mean_return"]) for m in ("none", "explore"))
    assert last["_budget"]["samples_per_run"] == 2100 and last["_budget"]["seeds"] == [0]
    assert last["_low_level"] == "kinematic" and "budget per method: 1 seeds x 2100 samples" in printed
    assert last["explore"]["vs_none"]["per_seed"] == [last["explore"]["seed_returns"][0] - last["none"]["seed_returns"][0]]
    assert (tmp_path / "plots" / "compare_gototargets.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "curves.json").read_text())
    assert saved["curves"]["explore"][0][-1]["explore/prior_steps"] > 0
    assert len(last["explore"]["train_vs_none"]["per_seed"]) == 1 and last["none"]["seed_train_reward"][0] >= 0
    stored = json.loads((tmp_path / "runs" / "explore" / "seed_0.json").read_text())
    assert stored["curve"] == saved["curves"]["explore"][0]
    # run again: both (method, seed) runs are read back instead of trained, with the same summary
    assert cli.main(["compare", "--vae-run-dir", str(run), "--task", "gototargets", "--methods", "none,explore",
                     "--seeds", "1", "--samples", "2100", "--eval-episodes", "5", "--run-dir", str(tmp_path), "--json"]) == 0
    again = capsys.readouterr().out
    assert again.count("reusing") == 2 and json.loads(again.strip().splitlines()[-1])["explore"] == last["explore"]


def test_compare_refuses_unknown_method_and_missing_prior(tiny_models, tmp_path):
    with pytest.raises(ValueError, match="method 'bogus'"):
        cli.main(["compare", "--vae-run-dir", str(tiny_models[0]), "--methods", "bogus", "--seeds", "1", "--samples", "10",
                  "--run-dir", str(tmp_path)])
    with pytest.raises(ValueError, match="LSTM prior"):
        cli.main(["compare", "--vae-run-dir", str(tiny_models[0]), "--methods", "explore-lstm", "--seeds", "1",
                  "--samples", "10", "--run-dir", str(tmp_path)])


@pytest.mark.slow
def test_explore_beats_no_prior_over_three_seeds(tiny_models, tmp_path, capsys):
    """The paper's central claim at a CPU budget: z-prior Explore's mean return exceeds no prior's.

    Not a CI gate, and expected to fail at this budget: on tiny VAE + prior models trained by the documented tiny
    commands, 30k samples per run (kinematic GoToTargets, tiny preset), Explore came out below no prior in the
    means and on the paired seeds, and no short setting was found where Explore's effect exceeds the seed spread
    (docs/results.md, "Explore and Options vs no prior, re-measured"). `lsp compare` prints the paired
    difference with its interval; this check asks only for the direction of the means."""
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

    seen = {}  # reward summed outside the trainer, per task object (the training task is built first)

    def make_task(n):
        task = make_kinematic_task("gototargets", vae, n, area_m=4.0, max_steps=50)
        step, key = task.step, len(seen)
        seen[key] = 0.0

        def counted(z):
            out = step(z)
            seen[key] += float(out[1].sum())
            return out
        task.step = counted
        return task

    for method in ("explore", "regularize"):
        cfg = harness.HighLevelConfig(**{**base.__dict__, "method": method, "sac": sac})
        start = len(seen)
        first = harness.HighLevelTrainer(cfg, make_task, 0, LocalPrior(prior), log=lambda m: None)
        first.run(800)
        assert first.train_reward == pytest.approx(seen[start])  # the training task's reward, counted outside
        save_torch(tmp_path / f"{method}.pt", first.state_dict())
        second = harness.HighLevelTrainer(cfg, make_task, 0, LocalPrior(prior), log=lambda m: None)
        assert len(second.replay) == 0
        second.load_state_dict(load_torch(tmp_path / f"{method}.pt"))
        assert second.samples == first.samples == 800 and len(second.replay) == len(first.replay) > 0
        assert second.train_reward == first.train_reward
        assert np.array_equal(second.replay.data["obs"][:len(first.replay)], first.replay.data["obs"][:len(first.replay)])
        if method == "explore":
            assert second.explore.eps(second.samples) == pytest.approx(0.1 * (1 - 800 / 1500))   # over half the budget
            assert second.explore.counts == first.explore.counts and second.explore.counts["explore/segments"] > 0
        else:
            assert second.regularize.delta(second.samples) == pytest.approx(0.01 * (1 - 800 / 3000))
        version = second.learner.version
        second.run(1000)
        assert second.samples == 1000 and second.learner.version > version  # updates go on at once: replay was kept
        assert len(second.replay) > len(first.replay)
