"""The physics low level in the transfer harness and in planning (Sec. 3, App. "Planning"): a frozen V-MPO pi_lo (a real
version-0 learner checkpoint) steps the MuJoCo humanoid for the high-level latent; SAC on raw actions;
`lsp compare --low-level physics`; MPC on physics GoToSphere with the VAE-encoded recent states."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lsp_core.highlevel import harness
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.physics_tasks import make_physics_task
from lsp_core.lowlevel.policy import load_frozen_lowlevel
from lsp_core.models.vae import VAE, VAEConfig
from services import cli

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def lowlevel_run(tmp_path_factory):
    """A low-level run directory as `lsp learner --algo vmpo` leaves it: checkpoints/learner_000000000.pt
    (the tiny preset's untrained policy), written by the learner's own factory and checkpoint code."""
    from services.learner.service import Checkpoints, ObsSpec, make_vmpo

    run = tmp_path_factory.mktemp("lowlevel")
    spec = ObsSpec(218 + 32 + 2, 218 + 32 + 2 + 15, 56, ("appendages", "body_quaternions", "center_of_mass",
                                                        "joints_velocity", "termination"))
    learner, _ = make_vmpo(spec, "tiny", {}, 0, seed=3)
    Checkpoints(run / "checkpoints", 3).save(learner.state_dict(), learner.version)
    return run


@pytest.fixture(scope="module")
def pi_lo(lowlevel_run):
    policy, version = load_frozen_lowlevel(lowlevel_run)
    assert version == 0
    return policy


def _rollout(task, seeds, zs):
    task.reset(seeds)
    for z in zs:
        obs, *_ = task.step(z)
    return obs, task.env.qpos


def test_physics_task_shapes_and_fixed_seed_reproducibility(pi_lo):
    task = make_physics_task("gototargets", 3, pi_lo)
    assert (task.n, task.latent_dim, task.obs_dim) == (3, 32, 4 + 218) and not task.raw_actions
    obs = task.reset([5, 6, 7])
    assert obs.shape == (3, 222) and obs.dtype == np.float32
    goals = task.goals.copy()
    obs2 = task.reset([5, 6, 7])
    assert np.array_equal(goals, task.goals) and np.array_equal(obs, obs2)
    task.reset([8, 6, 7])
    assert not np.allclose(goals[0], task.goals[0]) and np.allclose(goals[1:], task.goals[1:])
    zs = np.random.default_rng(0).uniform(-1, 1, (8, 3, 32)).astype(np.float32)
    first, second = _rollout(task, [5, 6, 7], zs), _rollout(task, [5, 6, 7], zs)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    obs, reward, term, trunc, info = task.step(zs[0])
    assert reward.shape == term.shape == trunc.shape == (3,) and info["final_obs"].shape == (3, 222)
    # the observation's task part is the goal relative to the torso (heading frame) and its end the proprioception
    assert np.allclose(obs[:, 4:], task.env.observe()["proprio"]) and np.allclose(obs[:, :4], task.env.observe()["targets"])


def test_latent_reaches_pi_lo_mean(pi_lo):
    """The executed action is pi_lo's mean for [proprio, z, 0, 0] (built here by hand), and other latents move
    the humanoid differently."""
    task = make_physics_task("gotosphere", 2, pi_lo)
    task.reset([1, 2])
    z = np.full((2, 32), 0.7, np.float32)
    proprio = task.env.observe()["proprio"]
    task.step(z)
    with torch.no_grad():
        mean, _ = pi_lo(torch.as_tensor(np.concatenate([proprio, z, np.zeros((2, 2), np.float32)], axis=1)))
    assert np.allclose(task.last_actions, mean.clamp(-1, 1).numpy(), atol=1e-6)
    assert np.allclose(task.env.datas[0].ctrl, task.last_actions[0], atol=1e-6)
    _, qpos_a = _rollout(task, [1, 2], [z] * 10)
    _, qpos_b = _rollout(task, [1, 2], [-z] * 10)
    assert np.abs(qpos_a[:, 7:] - qpos_b[:, 7:]).max() > 0.05  # joint angles differ after 0.3 s


def test_raw_actions_reach_mujoco_and_bad_input_is_named():
    task = make_physics_task("gaps", 2, None)
    assert task.raw_actions and task.latent_dim == 56 and task.obs_dim == 3 + 218
    task.reset([0, 1])
    a = np.random.default_rng(1).uniform(-1.5, 1.5, (2, 56)).astype(np.float32)
    task.step(a)
    assert np.allclose(task.env.datas[1].ctrl, np.clip(a[1], -1, 1), atol=1e-6)
    with pytest.raises(ValueError, match=r"raw actions must have shape \(2, 56\)"):
        task.step(np.zeros((2, 32)))
    with pytest.raises(ValueError, match="NaN"):
        task.step(np.full((2, 56), np.nan))
    with pytest.raises(ValueError, match="reset needs 2 seeds"):
        task.reset([0])
    with pytest.raises(ValueError, match="no physics transfer task 'tracking'"):
        make_physics_task("tracking", 1)


def test_raw_method_needs_the_physics_task_without_pi_lo(pi_lo):
    cfg = harness.preset("tiny", method="raw", total_samples=10, num_envs=1, eval_episodes=1)
    vae = VAE(VAEConfig(channels=8, num_res_blocks=1))
    with pytest.raises(ValueError, match="method 'raw' .* needs the physics low level"):
        harness.HighLevelTrainer(cfg, lambda n: make_kinematic_task("gototargets", vae, n), log=lambda m: None)
    with pytest.raises(ValueError, match="takes only method 'raw', not 'none'"):
        harness.HighLevelTrainer(harness.preset("tiny", method="none", total_samples=10, num_envs=1, eval_episodes=1),
                                 lambda n: make_physics_task("gototargets", n, None), log=lambda m: None)


def test_compare_physics_none_and_raw_end_to_end(lowlevel_run, tmp_path, capsys):
    code = cli.main(["compare", "--low-level", "physics", "--lowlevel-run-dir", str(lowlevel_run), "--task", "gototargets",
                     "--methods", "none,raw", "--seeds", "1", "--samples", "2150", "--eval-episodes", "3",
                     "--episode-steps", "40", "--run-dir", str(tmp_path), "--json"])
    assert code == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last) >= {"none", "raw"} and all(np.isfinite(last[m]["mean_return"]) for m in ("none", "raw"))
    # the last curve point is the final policy even when the budget is not a multiple of eval_every (358)
    assert last["none"]["samples"] == last["raw"]["samples"] == 2150
    assert (tmp_path / "plots" / "compare_gototargets.png").stat().st_size > 1000
    # without --lowlevel-run-dir the physics low level is the shipped bundle's pi_lo
    import argparse

    from services.cli.commands.bundles import DEFAULT_BUNDLE
    from services.cli.commands.transfer import _load_lowlevel

    args = argparse.Namespace(low_level="physics", lowlevel_run_dir=None)
    policy, latent_dim = _load_lowlevel(args)
    assert args.lowlevel_run_dir == str(DEFAULT_BUNDLE) and latent_dim == 32


def test_physics_planning_starts_paths_at_the_character(tiny_models, lowlevel_run, pi_lo, tmp_path, capsys):
    from lsp_core.highlevel.integrations import LocalPrior
    from lsp_core.highlevel.planning import MPCPlanner, PlanConfig, planning_state

    run, vae, prior = tiny_models
    task = make_physics_task("gotosphere", 2, pi_lo)
    planner = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=8, horizon=8, max_steps=20))
    task.reset([3, 4])
    for _ in range(6):
        task.step(np.random.default_rng(0).uniform(-1, 1, (2, 32)))
    history, xy, yaw = planning_state(task, vae, 8)
    assert history.shape[0] == 2 and history.shape[2] == 32 and history.abs().max() < 1
    assert np.allclose(xy, task.env.qpos[:, :2], atol=1e-6)
    plan, paths = planner.plan(task)
    assert plan.shape == (2, 8, 32) and paths.shape == (2, 8, 8, 2)
    # one 0.03 s step from the real root position (decoded speeds stay below 10 m/s)
    assert np.linalg.norm(paths[:, :, 0] - xy[:, None], axis=-1).max() < 0.3
    code = cli.main(["plan", "--vae-run-dir", str(run), "--low-level", "physics", "--lowlevel-run-dir", str(lowlevel_run),
                     "--goals", "2", "--candidates", "8", "--horizon", "8", "--max-steps", "12", "--run-dir", str(tmp_path),
                     "--random-baseline", "--json"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and last["low_level"] == "physics" and last["goals"] == 2
    assert last["latent_offset"] == vae.cfg.encoder_half_width - 1  # pi_lo is trained on z_(t+k) (Sec. 2.3)
    assert (tmp_path / "plots" / "planning.png").stat().st_size > 1000
    # the command's numbers are those of MPC with this pi_lo on the same fixed goals, run here in-process
    from lsp_core.highlevel.planning import run_planning

    again_task = make_physics_task("gotosphere", 2, pi_lo, max_steps=12)
    again = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=8, horizon=8, max_steps=12,
                                                             latent_offset=last["latent_offset"]))
    expected, trace = run_planning(again_task, again, [2_000_000, 2_000_001], keep_paths=True)
    for key in ("success_500", "success_12", "mean_closest_distance_m"):
        assert last[key] == pytest.approx(expected[key], abs=1e-9), key
    # baseline from the same episodes: the start distance (goals 4 m away) and the humanoid did move under pi_lo
    xy = np.array(trace["xy"])
    start = np.linalg.norm(xy[0] - trace["goals"], axis=-1)
    assert start == pytest.approx(np.full(2, 4.0), abs=0.1)
    assert last["mean_closest_distance_m"] <= start.mean() + 1e-6
    assert np.nanmax(np.linalg.norm(xy - xy[:1], axis=-1)) > 1e-3
    # the uniformly random latents of --random-baseline: the same goals and metrics, latents drawn with seed 0
    from lsp_core.highlevel.planning import UniformLatents

    random_task = make_physics_task("gotosphere", 2, pi_lo, max_steps=12)
    random_expected = run_planning(random_task, UniformLatents(vae, again.cfg, 0), [2_000_000, 2_000_001])
    for key in ("success_500", "success_12", "mean_closest_distance_m"):
        assert last["random_latents"][key] == pytest.approx(random_expected[key], abs=1e-9), key
    assert last["closest_distance_vs_random"] == pytest.approx(
        last["mean_closest_distance_m"] / last["random_latents"]["mean_closest_distance_m"])


def test_uniform_latents_baseline_goes_through_the_planning_metrics(tiny_models):
    """Known answers of the scripted walk (it ignores its latents; see test_planning): the baseline reports
    exactly the scripted outcome, and the latents it executed are fresh uniform draws in [-1, 1]."""
    from lsp_core.highlevel.planning import PlanConfig, UniformLatents, run_planning
    from test_planning import ScriptedWalk

    _, vae, _ = tiny_models
    task = ScriptedWalk([[10.02, 0.0], [30.02, 0.0], [-3.0, 0.0], [5.0, 1.0]], [0.05] * 4, 4, vae.latent_dim)
    task.latent_dim = vae.latent_dim
    result = run_planning(task, UniformLatents(vae, PlanConfig(candidates=4, horizon=4, interval=4, max_steps=700)),
                          [1, 2, 3, 4])
    assert result["success_500"] == 0.25 and result["success_700"] == 0.5
    assert result["mean_closest_distance_m"] == pytest.approx(1.235, abs=1e-6)
    z = np.array(task.latents)                                      # [700, 4, D]
    assert np.abs(z).max() <= 1.0 and abs(z.mean()) < 0.01 and abs(z.std() - 1 / np.sqrt(3)) < 0.01
    assert not np.allclose(z[0], z[1])                              # a fresh draw every step
