"""The paper's Sec. 4 re-enactment measure (``lsp eval lowlevel``): held-out latents against prior samples.

On real clips with the session's small VAE and Transformer prior (``tiny_models``), encoded into a run of
this test. What is checked against independent references:
- the prior is conditioned on the demonstration's own latents, and the prior-sample reference is the VAE's
  decoding of exactly the reported latents (decoded here again through ``VAE.decode_qpos``);
- pi_lo observes z_(t+k) of that sequence;
- with the dataset prior in its deterministic mode (continue from the nearest demonstration frame: the
  demonstration itself) the prior-sample arm reproduces the decoded-demonstration arm number for number;
- ``lsp eval lowlevel`` reports the keys, with the numbers of the same measure run here.
"""
import json
import shutil

import numpy as np
import pytest
import torch

from lsp_core.envs.reference import prepare_qpos
from lsp_core.lowlevel import evaluate, reenact
from lsp_core.models.dataset_prior import DatasetPrior
from lsp_core.runio import save_torch
from lsp_core.training.encode import encode_store
from services.actors.lowlevel import make_envs, obs_spec_from_env
from services.learner.service import make_vmpo

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def vae_run(tmp_path_factory, small_store, tiny_models):
    """A copy of the small VAE and prior with the store's latents encoded into it (`lsp encode`)."""
    run, vae, _ = tiny_models
    out = tmp_path_factory.mktemp("reenact_vae")
    for name in ("vae.pt", "prior.pt"):
        shutil.copy(run / name, out / name)
    encode_store(vae, small_store, out, progress=False)
    return out


def _policy_run(tmp_path, store, vae_run):
    """An untrained pi_lo saved as versions 0 and 1 (what `lsp eval lowlevel` reads)."""
    envs = make_envs("tracking", 2, 0, str(store.path), vae_run=str(vae_run))
    learner, _ = make_vmpo(obs_spec_from_env(envs), "cpu", {}, 0, seed=0)
    for version in (0, 1):
        learner.version = version
        save_torch(tmp_path / "checkpoints" / f"learner_{version:09d}.pt", learner.state_dict())
    return learner.policy.requires_grad_(False)


def test_prior_sample_arm_is_built_from_the_stated_latents(small_store, tiny_models, vae_run):
    _, vae, prior = tiny_models
    store = small_store.with_latents(vae_run)
    cfg = reenact.ReenactConfig(sequences=5, horizon_steps=30, context_frames=8, split="all")
    r = reenact.Reenactment(store, vae, prior, cfg, vae_run)
    k = store.latents_meta()["encoder_half_width"]
    c = cfg.context_frames
    env, starts = r.envs["prior_samples"]
    for j, (seg, (clip_id, frame)) in enumerate(zip(r.segments, starts)):
        demo = np.tanh(store.latents(seg["clip"])[0])
        first = seg["start"] - c + 1
        assert np.allclose(seg["sampled"][:c], demo[first:seg["start"] + 1], atol=1e-6)     # conditioned on the demo
        assert len(seg["sampled"]) == c + seg["horizon"] + k
        assert not np.allclose(seg["sampled"][c], demo[seg["start"] + 1], atol=1e-3)          # sampled, not replayed
        with torch.no_grad():
            qpos = vae.decode_qpos(torch.as_tensor(seg["sampled"], dtype=torch.float32)[None],
                                   torch.as_tensor(seg["start_xy"], dtype=torch.float32)[None])[0].double().numpy()
        ref = env.task.clip(clip_id)
        assert np.allclose(ref.qpos, prepare_qpos(qpos), atol=1e-4) and frame == c - 1
        env.start_episode(j, clip_id, frame)
        assert np.allclose(env.observe()["latent"][j], seg["sampled"][frame + k], atol=1e-5)   # pi_lo sees z_(t+k)
        assert np.allclose(env.buf.qpos[j], ref.qpos[frame])                                    # starts on the decoded state
    held, held_starts = r.envs["heldout"]
    seg = r.segments[0]
    held.start_episode(0, *held_starts[0])
    assert np.allclose(held.buf.qpos[0], prepare_qpos(store.qpos(seg["clip"]))[seg["start"]])   # the demonstration itself
    report = r.run(evaluate.reference_controller)
    for arm in ("heldout", "heldout_decoded", "prior_samples"):
        row = report[arm]
        assert row["episodes"] == 5 and 1 <= row["mean_steps"] <= row["horizon_steps"] <= 30
        assert 0.0 < row["reward_per_step"] <= 1.45


def test_dataset_prior_continuing_the_demonstration_reproduces_the_decoded_demonstration(small_store, tiny_models,
                                                                                         vae_run, tmp_path):
    """Deterministic dataset prior on the same clips: its 'samples' are the demonstration's own continuation, so
    both arms re-enact the same latents against the same decoded states: equal numbers (a known value)."""
    _, vae, _ = tiny_models
    store = small_store.with_latents(vae_run)
    k = store.latents_meta()["encoder_half_width"]
    horizon = 12
    cfg = reenact.ReenactConfig(sequences=4, horizon_steps=horizon, context_frames=8, split="all", temperature=0.0,
                                min_steps=horizon + k)                   # every sequence ends inside its clip
    dataset = DatasetPrior([np.tanh(store.latents(i)[0]) for i in store.ids()])
    r = reenact.Reenactment(store, vae, dataset, cfg, vae_run)
    for seg in r.segments:
        assert np.array_equal(seg["sampled"].astype(np.float32), seg["demo"].astype(np.float32))
    policy = _policy_run(tmp_path, small_store, vae_run)
    for controller in (evaluate.reference_controller, evaluate.policy_controller(policy)):
        report = r.run(controller)
        assert report["prior_samples"] == report["heldout_decoded"]
        assert report["heldout"]["horizon_steps"] == horizon


def test_eval_lowlevel_reports_the_reenactment_keys(tmp_path, small_store, vae_run):
    from services.cli.main import main

    policy = _policy_run(tmp_path, small_store, vae_run)
    out = tmp_path / "report.json"
    argv = ["eval", "lowlevel", "--run-dir", str(tmp_path), "--data", str(small_store.path), "--split", "all",
            "--starts-per-tag", "1", "--tags", "walk", "--max-steps", "10", "--vae-run-dir", str(vae_run),
            "--reenact-sequences", "3", "--reenact-horizon", "15", "--reenact-context", "8", "--out", str(out)]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    for key in ("reenact_heldout", "reenact_prior_samples", "reenact_heldout_decoded"):
        assert {"reward_per_step", "mean_steps", "episodes"} <= set(report[key]) and report[key]["episodes"] == 3
    assert report["reenact"]["prior_run"] == str(vae_run.resolve())
    cfg = reenact.ReenactConfig(sequences=3, horizon_steps=15, context_frames=8, split="all")
    store = small_store.with_latents(vae_run)
    from lsp_core.models.prior import load_prior
    from lsp_core.models.vae import load_vae

    mine = reenact.Reenactment(store, load_vae(vae_run), load_prior(vae_run), cfg, vae_run).run(
        evaluate.policy_controller(policy))
    assert report["reenact_heldout"] == pytest.approx(mine["heldout"])
    assert report["reenact_prior_samples"] == pytest.approx(mine["prior_samples"])
    assert report["reenact"]["prior_over_heldout_reward"] == pytest.approx(
        mine["prior_samples"]["reward_per_step"] / mine["heldout"]["reward_per_step"])
