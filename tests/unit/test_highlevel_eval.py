"""The prior log-probability of the latents a high-level policy emits (paper App. "Coverage of Demonstration Data",
at small scale): the evaluation records each episode's executed latents, the prior scores them, and
``lsp eval highlevel`` reports it for the first and the final checkpoint of each run, one table row per run."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lsp_core.highlevel import harness
from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
from lsp_core.highlevel.sac import TanhGaussianPolicy
from services import cli

torch.set_num_threads(1)


def test_evaluate_records_the_executed_latents_of_each_episode(tiny_models):
    _, vae, _ = tiny_models
    cfg = harness.preset("tiny", method="none", eval_episodes=3)
    task = make_kinematic_task("gototargets", vae, 3, area_m=4.0, max_steps=12)
    torch.manual_seed(0)
    policy = TanhGaussianPolicy(task.obs_dim, task.latent_dim, 16, 2)
    latents: list = []
    result = harness.evaluate(policy, task, cfg, latents_out=latents)
    assert len(latents) == 3 and all(z.shape == (12, task.latent_dim) for z in latents)  # no early ends: 12 steps each
    obs = task.reset([harness.EVAL_SEED_BASE + i for i in range(3)])
    first = policy.act(torch.as_tensor(obs), deterministic=True).numpy()
    assert np.allclose(np.stack([z[0] for z in latents]), first, atol=1e-6)  # plain SAC executes tanh(mean) at once
    assert harness.evaluate(policy, task, cfg) == result                       # recording changes nothing


def test_prior_log_prob_ranks_prior_samples_above_uniform_latents(tiny_models):
    """Sequences the prior itself generates score higher under it than uniform random latents of the same length;
    each sequence counts once whatever its length (the mean of per-sequence means)."""
    _, _, prior = tiny_models
    gen = torch.Generator().manual_seed(0)
    samples = prior.sample(torch.zeros(4, 1, prior.latent_dim), 20, generator=gen).numpy()
    uniform = np.random.default_rng(0).uniform(-0.99, 0.99, size=(4, 20, prior.latent_dim)).astype(np.float32)
    from_prior = harness.prior_log_prob(prior, list(samples))
    random = harness.prior_log_prob(prior, list(uniform))
    assert from_prior["prior_log_prob"] > random["prior_log_prob"] + 10, (from_prior, random)
    short, long = uniform[0, :5], uniform[1]
    mixed = harness.prior_log_prob(prior, [short, long])
    each = [float(prior.log_prob(torch.as_tensor(s)[None]).mean()) for s in (short, long)]
    assert mixed["prior_log_prob"] == pytest.approx(np.mean(each), rel=1e-5) and mixed["prior_log_prob_sequences"] == 2
    with pytest.raises(ValueError, match="at least one"):
        harness.prior_log_prob(prior, [])


def _sac_run(tmp_path, vae_run, method: str):
    """A run directory as `lsp up --algo sac` leaves it: learner checkpoints (version 0 and a later one, written by
    the learner's own factory and checkpoint code) and the launch file naming the VAE run and the method."""
    from services.actors.highlevel import obs_spec
    from services.launch.highlevel import LAUNCH_FILE
    from services.learner.sac import make_sac
    from services.learner.service import Checkpoints

    run = tmp_path / method
    algo, _ = make_sac(obs_spec(str(vae_run), "gototargets"), "tiny", {"method": method, "hidden": 16}, 10, seed=1)
    checkpoints = Checkpoints(run / "checkpoints", 3)
    checkpoints.save(algo.state_dict(), 0)
    with torch.no_grad():  # a "trained" policy: a different deterministic action than version 0's
        algo.learner.policy.trunk.output.bias[: algo.learner.act_dim] += 0.8
    algo.learner.version = 7
    checkpoints.save(algo.state_dict(), 7)
    (run / LAUNCH_FILE).write_text(json.dumps({"vae_run": str(vae_run), "task": "gototargets", "preset": "tiny",
                                               "method": method}))
    (run / "metrics.jsonl").write_text("")
    return run


def test_eval_highlevel_reports_the_prior_log_prob_per_run(tiny_models, tmp_path, capsys):
    vae_run, vae, prior = tiny_models
    runs = [_sac_run(tmp_path, vae_run, method) for method in ("none", "explore")]
    code = cli.main(["eval", "highlevel", "--run-dir", str(runs[0]), "--run-dir", str(runs[1]), "--episodes", "1",
                     "--json"])
    out = capsys.readouterr().out
    result = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and "method | final return | mean log pi_0" in out
    first, final = result["runs"][0]["checkpoints"][0], result["runs"][0]["checkpoints"][-1]
    assert (first["version"], final["version"]) == (0, 7) and result["runs"][0]["final_prior_log_prob"] == final[
        "prior_log_prob"]
    # the same number from the final policy's episodes, evaluated and scored here in-process
    from services.cli.commands.highlevel_eval import policy_from_checkpoint
    from lsp_core.runio import load_torch

    policy, _, _, _ = policy_from_checkpoint(load_torch(runs[0] / "checkpoints" / final["checkpoint"]))
    cfg = harness.preset("tiny", method="none", eval_episodes=1)
    task = make_kinematic_task("gototargets", vae, 1, **cfg.task_settings("gototargets"))
    latents: list = []
    harness.evaluate(policy, task, cfg, latents_out=latents)
    assert final["prior_log_prob"] == pytest.approx(harness.prior_log_prob(prior, latents)["prior_log_prob"], rel=1e-5)
    assert first["prior_log_prob"] != pytest.approx(final["prior_log_prob"])  # the policies emit different latents
