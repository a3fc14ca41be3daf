"""BatchEnv mechanics (docs/envs.md): bad input, auto-reset, no recompilation, Gymnasium wrapper, CLI, rendering."""
from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import lsp_core.envs  # noqa: F401  (registers the lsp/... ids)
from lsp_core.envs import GYM_IDS, BatchEnv, make_config


def test_wrong_action_shape_names_the_task_and_leaves_envs_usable():
    env = BatchEnv("gototargets", 3, seed=0)
    env.reset()
    before = env.qpos
    with pytest.raises(ValueError, match=r"gototargets: actions must have shape \(3, 56\)"):
        env.step(np.zeros((3, 55)))
    with pytest.raises(ValueError, match="gototargets"):
        env.step(np.zeros(56))
    np.testing.assert_array_equal(env.qpos, before)
    env.step(np.zeros((3, 56)))
    assert not np.array_equal(env.qpos, before)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_name_the_env_index(bad):
    env = BatchEnv("gaps", 3, seed=0)
    env.reset()
    actions = np.zeros((3, 56))
    actions[2, 7] = bad
    before = env.qpos
    with pytest.raises(ValueError, match=r"gaps: env 2 action 7 \(lfemurrz\)"):
        env.step(actions)
    np.testing.assert_array_equal(env.qpos, before)
    actions[2, 7] = 0.0
    obs, *_ = env.step(actions)
    assert all(np.isfinite(v).all() for v in obs.values())


def test_bad_configs_are_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="unknown task 'walk'"):
        BatchEnv("walk", 1)
    with pytest.raises(ValueError, match="no field"):
        BatchEnv("gaps", 1, gap_size=3)
    with pytest.raises(ValueError, match="StairsConfig.num_stairs"):
        make_config("stairs", num_stairs=3)
    with pytest.raises(ValueError, match="TrackingConfig.store"):
        make_config("tracking")
    with pytest.raises(ValueError, match="n must be >= 1"):
        BatchEnv("gaps", 0)


def test_time_limit_truncates_and_auto_resets_without_recompiling():
    env = BatchEnv("gototargets", 2, seed=0, max_steps=3)
    env.reset()
    models = list(env.models)
    actions = np.zeros((2, 56))
    for _ in range(2):
        _, _, terminated, truncated, info = env.step(actions)
        assert not truncated.any() and "final_obs" not in info
    obs, _, terminated, truncated, info = env.step(actions)
    assert truncated.all() and not terminated.any()
    assert info["episode_step"].tolist() == [3.0, 3.0] and env.episode_step.tolist() == [0, 0]
    assert not np.allclose(info["final_obs"]["proprio"], obs["proprio"])  # the returned obs is the new episode's
    np.testing.assert_allclose(env.root_pos[:, :2], 0.0, atol=1e-9)  # back at the start
    assert all(a is b for a, b in zip(models, env.models))  # same compiled models, only arrays rewritten


def test_physics_state_accessors_are_copies():
    env = BatchEnv("stairs", 2, seed=0)
    env.reset()
    assert env.qpos.shape == (2, 63) and env.qvel.shape == (2, 62) and env.root_pos.shape == (2, 3)
    np.testing.assert_allclose(env.heading, 0.0, atol=1e-9)
    env.qpos[:] = 5.0
    assert not np.allclose(env.qpos, 5.0)
    with pytest.raises(ValueError, match=r"set_state\(1\) needs qpos \[63\]"):
        env.set_state(1, np.zeros(10))
    with pytest.raises(ValueError, match=r"set_state\(0\): qpos and qvel must be finite"):
        env.set_state(0, np.full(63, np.nan))


def test_gym_ids_registered_and_env_passes_the_checker():
    from gymnasium.utils.env_checker import check_env

    assert set(GYM_IDS) <= set(gym.registry)
    env = gym.make("lsp/Gaps-v0", max_steps=5)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    first = obs["gaps"].copy()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and "platforms_reached" in info
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs["gaps"], first)


def test_gym_episode_end_returns_the_last_observation():
    env = gym.make("lsp/GoToSphere-v0", max_steps=2)
    env.reset(seed=0)
    env.step(np.zeros(56, np.float32))
    obs, _, terminated, truncated, _ = env.step(np.zeros(56, np.float32))
    assert truncated and not terminated
    batch = env.unwrapped.batch_env
    assert batch.episode_step[0] == 0  # the batch env has already started the next episode...
    assert not np.allclose(obs["proprio"], batch.observe()["proprio"][0])  # ...but the caller sees the last one


def test_bench_env_cli_prints_one_json_object(capsys):
    from services.cli import main

    assert main(["bench", "env", "--task", "gototargets", "--n", "2", "--seconds", "0.4", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(result) >= {"task", "n", "env_steps_per_s", "raw_control_steps_per_s", "ratio", "reset_ms"}
    assert result["task"] == "gototargets" and result["n"] == 2
    assert result["env_steps_per_s"] > 0 and result["raw_control_steps_per_s"] > 0 and result["reset_ms"] > 0


def test_render_writes_a_png_strip_or_skips_without_gl(tmp_path):
    """In a fresh process (MuJoCo picks its GL backend at import, so this test's process may not render)."""
    import subprocess
    import sys

    out = tmp_path / "strip.png"
    cmd = [sys.executable, "-m", "services.cli", "render", "--task", "butterflies", "--out", str(out), "--steps", "6",
           "--every", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0, proc.stderr
    if "skipped" in proc.stdout:
        assert not out.exists()
        pytest.skip(proc.stdout.strip())
    import matplotlib.image

    image = matplotlib.image.imread(out)
    assert image.shape[0] == 240 and image.shape[1] == 320 * 4  # 4 frames: the start and steps 0, 2, 4
    assert image[..., :3].std() > 0.01  # not a blank image


def test_render_policy_checkpoint_drives_the_env(tmp_path):
    """A low-level policy checkpoint ({"arch", "params"}) is fed proprio + latent (zeros here) + offset."""
    import torch

    from lsp_core.models.d2rl import GaussianPolicy
    from lsp_core.runio import save_torch
    from services.cli.commands.sim import _load_policy

    torch.manual_seed(0)
    policy = GaussianPolicy(218 + 32 + 2, 56, hidden=16, layers=2)
    path = tmp_path / "policy.pt"
    save_torch(path, {"policy": {"arch": policy.arch(), "params": policy.state_dict()}})
    act = _load_policy(str(path))
    env = BatchEnv("gototargets", 2, seed=0)
    obs = env.reset()
    actions = act(obs)
    x = torch.from_numpy(np.concatenate([obs["proprio"], np.zeros((2, 32), np.float32), obs["ref_offset_xy"]], axis=1))
    with torch.no_grad():
        expected = policy(x)[0].clamp(-1, 1).numpy()
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    env.step(actions)
    with pytest.raises(SystemExit, match="no such checkpoint"):
        _load_policy(str(tmp_path / "missing.pt"))


def test_unstable_simulation_truncates_that_env_only():
    env = BatchEnv("gototargets", 2, seed=0)
    env.reset()
    env.datas[1].qvel[:] = 1e12  # MuJoCo will flag and reset this one
    _, reward, terminated, truncated, info = env.step(np.zeros((2, 56)))
    assert info["physics_unstable"].tolist() == [0.0, 1.0]
    assert truncated.tolist() == [False, True] and not terminated.any() and reward[1] == 0.0
    np.testing.assert_allclose(env.root_pos[1], env.task.start_qpos[:3], atol=1e-9)  # a proper task reset
    _, _, _, truncated, info = env.step(np.zeros((2, 56)))
    assert not truncated.any() and not info["physics_unstable"].any()
    env.datas[0].qvel[:] = np.nan  # a second blow-up, in the other env, is seen too
    _, _, _, truncated, info = env.step(np.zeros((2, 56)))
    assert info["physics_unstable"].tolist() == [1.0, 0.0] and truncated.tolist() == [True, False]
    env.datas[1].qvel[:] = 1e12  # the same env again
    _, _, _, truncated, info = env.step(np.zeros((2, 56)))
    assert info["physics_unstable"].tolist() == [0.0, 1.0]


def test_demo_step_runs_every_transfer_task(tmp_path):
    """Short episodes without rendering (the render test covers frames, in a fresh process)."""
    import argparse

    from services.cli.commands.sim import DEMO_STEPS, TASKS

    (_, _, demo), = DEMO_STEPS
    summary = demo(argparse.Namespace(store=None, env_demo_steps=3, env_demo_render=False), tmp_path)
    assert summary["tracking"] == "skipped: no clip store"
    for task in TASKS[1:]:
        assert summary[task]["steps"] == 3 and f"{task}_png" not in summary


def test_save_frames_formats_and_bad_suffix(tmp_path, monkeypatch):
    from PIL import Image

    from lsp_core.envs import render

    frames = [np.full((12, 16, 3), 40 * k, np.uint8) for k in range(5)]
    strip = render.save_frames(frames, tmp_path / "s.png", strip_frames=3)
    assert Image.open(strip).size == (16 * 3, 12)
    gif = Image.open(render.save_frames(frames, tmp_path / "a.gif"))
    assert gif.n_frames == 5
    with pytest.raises(ValueError, match="use .png"):
        render.save_frames(frames, tmp_path / "x.avi")
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    with pytest.raises(render.RenderUnavailable, match="needs ffmpeg"):
        render.save_frames(frames, tmp_path / "v.mp4")
