"""The single env (n = 1, what ``gym.make("lsp/...-v0")`` wraps) against the batched path and MuJoCo's own arrays.

For every task: env 0 of a 2-env batch, seeded like a lone env (``seed_env``), gets the same actions as
``BatchEnv(task, 1)``; observations, rewards, flags and infos must be bit-identical step by step,
through time-limit truncations, terminations and auto-resets, while env 1 does something else. The
batch buffers must hold exactly MuJoCo's arrays after every step (the one [n, F] buffer that the
observation code reads), and the ``--gym`` benchmark prints the documented JSON keys.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import lsp_core.envs  # noqa: F401  (registers the lsp/... ids)
from lsp_core.envs import GYM_IDS, BatchEnv, robot

TASKS = sorted(GYM_IDS.values())


def _task_kwargs(task: str, request) -> dict:
    if task != "tracking":
        return {}
    store = request.getfixturevalue("small_store")
    return {"store": str(store.path), "split": "all", "use_latents": False}


def _assert_identical(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys {sorted(set(a) ^ set(b))}"
        for k in a:
            _assert_identical(a[k], b[k], f"{where}/{k}")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
    assert a.tobytes() == b.tobytes(), f"{where}: max |diff| {np.max(np.abs(a.astype(float) - b.astype(float)))}"


def _row0(x):
    return {k: _row0(v) for k, v in x.items()} if isinstance(x, dict) else np.asarray(x)[:1]


def _assert_buffers_are_mujocos(env: BatchEnv) -> None:
    buf = env.buf
    for i, d in enumerate(env.datas):
        for key in ("qpos", "qvel", "act", "sensordata", "xpos", "xmat") + (("xquat", "subtree_com") if env._kin else ()):
            np.testing.assert_array_equal(getattr(buf, key)[i], getattr(d, key), err_msg=f"{env.name} env {i} {key}")


@pytest.mark.parametrize("task", TASKS)
def test_single_env_matches_row_zero_of_a_batch_bit_for_bit(task, request):
    kwargs = dict(_task_kwargs(task, request), max_steps=9)
    single = BatchEnv(task, 1, seed=3, **kwargs)
    batch = BatchEnv(task, 2, seed=99, **kwargs)
    batch.seed_env(0, 3)
    _assert_identical(single.reset(), _row0(batch.reset()), f"{task} reset")
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(24):
        actions = rng.uniform(-1.2, 1.2, (2, 56))                 # out of range on purpose: MuJoCo clips
        if t in (5, 6, 7):
            actions[0] = 1.0                                      # a hard kick: falls, touches, terminations
        got = single.step(actions[:1])
        want = batch.step(actions)
        if not (got[2][0] or got[3][0]):
            want[4].pop("final_obs", None)                        # present when only env 1 ended
        for name, a, b in zip(("obs", "reward", "terminated", "truncated", "info"), got, want):
            _assert_identical(a, _row0(b), f"{task} step {t} {name}")
        ended += int(got[2][0] or got[3][0])
        _assert_buffers_are_mujocos(single)
        _assert_buffers_are_mujocos(batch)
    assert ended >= 2                                             # resets inside step were exercised
    _assert_identical(single.qpos, batch.qpos[:1], f"{task} qpos")
    _assert_identical(single.heading, batch.heading[:1], f"{task} heading")


def test_proprioception_entries_read_the_documented_mujoco_arrays():
    """Each PROPRIO_LAYOUT block from the flat-buffer column gather equals a direct read of mjData."""
    env = BatchEnv("gaps", 1, seed=0)
    env.reset()
    obs, *_ = env.step(np.random.default_rng(1).uniform(-1, 1, (1, 56)))
    d, idx, p = env.datas[0], env.idx, obs["proprio"][0]
    block = robot.layout_slices(robot.PROPRIO_LAYOUT)
    xmat_root = d.xmat[idx.root].reshape(3, 3)
    want = {
        "joints_pos": d.qpos[idx.act_qpos], "joints_vel": d.qvel[idx.act_dof], "actuator_activation": d.act,
        "body_height": d.xpos[idx.root, 2:3], "end_effectors_pos": d.sensordata[idx.end_effectors],
        "appendages_pos": ((d.xpos[idx.appendages] - d.xpos[idx.root]) @ xmat_root).ravel(),
        "world_zaxis": xmat_root[2], "sensors_velocimeter": d.sensordata[idx.velocimeter],
        "sensors_gyro": d.sensordata[idx.gyro], "sensors_accelerometer": d.sensordata[idx.accelerometer],
        "sensors_touch": (d.sensordata[idx.touch] > robot.TOUCH_THRESHOLD).astype(float),
    }
    for name, value in want.items():
        np.testing.assert_allclose(p[block[name]], value.astype(np.float32), rtol=1e-6, atol=1e-6, err_msg=name)


def test_bench_env_gym_prints_raw_single_env_and_ratio_keys(capsys):
    from services.cli import main

    assert main(["bench", "env", "--task", "gototargets", "--gym", "--seconds", "0.6", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(result) >= {"gym_steps_per_s", "raw_control_steps_per_s", "ratio", "made_ratio", "ratio_median", "rounds"}
    assert result["gym_steps_per_s"] > 0 and result["raw_control_steps_per_s"] > 0 and result["rounds"] >= 2
    assert result["ratio"] == pytest.approx(result["gym_steps_per_s"] / result["raw_control_steps_per_s"], abs=2e-3)
