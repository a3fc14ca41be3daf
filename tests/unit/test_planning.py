"""MPC with the prior (App. "Planning"): scoring by the best reward along a path (hand-computed), and
planning gets closer to goals than the same character under uniform random latents."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.integrations import LocalPrior
from lsp_core.highlevel.planning import MPCPlanner, PlanConfig, best_plan

torch.set_num_threads(1)


def test_plan_config_defaults_are_the_papers():
    cfg = PlanConfig()
    assert (cfg.candidates, cfg.horizon, cfg.interval, cfg.temperature, cfg.mixture_temperature, cfg.max_steps) == (
        1024, 64, 4, 3.0, 9.0, 1000)
    with pytest.raises(ValueError, match="interval"):
        PlanConfig(horizon=2, interval=4)


def test_best_plan_scores_the_best_reward_reached_along_a_path():
    """Goal (1, 0). Path A passes (1, 0.1) then leaves (best -0.1); path B ends at (0.5, 0) (best -0.5)."""
    paths = torch.tensor([[[[0.0, 0.1], [1.0, 0.1], [3.0, 0.0]], [[0.1, 0.0], [0.3, 0.0], [0.5, 0.0]]]])
    best, score = best_plan(paths, torch.tensor([[1.0, 0.0]]))
    assert int(best[0]) == 0 and float(score[0]) == pytest.approx(-0.1)


def test_planning_gets_closer_than_random_latents(tiny_models):
    _, vae, prior = tiny_models
    seeds, steps = [11, 12, 13, 14], 60
    task = make_kinematic_task("gotosphere", vae, 4, radius_m=1.5, max_steps=steps)
    planner = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=64, horizon=16, interval=4, max_steps=steps))
    angles = np.array([-0.9, -0.4, 0.4, 0.9])  # goals ahead-left/right: reachable by bending the walk
    goals = 1.5 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    task.reset(seeds)
    task.goals[:] = goals[:, None]
    best_mpc = np.linalg.norm(task.low.xy - task.goals[:, 0], axis=1)
    for t in range(steps):
        if t % 4 == 0:
            plan, _ = planner.plan(task)
        task.step(plan[:, t % 4])
        best_mpc = np.minimum(best_mpc, np.linalg.norm(task.low.xy - task.goals[:, 0], axis=1))
    rng = np.random.default_rng(0)
    task.reset(seeds)
    task.goals[:] = goals[:, None]
    best_random = np.linalg.norm(task.low.xy - task.goals[:, 0], axis=1)
    for _ in range(steps):
        task.step(rng.uniform(-1, 1, size=(4, 32)).astype(np.float32))
        best_random = np.minimum(best_random, np.linalg.norm(task.low.xy - task.goals[:, 0], axis=1))
    assert best_mpc.mean() < best_random.mean() and (best_mpc <= best_random + 0.01).sum() >= 3, (best_mpc, best_random)


def test_run_planning_reports_successes_and_closest_distance(tiny_models):
    """run_planning on the kinematic task: goals reached count as successes (closer than reach_m), and the
    closest distance over each episode never exceeds the start distance (the circle's radius)."""
    from lsp_core.highlevel.planning import run_planning

    _, vae, prior = tiny_models
    task = make_kinematic_task("gotosphere", vae, 3, radius_m=1.0, max_steps=40)
    planner = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=32, horizon=16, max_steps=40))
    result = run_planning(task, planner, [21, 22, 23])
    assert result["goals"] == 3 and 0 <= result["success_40"] <= 1 and result["success_500"] == result["success_40"]
    assert 0 <= result["mean_closest_distance_m"] <= 1.0 + 1e-6
    if result["success_40"] == 1.0:
        assert result["mean_closest_distance_m"] < task.cfg.reach_m
