"""Model predictive control with a latent space prior (App. "Planning with latent space priors", Alg. 1).

Every ``interval`` steps: take the recent latents as context, sample ``candidates`` sequences of ``horizon``
latents from the prior with high variance (mixture logits / 9, component std x 3), decode each into a
root X/Y path, score it by the best reward reached along it (GoToSphere: -distance to the goal) and
follow the best plan's first ``interval`` latents. Success: the character comes within the task's
``reach_m`` of the goal (the task ends the episode); the paper reports 68% within 500 and 90% within
1000 steps over 50 goals with the physics low level.

Context (Alg. 1: z <- q(states)): on the kinematic low level the executed latents are the encodings of the
states they produced, so its latent window is used as is; on the physics low level the last frames' qpos
become App. A features (:func:`lsp_core.body.features.qpos_to_features_torch`) and the VAE encoder's tanh(mu)
of them is the context. Decoded root paths start from the character's real root X/Y and heading.

Which plan latent drives which step (:func:`plan_latent_offset`): the newest context latent is that of the
current frame t, so the plan's j-th latent z'_j (1-based) is the latent of frame t + j. The kinematic low level
executes the latent of the next frame: step t + s follows z'_(s+1) (Alg. 1's z*_t, offset 0). pi_lo is trained on
z_(t+k) (Sec. 2.3: "we provide the latent state z_{t+k} to the skill policy at time step t", k the encoder's half
width), so the physics low level at step t + s gets z'_(s+k), the latent planned for the frame k ahead:
offset k - 1 (0-based index s + k - 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lsp_core.body import features as feats
from lsp_core.highlevel.kinematic_lowlevel import decoder_half_width, rollout_root_paths
from lsp_core.runio import save_png


@dataclass(frozen=True)
class PlanConfig:
    """App. "Planning" values."""

    candidates: int = 1024  # "sampling 1024 candidate sequences"
    horizon: int = 64  # "of length 64"
    interval: int = 4  # "re-plan every 4 environment steps"
    temperature: float = 3.0  # "standard deviation of mixture components by 3"
    mixture_temperature: float = 9.0  # "scale the logits of the mixture distribution by a factor of 9" (flatter)
    context: int = 8  # recent latents conditioning the prior
    max_steps: int = 1000  # "time limit of 1000 steps (30s)"
    # step s after a re-plan follows plan latent s + offset (0-based); None: derived from the low level
    # (:func:`plan_latent_offset`: 0 kinematic, k - 1 for pi_lo trained on z_(t+k))
    latent_offset: int | None = None

    def __post_init__(self) -> None:
        for name in ("candidates", "horizon", "interval", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlanConfig.{name} must be >= 1, got {getattr(self, name)}")
        check_offset(self, 0 if self.latent_offset is None else self.latent_offset)


def check_offset(cfg: PlanConfig, offset: int) -> int:
    """``offset`` if it is >= 0 and the plan holds ``interval + offset`` latents, else a ValueError naming all three."""
    if offset < 0:
        raise ValueError(f"PlanConfig.latent_offset must be >= 0, got {offset}")
    if cfg.interval + offset > cfg.horizon:
        raise ValueError(f"PlanConfig.interval {cfg.interval} + latent offset {offset} exceeds horizon {cfg.horizon}")
    return offset


def plan_latent_offset(task, vae) -> int:
    """0-based index of the plan latent that the low level needs at the step right after a re-plan (module docstring).

    Kinematic low level: 0 (it executes z'_1, the next frame's latent). Physics low level (a task with
    ``recent_qpos``): k - 1 with k = the VAE encoder's half width (Sec. 2.3: pi_lo at step t sees z_(t+k); the tracking
    env reads the same k from the latents' meta.json and refuses another)."""
    if hasattr(task, "recent_qpos"):
        return max(vae.cfg.encoder_half_width - 1, 0)
    return 0


def planned_latent(plan: np.ndarray, steps_since_plan: int, offset: int) -> np.ndarray:
    """The latents [n, D] that drive the low level ``steps_since_plan`` steps after the re-plan that gave ``plan`` [n,h,D]."""
    return plan[:, steps_since_plan + offset]


def best_plan(paths: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Score candidate root paths [n,N,h,2] against goals [n,2] by their best reward (-distance) -> (index [n], score [n])."""
    dist = (paths - goal[:, None, None]).norm(dim=-1)  # [n,N,h]
    score = (-dist).amax(dim=-1)  # best reward reached along each candidate
    best = score.argmax(dim=-1)
    return best, score.gather(1, best[:, None])[:, 0]


@torch.no_grad()
def encode_recent_states(vae, qpos: np.ndarray) -> torch.Tensor:
    """Recent states qpos [n,T,63] -> their latents tanh(mu) [n,T,D] under the VAE encoder (Alg. 1: q(states))."""
    features = feats.qpos_to_features_torch(torch.as_tensor(qpos, dtype=torch.float64)).float()
    mu, _ = vae.encode(features)
    return torch.tanh(mu)


def planning_state(task, vae, context: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """(latent window [n,W,D] that the decoder continues, root X/Y [n,2], heading [n]) of a GoToSphere task.

    Physics tasks (``recent_qpos``): W = max(context, decoder look-back) latents of the last frames, encoded
    with the encoder's half width of extra frames before them; kinematic tasks: the character's latent window.
    """
    if hasattr(task, "recent_qpos"):
        window = max(context, decoder_half_width(vae) + 2)
        frames = min(task.history_frames, window + vae.cfg.encoder_half_width)
        latents = encode_recent_states(vae, task.recent_qpos(frames))
        return latents[:, -min(window, frames):], task.xy, task.yaw
    return task.low.history, task.xy, task.yaw


class MPCPlanner:
    """Plans for every env of a GoToSphere task (kinematic or physics) at once;
    ``plan(task) -> (latents [n,h,D], paths [n,N,h,2])``."""

    def __init__(self, vae, prior_source, cfg: PlanConfig = PlanConfig(), seed: int = 0) -> None:
        self.vae, self.prior, self.cfg = vae, prior_source, cfg
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def plan(self, task) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.cfg
        n, big = task.n, cfg.candidates
        history, xy, yaw = planning_state(task, self.vae, cfg.context)  # [n,W,D], [n,2], [n]
        context = history[:, history.shape[1] - min(cfg.context, history.shape[1]):].numpy()
        rep = np.repeat(context, big, axis=0)
        z = torch.as_tensor(self.prior.sample(rep, cfg.horizon, cfg.temperature, cfg.mixture_temperature))
        paths = rollout_root_paths(self.vae, history.repeat_interleave(big, 0), z,
                                   np.repeat(xy, big, 0), np.repeat(yaw, big, 0)).reshape(n, big, cfg.horizon, 2)
        best, _ = best_plan(paths, torch.as_tensor(task.goals[:, 0], dtype=torch.float32))
        chosen = z.reshape(n, big, cfg.horizon, -1)[torch.arange(n), best]
        return chosen.numpy(), paths.numpy()


class UniformLatents:
    """The no-planning baseline: latents uniform in [-1, 1]^D, drawn afresh for every step (the high level's
    warm-up actions, App. C.4), through :func:`run_planning` so that goals, time limit and metrics are MPC's.
    ``plan(task) -> (latents [n, interval + offset, D], None)``."""

    def __init__(self, vae, cfg: PlanConfig = PlanConfig(), seed: int = 0) -> None:
        self.vae, self.cfg = vae, cfg
        self.rng = np.random.default_rng(seed)

    def plan(self, task) -> tuple[np.ndarray, None]:
        return self.rng.uniform(-1.0, 1.0, size=(task.n, self.cfg.horizon, task.latent_dim)).astype(np.float32), None


def run_planning(task, planner: MPCPlanner, seeds, log=None, keep_paths: bool = False) -> dict:
    """One episode per env (fixed seeds): success within 500 and within ``max_steps`` steps, mean steps to success,
    mean closest distance to the goal reached (m; GoToSphere tasks report ``distance_m``)."""
    cfg = planner.cfg
    offset = check_offset(cfg, plan_latent_offset(task, planner.vae) if cfg.latent_offset is None else cfg.latent_offset)
    task.reset(seeds)
    n = task.n
    success_step = np.full(n, -1)
    alive = np.ones(n, bool)
    closest = np.linalg.norm(task.xy - task.goals[:, 0], axis=1)  # m, over the episode
    trace = {"xy": [task.xy.copy()], "goals": task.goals[:, 0].copy(), "first_paths": None, "first_choice": None}
    plan = None
    for step in range(cfg.max_steps):
        if step % cfg.interval == 0:
            plan, paths = planner.plan(task)
            if keep_paths and trace["first_paths"] is None:
                trace["first_paths"], trace["first_choice"] = paths[:, :64], plan
        z = planned_latent(plan, step % cfg.interval, offset)
        _, _, term, trunc, info = task.step(z)
        newly = term & alive
        success_step[newly] = step + 1
        closest = np.where(alive, np.minimum(closest, info["distance_m"]), closest)
        alive &= ~(term | trunc)
        trace["xy"].append(np.where(alive[:, None], task.xy, np.nan))
        if log is not None and (step + 1) % 100 == 0:
            log(f"planning step {step + 1}: {int((success_step > 0).sum())}/{n} goals reached")
        if not alive.any():
            break
    reached = success_step > 0
    result = {"goals": n, "success_500": float((reached & (success_step <= 500)).mean()),
              f"success_{cfg.max_steps}": float(reached.mean()),
              "mean_steps_to_success": float(success_step[reached].mean()) if reached.any() else None,
              "mean_closest_distance_m": float(closest.mean()), "latent_offset": offset}
    return (result, trace) if keep_paths else result


def plot_planning(trace: dict, path) -> Path:
    """PNG of the first goal's episode: the first re-plan's candidate paths (grey), the character's path, the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    paths = trace["first_paths"][0]
    for cand in paths[:64]:
        ax.plot(cand[:, 0], cand[:, 1], color="0.8", lw=0.5)
    xy = np.array(trace["xy"])[:, 0]
    ax.plot(xy[:, 0], xy[:, 1], color="tab:orange", label="character (goal 1)")
    goal = trace["goals"][0]
    ax.scatter([goal[0]], [goal[1]], color="tab:blue", s=60, label="goal")
    ax.scatter([0], [0], color="k", s=20)
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title("MPC with the prior (grey: first candidates)")
    return save_png(fig, path)
