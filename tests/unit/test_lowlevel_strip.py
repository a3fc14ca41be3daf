"""``lsp eval lowlevel``'s extra views: starts at each clip's first frame, and the strip of pi_lo beside its
reference (MuJoCo offscreen rendering, or stick figures without OpenGL), on a few real clips."""
import matplotlib.image
import numpy as np
import torch

from lsp_core.lowlevel import evaluate
from lsp_core.lowlevel.strip import policy_strip

torch.set_num_threads(1)


def test_first_frame_starts_cover_every_clip_once_with_the_whole_clip_as_ceiling(small_store):
    cfg = evaluate.EvalConfig(split="all", tags=("walk", "run"))
    ev = evaluate.TrackingEvaluation(cfg, str(small_store.path), clip_store=small_store, first_frames=True,
                                     use_latents=False)
    for tag in ("walk", "run"):
        expected = sorted(c for c in small_store.ids() if small_store.info(c)["tag"] == tag)
        assert sorted(c for c, _ in ev.starts[tag]) == expected and {f for _, f in ev.starts[tag]} == {0}
    report = ev.run(evaluate.reference_controller)
    for tag in ("walk", "run"):
        frames = [small_store.info(c)["frames"] - 1 for c, _ in ev.starts[tag]]      # steps from frame 0 to the end
        assert report[tag]["ceiling_steps"] == np.mean(frames)
        assert report[tag]["episodes"] == len(frames) and 1 <= report[tag]["mean_steps"] <= np.mean(frames)


def test_strip_draws_the_controller_beside_its_reference_on_the_longest_clip(small_store, tmp_path):
    cfg = evaluate.EvalConfig(split="all")
    out = policy_strip(str(small_store.path), evaluate.reference_controller, tmp_path / "strip.png", cfg,
                       {"use_latents": False}, tag="walk", num_frames=4, width=96, height=96, label="reference ctl")
    walks = [c for c in small_store.ids() if small_store.info(c)["tag"] == "walk"]
    assert out["clip"] == max(walks, key=lambda c: small_store.info(c)["frames"])
    # the same controller from the same start, through the evaluation's own rollout, lasts as many steps
    ev = evaluate.TrackingEvaluation(evaluate.EvalConfig(split="all", tags=("walk",), starts_per_tag=1),
                                     str(small_store.path), clip_store=small_store, use_latents=False)
    env = ev.env
    ep = evaluate.rollout(env, evaluate.reference_controller, [(out["clip"], 0)] * env.n, 1000)
    assert out["steps"] == int(ep["steps"][0]) and out["terminated"] == (not bool(ep["clip_end"][0]))
    image = matplotlib.image.imread(out["png"])
    assert out["renderer"] in ("mujoco offscreen", "stick figures") and image.shape[0] > 100 and image.std() > 0.05


def test_watch_plays_the_same_episode_as_the_evaluation_and_renders_it(small_store, tmp_path):
    """``lsp render --lowlevel-run-dir``'s episode (lsp_core.lowlevel.watch.play) lasts as many steps as the
    evaluation's rollout from the same start; its frames are real images (skipped without OpenGL)."""
    import pytest

    from lsp_core.envs.render import Renderer, gl_available, save_frames
    from lsp_core.lowlevel.watch import longest_clip, play

    ev = evaluate.TrackingEvaluation(evaluate.EvalConfig(split="all", tags=("walk",), starts_per_tag=1),
                                     str(small_store.path), clip_store=small_store, use_latents=False)
    env = ev.env
    clip = longest_clip(env.task, "walk")
    ep = evaluate.rollout(env, evaluate.reference_controller, [(clip, 0)] * env.n, 1000)
    ok, why = gl_available()
    renderer = Renderer(env, width=64, height=48) if ok else None
    out = play(env, evaluate.reference_controller, (clip, 0), 1000, renderer, every=10)
    assert out["steps"] == int(ep["steps"][0]) and out["continued_steps"] == 0
    if not ok:
        pytest.skip(why)
    renderer.close()
    assert 2 <= len(out["frames"]) <= 1 + out["steps"] // 10          # the first frame, then every 10th step
    gif = save_frames(out["frames"], tmp_path / "pi_lo.gif")
    assert gif.stat().st_size > 1000 and np.std(out["frames"][0]) > 5


def test_eval_png_draws_the_policy_level_without_a_curve(tmp_path):
    """`lsp eval lowlevel` without --curve: the PNG still shows pi_lo's own figure beside the baselines."""
    row = {"walk": {"mean_steps": 30.0, "reward_per_step": 0.4, "ceiling_steps": 60.0}}
    base = {"reference_controller": row, "zero_action": {"walk": {"mean_steps": 10.0, "reward_per_step": 0.2}}}
    with_policy = {**base, "policy": {"walk": {"mean_steps": 45.0, "reward_per_step": 0.6}}, "eval": {"policy_version": 7}}
    a = evaluate.plot_curves(base, [], tmp_path / "none.jsonl", tmp_path / "a.png")
    b = evaluate.plot_curves(with_policy, [], tmp_path / "none.jsonl", tmp_path / "b.png")
    ia, ib = matplotlib.image.imread(a), matplotlib.image.imread(b)
    assert ia.shape == ib.shape and np.abs(ia - ib).sum() > 100      # the pi_lo line (and its legend entry) is drawn
