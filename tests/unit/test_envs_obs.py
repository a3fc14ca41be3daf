"""Proprioception and observation layouts: against dm_control's own observables and docs/envs.md."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from lsp_core.body import humanoid
from lsp_core.envs import BatchEnv, robot

DOCS = Path(__file__).resolve().parents[2] / "docs" / "envs.md"


@pytest.fixture(scope="module")
def dm_walker():
    """dm_control's Physics and walker for the same MJCF (flat floor), timestep as ours."""
    from dm_control import mjcf

    mjcf_model, walker = humanoid.make_floor_mjcf()
    physics = mjcf.Physics.from_mjcf_model(mjcf_model)
    physics.model.opt.timestep = 0.005
    return physics, walker


def _some_state(seed: int):
    """Upright, slightly sunk into the floor (touch sensors fire), random hinges / velocities / activations."""
    rng = np.random.default_rng(seed)
    qpos = robot.upright_qpos(x=0.3, y=-0.2, heading=0.7)
    qpos[2] -= 0.03
    qpos[7:] += rng.normal(0, 0.1, 56)
    qvel = rng.normal(0, 0.5, 62)
    act = rng.uniform(-0.5, 0.5, 56)
    return qpos, qvel, act


def test_proprio_blocks_equal_dm_control_observables(dm_walker):
    physics, walker = dm_walker
    env = BatchEnv("gototargets", 2, seed=0)
    env.reset()
    qpos, qvel, act = _some_state(1)
    obs = env.set_state(1, qpos, qvel, act)
    physics.data.qpos[:], physics.data.qvel[:], physics.data.act[:] = qpos, qvel, act
    physics.forward()
    ob = walker.observables
    expected = {
        "joints_pos": ob.joints_pos, "joints_vel": ob.joints_vel, "actuator_activation": ob.actuator_activation,
        "body_height": ob.body_height, "end_effectors_pos": ob.end_effectors_pos, "appendages_pos": ob.appendages_pos,
        "world_zaxis": ob.world_zaxis, "sensors_velocimeter": ob.sensors_velocimeter, "sensors_gyro": ob.sensors_gyro,
        "sensors_accelerometer": ob.sensors_accelerometer, "sensors_touch": ob.sensors_touch,
    }
    rs = np.random.RandomState(0)
    slices = robot.layout_slices(robot.PROPRIO_LAYOUT)
    assert set(expected) == set(slices)
    for name, observable in expected.items():
        ref = np.asarray(observable.observation_callable(physics, rs)(), np.float64).reshape(-1)
        ours = obs["proprio"][1, slices[name]]
        np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-4, err_msg=name)
    touch = obs["proprio"][1, slices["sensors_touch"]]
    assert touch.sum() >= 1  # the sunk feet touch the floor: the test exercises the threshold


def test_heading_frame_of_upright_pose():
    """The walker faces +X at heading 0; targets straight ahead appear at +x in the heading frame."""
    env = BatchEnv("gototargets", 1, seed=0)
    env.reset()
    env.set_state(0, robot.upright_qpos(heading=np.pi / 2))
    assert env.heading[0] == pytest.approx(np.pi / 2, abs=1e-6)
    nose = env.datas[0].xpos[env.models[0].body("walker/face").id] - env.datas[0].xpos[env.models[0].body("walker/head").id]
    assert nose[1] > 0.1 and abs(nose[0]) < 0.02  # facing +Y when heading is pi/2
    rel = robot.to_heading_frame(np.array([[[0.0, 2.0]]]), env.heading)
    np.testing.assert_allclose(rel, [[[2.0, 0.0]]], atol=1e-6)


def _doc_tables() -> dict[str, list[tuple[str, int]]]:
    """Section title -> [(name, size)] rows of the first '| x | size |' table after it."""
    tables, section, current = {}, None, None
    for line in DOCS.read_text().splitlines():
        if line.startswith("#"):
            section, current = line.lstrip("#").strip(), None
            continue
        m = re.match(r"^\|\s*([A-Za-z_]+)\s*\|\s*(\d+)\s*\|", line)
        if m and section is not None:
            if current is None:
                current = tables.setdefault(section, [])
            current.append((m.group(1), int(m.group(2))))
    return tables


def test_docs_proprio_layout_matches_code():
    tables = _doc_tables()
    proprio = next(rows for title, rows in tables.items() if title.startswith("Proprioception"))
    assert tuple(proprio) == robot.PROPRIO_LAYOUT
    assert f"{robot.PROPRIO_SIZE} values" in DOCS.read_text()


@pytest.mark.parametrize("task", ["gototargets", "gaps", "butterflies", "stairs", "gotosphere"])
def test_docs_task_layout_matches_obs(task):
    env = BatchEnv(task, 1, seed=0)
    obs = env.reset()
    rows = next(rows for title, rows in _doc_tables().items() if f"(`{task}`" in title)
    assert dict(rows) == {k: int(np.prod(v)) for k, v in env.obs_layout.items()}
    assert {k: v.shape[1:] for k, v in obs.items()} == env.obs_layout
    assert all(v.dtype == np.float32 for v in obs.values())


def test_docs_action_order_matches_actuators_and_targets():
    """The documented action order is the actuators', and v maps to lo + (v + 1)(hi - lo) / 2 (dm_control)."""
    from dm_control.locomotion.walkers import cmu_humanoid

    text = DOCS.read_text().split("## Actions", 1)[1].split("##", 1)[0]
    names = re.search(r"order: `([^`]*)`", text, re.S).group(1)
    env = BatchEnv("gototargets", 1, seed=0)
    assert tuple(n.strip() for n in names.split(",")) == env.actuator_names
    walker = cmu_humanoid.CMUHumanoidPositionControlledV2020()
    pose = robot.upright_qpos()
    pose[7:] = np.random.default_rng(0).uniform(-0.3, 0.3, 56)
    ranges = env.models[0].jnt_range[env.models[0].actuator_trnid[:, 0]]
    act = env.idx.pose_to_activation(pose)
    np.testing.assert_allclose(act, np.clip(walker.cmu_pose_to_actuation(pose[7:]), -1, 1), atol=1e-12)
    target = ranges[:, 0] + (act + 1) * (ranges[:, 1] - ranges[:, 0]) / 2
    inside = np.abs(act) < 1
    np.testing.assert_allclose(target[inside], pose[7:][env.idx.act_qpos - 7][inside], atol=1e-12)
