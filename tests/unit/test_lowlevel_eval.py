"""``lsp eval lowlevel`` and the cpu preset's warm start on a few real clips (physical humanoid, MuJoCo).

The baselines are measured in each test: zero action, the open-loop reference controller and the
untrained pi_lo on the same fixed starts. The long end-to-end check (warm start + V-MPO through the
bus, resumed) is slow and runs with LSP_SLOW=1.
"""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from lsp_core.lowlevel import evaluate
from lsp_core.lowlevel.warmstart import WarmStartConfig, discounted_returns, warm_start
from lsp_core.runio import save_torch
from services.actors.lowlevel import make_envs, obs_spec_from_env
from services.learner.service import make_vmpo

torch.set_num_threads(1)
CONTROLLERS = ("zero_action", "reference_controller", "untrained", "policy")
FIELDS = ("mean_steps", "median_steps", "reward_per_step", "clip_end_fraction")


def test_discounted_returns_match_hand_computed_values():
    r = np.array([[[1.0]], [[2.0]], [[3.0]]])                  # T=3, n=1, K=1
    no = np.zeros((3, 1), bool)
    term = no.copy()
    term[1] = True                                           # terminates after step 1: G_1 = 2, G_0 = 1 + 0.5 * 2
    g = discounted_returns(r, term, no, 0.5)
    assert np.allclose(g[:2, 0, 0], [2.0, 2.0]) and np.isclose(g[2, 0, 0], 3.0 + 0.5 * 3.0 / 0.5)
    trunc = no.copy()
    trunc[0] = True                                          # cut at step 0: the future continues at r_0
    assert np.isclose(discounted_returns(r, no, trunc, 0.5)[0, 0, 0], 1.0 / 0.5)


def test_fixed_starts_are_seeded_and_inside_each_clip(small_store):
    ev = evaluate.TrackingEvaluation(evaluate.EvalConfig(split="all", starts_per_tag=6, tags=("walk", "run")),
                                     str(small_store.path), clip_store=small_store, use_latents=False)
    again = evaluate.TrackingEvaluation(evaluate.EvalConfig(split="all", starts_per_tag=6, tags=("walk", "run")),
                                        str(small_store.path), clip_store=small_store, use_latents=False)
    assert ev.starts == again.starts and set(ev.starts) == {"walk", "run"}
    for tag, starts in ev.starts.items():
        for clip, frame in starts:
            assert small_store.info(clip)["tag"] == tag
            assert 0 <= frame <= small_store.info(clip)["frames"] - 1 - 10      # Tracking.min_steps
    # the reference action is the activation of the reference pose one frame ahead (hand-indexed here)
    env = ev.env
    clip, frame = ev.starts["walk"][0]
    env.start_episode(0, clip, frame)
    ref = env.task.clip(clip)
    assert np.allclose(env.task.reference_action(rows=[0])[0], ref.activation[frame + 1])


def _tiny_run(tmp_path, small_store, warm_cfg):
    """A run directory as `lsp train lowlevel --preset cpu` leaves it after the warm start (no V-MPO)."""
    envs = make_envs("tracking", 16, 0, str(small_store.path), use_latents=False)
    learner, _ = make_vmpo(obs_spec_from_env(envs), "cpu", {}, 0, seed=0)
    save_torch(tmp_path / "checkpoints" / "learner_000000000.pt", learner.state_dict())
    stats = warm_start(learner, envs, warm_cfg)
    learner.version = 1
    save_torch(tmp_path / "checkpoints" / "learner_000000001.pt", learner.state_dict())
    return stats


def test_eval_lowlevel_reports_every_controller_and_the_warm_start_beats_the_untrained_policy(tmp_path, small_store):
    """The short learning check: behaviour cloning on noisy reference-controller states (about a minute) tracks
    held-out-style starts far longer than zero action and the untrained pi_lo, measured on the same starts."""
    stats = _tiny_run(tmp_path, small_store, WarmStartConfig(envs=16, samples=4000, steps=250, batch_size=128))
    assert stats["warmstart/bc_mse"] < 2.0            # sum over 56 actions; the untrained policy's is ~27
    out = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "services.cli", "eval", "lowlevel", "--run-dir", str(tmp_path), "--data",
           str(small_store.path), "--split", "all", "--starts-per-tag", "12", "--tags", "walk,run", "--latents", "no",
           "--out", str(out), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert json.loads(out.read_text())["eval"]["policy_version"] == 1
    for name in CONTROLLERS:
        assert set(report[name]) == {"walk", "run", "all"}
        for tag, row in report[name].items():
            assert all(np.isfinite(row[f]) for f in FIELDS) and 0.0 <= row["clip_end_fraction"] <= 1.0
            assert row["mean_steps"] <= row["ceiling_steps"] + 1e-9     # no episode outlasts its clip
            assert row["episodes"] == (24 if tag == "all" else 12)
    walk = {name: report[name]["walk"] for name in CONTROLLERS}
    # behaviour measured here: the open-loop reference controller survives far longer than zero action
    assert walk["reference_controller"]["mean_steps"] >= 2.5 * walk["zero_action"]["mean_steps"]
    assert walk["reference_controller"]["reward_per_step"] > walk["zero_action"]["reward_per_step"]
    # the warm-started pi_lo ("policy": the newest checkpoint) beats zero action and the untrained pi_lo clearly
    assert walk["policy"]["mean_steps"] >= 2.0 * max(walk["zero_action"]["mean_steps"], walk["untrained"]["mean_steps"])
    assert np.isclose(report["policy_vs_reference"]["walk"]["steps_ratio"],
                      walk["policy"]["mean_steps"] / walk["reference_controller"]["mean_steps"])
    assert (tmp_path / "plots" / "eval_lowlevel.png").stat().st_size > 0


def test_eval_lowlevel_names_a_run_without_checkpoints(tmp_path, small_store):
    cmd = [sys.executable, "-m", "services.cli", "eval", "lowlevel", "--run-dir", str(tmp_path), "--data",
           str(small_store.path), "--latents", "no"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "no low-level checkpoint" in done.stderr


@pytest.mark.slow
def test_train_lowlevel_cpu_preset_end_to_end_and_resumes(tmp_path, small_store):
    """`lsp train lowlevel --preset cpu` (warm start, then V-MPO over the bus), twice on one run dir; then
    `lsp eval lowlevel`: the trained pi_lo beats zero action and the untrained pi_lo on the same starts."""
    run = tmp_path / "run"
    base = [sys.executable, "-m", "services.cli", "train", "lowlevel", "--preset", "cpu", "--run-dir", str(run),
            "--data", str(small_store.path), "--latents", "no", "--actors", "1", "--warmstart-samples", "6000",
            "--warmstart-steps", "300", "--json"]
    first = subprocess.run(base + ["--minutes", "3"], capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-2000:]
    v1 = json.loads(first.stdout.strip().splitlines()[-1])["final_version"]
    second = subprocess.run(base + ["--minutes", "1.5"], capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr[-2000:]
    assert json.loads(second.stdout.strip().splitlines()[-1])["final_version"] > v1 > 1
    done = subprocess.run([sys.executable, "-m", "services.cli", "eval", "lowlevel", "--run-dir", str(run), "--data",
                           str(small_store.path), "--split", "all", "--starts-per-tag", "16", "--tags", "walk",
                           "--latents", "no", "--curve", "--json"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    walk = {k: v["walk"] for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items() if k in CONTROLLERS}
    assert walk["policy"]["mean_steps"] >= 2.0 * max(walk["zero_action"]["mean_steps"], walk["untrained"]["mean_steps"])


def test_learner_reuse_takes_that_many_updates_per_batch(tmp_path):
    from services.launch.lowlevel_runs import TRACKING_DIMS, synthetic_unroll
    from services.learner.service import LearnerConfig, LearnerCore, ObsSpec

    d = TRACKING_DIMS
    spec = ObsSpec(d["obs_policy_dim"], d["obs_policy_dim"] + d["extra_dim"], d["act_dim"],
                   tuple(f"r{i}" for i in range(d["terms"])))
    with pytest.raises(ValueError, match="reuse"):
        LearnerConfig(preset="tiny", reuse=0)
    core = LearnerCore(LearnerConfig(preset="tiny", reuse=3), spec, tmp_path)
    core.ingest([{**synthetic_unroll(16, seed=0), "actor_id": 0, "policy_version": 0}])   # tiny: 16 per batch
    before = {k: v.clone() for k, v in core.algo.policy.state_dict().items()}
    assert core.train_once() is not None and core.algo.version == 3 and core.counts["updates"] == 3
    assert core.train_once() is None                                                     # the batch was used up
    assert any(not torch.equal(before[k], v) for k, v in core.algo.policy.state_dict().items())
