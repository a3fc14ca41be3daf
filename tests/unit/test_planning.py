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


@pytest.mark.slow
def test_planning_gets_closer_than_random_latents(tiny_models):
    """A learning check, behind LSP_SLOW=1: on the session fixture's short fit (80 VAE, 150 prior updates) at the
    element-mean balance, MPC and uniformly random latents tie (mean closest distance 0.892 vs 0.891 m; with 200 VAE
    and 300 prior updates 0.900 vs 0.900), as the summed KL tied before (0.878 vs 0.876), so the direction is no
    larger than the spread there (docs/results.md). The planner's own rules are checked without learning by the
    hand-worked tests of this file (best_plan, ScriptedWalk)."""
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


class ScriptedWalk:
    """A GoToSphere world with known answers: env i walks along +x at ``speed_m[i]`` m per step from the origin
    whatever latent it gets, towards goal ``goals_m[i]``; it terminates while within ``reach_m`` of the goal and is
    truncated at ``max_steps``. It keeps walking after it terminated (what run_planning must ignore)."""

    def __init__(self, goals_m, speed_m, window: int, latent_dim: int, reach_m: float = 0.5, max_steps: int = 700):
        self.goals_xy = np.asarray(goals_m, float)
        self.speed_m, self.reach_m, self.max_steps = np.asarray(speed_m, float), reach_m, max_steps
        self.n = len(self.goals_xy)
        self.low = type("Window", (), {"history": torch.zeros(self.n, window, latent_dim)})()
        self.latents = []

    def reset(self, seeds):
        assert len(seeds) == self.n
        self.steps, self.latents = 0, []
        self.goals = self.goals_xy[:, None].copy()
        self.xy, self.yaw = np.zeros((self.n, 2)), np.zeros(self.n)

    def step(self, z):
        self.latents.append(np.array(z))
        self.steps += 1
        self.xy = np.stack([self.steps * self.speed_m, np.zeros(self.n)], axis=1)
        distance = np.linalg.norm(self.xy - self.goals_xy, axis=1)
        term = distance < self.reach_m
        trunc = np.full(self.n, self.steps >= self.max_steps)
        return None, -distance, term, trunc, {"distance_m": distance}


def test_run_planning_counts_successes_before_and_after_step_500(tiny_models):
    """Known answers on :class:`ScriptedWalk` (0.05 m per step, reach 0.5 m, 700 steps):
    env 0, goal 10.02 m ahead: within 0.5 m after 191 steps (0.47 m); env 1, goal 30.02 m ahead: after 591 steps
    (0.47 m), past step 500; env 2, goal 3 m behind: never, closest at the start (3 m); env 3, goal (5, 1): passes
    it at 1 m. So success_500 = 1/4, success_700 = 2/4, mean steps to success (191 + 591) / 2 = 391, mean closest
    distance (0.47 + 0.47 + 3 + 1) / 4 = 1.235 m (env 0 walks on to 0.02 m after it succeeded, which must not count)."""
    from lsp_core.highlevel.kinematic_lowlevel import decoder_half_width
    from lsp_core.highlevel.planning import run_planning

    _, vae, prior = tiny_models
    task = ScriptedWalk([[10.02, 0.0], [30.02, 0.0], [-3.0, 0.0], [5.0, 1.0]], [0.05] * 4, decoder_half_width(vae) + 2,
                        vae.latent_dim)
    planner = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=4, horizon=4, interval=4, max_steps=700))
    result = run_planning(task, planner, [1, 2, 3, 4])
    assert result["goals"] == 4 and result["success_500"] == 0.25 and result["success_700"] == 0.5
    assert result["mean_steps_to_success"] == pytest.approx(391.0)
    assert result["mean_closest_distance_m"] == pytest.approx(1.235, abs=1e-6)
    assert task.steps == 700 and len(task.latents) == 700 and task.latents[0].shape == (4, vae.latent_dim)
    assert np.abs(np.array(task.latents)).max() <= 1.0  # the executed latents are the prior's (tanh-squashed) plans


def test_run_planning_on_the_kinematic_task_reports_the_closest_point_of_its_trace(tiny_models):
    """On the real kinematic task the reported closest distance is at most the minimum over the trace of the
    character's positions (recomputed here; the trace omits each episode's final step, which run_planning also
    scores), and the trace starts on the 1 m circle of goals."""
    from lsp_core.highlevel.planning import run_planning

    _, vae, prior = tiny_models
    task = make_kinematic_task("gotosphere", vae, 3, radius_m=1.0, max_steps=40)
    planner = MPCPlanner(vae, LocalPrior(prior, 0), PlanConfig(candidates=32, horizon=16, max_steps=40))
    result, trace = run_planning(task, planner, [21, 22, 23], keep_paths=True)
    xy = np.array(trace["xy"])                                   # [steps + 1, n, 2], NaN after an episode ended
    distance = np.linalg.norm(xy - trace["goals"][None], axis=-1)
    assert distance[0] == pytest.approx(np.ones(3), abs=1e-6)
    assert result["goals"] == 3 and result["mean_closest_distance_m"] <= np.nanmin(distance, axis=0).mean() + 1e-6
    assert np.nanmin(distance, axis=0).mean() < 1.0            # the character moved towards its goals at some point
