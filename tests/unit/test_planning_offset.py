"""Which planned latent reaches the low level at which step (App. "Planning", Alg. 1; Sec. 2.3).

The prior is the dataset prior (:class:`~lsp_core.models.dataset_prior.DatasetPrior`) over one clip of known
latents: frame f of the clip has the latent L[f] = -0.9 + 0.009 f in every dimension, so any latent tells which
frame it is. A plan drawn from it is a run of consecutive frames L[f0], L[f0 + 1], ... : the plan's j-th latent
(1-based) is the one planned for j frames after the re-plan. pi_lo is trained on z_(t+k) (Sec. 2.3), so on the
physics low level step s after a re-plan must receive the latent planned for s + k frames ahead, L[f0 + s + k - 1];
the kinematic character executes the next frame's latent, L[f0 + s].
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lsp_core.envs import BatchEnv, make_config
from lsp_core.highlevel.integrations import LocalPrior
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.physics_tasks import PhysicsTask
from lsp_core.highlevel.planning import MPCPlanner, PlanConfig, plan_latent_offset, run_planning
from lsp_core.models.dataset_prior import DatasetPrior
from lsp_core.models.vae import VAE, VAEConfig

torch.set_num_threads(1)
FRAMES, D = 200, 32


def known_latents() -> np.ndarray:
    return np.repeat((-0.9 + 0.009 * np.arange(FRAMES))[:, None], D, axis=1).astype(np.float32)


def frame_of(z: np.ndarray) -> np.ndarray:
    """The clip frame of latents [..., D] (all dims equal by construction)."""
    assert np.allclose(z, z[..., :1], atol=1e-6)
    return np.rint((z[..., 0] + 0.9) / 0.009).astype(int)


class RecordingPlanner(MPCPlanner):
    """The real planner; keeps every plan it returns."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.plans: list[np.ndarray] = []

    def plan(self, task):
        chosen, paths = super().plan(task)
        self.plans.append(chosen.copy())
        return chosen, paths


class RecordingPhysicsTask(PhysicsTask):
    """The real physics task; keeps the latents that reach pi_lo."""

    fed: list

    def lowlevel_actions(self, z):
        self.fed.append(np.array(z, copy=True))
        return super().lowlevel_actions(z)


@pytest.fixture(scope="module")
def pi_lo():
    from services.learner.service import ObsSpec, make_vmpo

    spec = ObsSpec(218 + D + 2, 218 + D + 2 + 15, 56, ("appendages", "body_quaternions", "center_of_mass",
                                                      "joints_velocity", "termination"))
    learner, _ = make_vmpo(spec, "tiny", {}, 0, seed=3)
    return learner.policy.eval().requires_grad_(False)


def _check(planner, fed, interval, offset):
    assert len(planner.plans) == len(fed) // interval
    for r, plan in enumerate(planner.plans):
        f0 = frame_of(plan[:, 0])                                 # frame planned for one step ahead
        assert (frame_of(plan) == f0[:, None] + np.arange(plan.shape[1])).all()  # consecutive frames
        for s in range(interval):
            assert (frame_of(fed[r * interval + s]) == f0 + s + offset).all(), (r, s)


def test_physics_planning_feeds_pi_lo_the_latent_planned_k_frames_ahead(pi_lo):
    vae = VAE(VAEConfig(num_res_blocks=2)).eval()            # encoder half width k = (3 // 2) * (2 + 2) = 4
    assert vae.cfg.encoder_half_width == 4
    task = RecordingPhysicsTask(BatchEnv(make_config("gotosphere", max_steps=100), 2, 0), pi_lo)
    task.fed = []
    assert plan_latent_offset(task, vae) == 3                 # step s gets plan index s + 3 = frame s + 4 ahead
    interval = 4
    planner = RecordingPlanner(vae, LocalPrior(DatasetPrior([known_latents()]), 0),
                               PlanConfig(candidates=4, horizon=12, interval=interval, max_steps=12))
    result = run_planning(task, planner, [5, 6])
    assert result["latent_offset"] == 3 and len(task.fed) == 12
    _check(planner, task.fed, interval, 4 - 1)


def test_kinematic_planning_executes_the_next_frames_latent():
    vae = VAE(VAEConfig(num_res_blocks=2)).eval()

    task = make_kinematic_task("gotosphere", vae, 2, max_steps=8)
    fed = []
    step = task.step

    def recording_step(z):
        fed.append(np.array(z, copy=True))
        return step(z)

    task.step = recording_step
    assert plan_latent_offset(task, vae) == 0
    planner = RecordingPlanner(vae, LocalPrior(DatasetPrior([known_latents()]), 0),
                               PlanConfig(candidates=4, horizon=8, interval=4, max_steps=8))
    assert run_planning(task, planner, [1, 2])["latent_offset"] == 0
    _check(planner, fed, 4, 0)


def test_an_offset_the_plan_cannot_hold_is_refused(pi_lo):
    vae = VAE(VAEConfig()).eval()                             # k = 6: offset 5
    task = RecordingPhysicsTask(BatchEnv(make_config("gotosphere", max_steps=10), 1, 0), pi_lo)
    planner = MPCPlanner(vae, LocalPrior(DatasetPrior([known_latents()]), 0),
                         PlanConfig(candidates=2, horizon=8, interval=4, max_steps=4))
    with pytest.raises(ValueError, match="interval 4 \\+ latent offset 5 exceeds horizon 8"):
        run_planning(task, planner, [0])
