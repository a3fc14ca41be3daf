"""Transfer tasks (App. B): each task's events fire when the robot is placed there via qpos."""
from __future__ import annotations

import numpy as np
import pytest

from lsp_core.envs import BatchEnv, robot


def _hold(env) -> np.ndarray:
    """Actions that keep every actuator's current activation (the placed pose)."""
    return np.stack([d.act.copy() for d in env.datas])


def _place(env, i, x, y=0.0, z_offset=0.0, heading=0.0):
    qpos = robot.upright_qpos(x=x, y=y, heading=heading)
    qpos[2] += z_offset
    return env.set_state(i, qpos, act=env.idx.pose_to_activation(qpos))


def test_gototargets_reaching_a_goal_pays_one_and_advances_the_goals():
    env = BatchEnv("gototargets", 2, seed=0)
    env.reset()
    goals = env.task.goals.copy()
    assert np.all(np.abs(goals) <= 4.0)
    _place(env, 0, *goals[0, 0])
    obs = _place(env, 1, goals[1, 0, 0] + 2.0, goals[1, 0, 1])  # 2 m away: nothing
    np.testing.assert_allclose(obs["targets"][0, :2], 0.0, atol=0.05)
    _, reward, terminated, _, info = env.step(_hold(env))
    assert reward.tolist() == [1.0, 0.0] and not terminated.any()
    np.testing.assert_allclose(env.task.goals[0, 0], goals[0, 1])  # the next goal became current
    assert not np.allclose(env.task.goals[0, 1], goals[0, 1])
    np.testing.assert_allclose(env.task.goals[1], goals[1])


def test_gototargets_observes_goals_in_the_heading_frame():
    env = BatchEnv("gototargets", 1, seed=1)
    env.reset()
    env.task.goals[0] = [[1.0, 2.0], [-3.0, 0.0]]
    obs = _place(env, 0, 1.0, 0.0, heading=np.pi / 2)  # facing +Y: goal 1 is 2 m ahead, goal 2 is 4 m right
    np.testing.assert_allclose(obs["targets"][0], [2.0, 0.0, 0.0, 4.0], atol=0.02)


def test_gaps_touching_the_lower_area_pays_minus_one_and_ends_the_episode():
    env = BatchEnv("gaps", 2, seed=2)
    env.reset()
    starts, gap_starts = env.task.platform_starts[0], env.task.gap_starts[0]
    widest = int(np.argmax(starts - gap_starts))
    assert starts[widest] - gap_starts[widest] > 0.6
    _place(env, 0, (starts[widest] + gap_starts[widest]) / 2, z_offset=-0.06)  # feet on the floor, 5 cm below
    _place(env, 1, 0.0)  # on the start platform
    _, reward, terminated, truncated, info = env.step(_hold(env))
    assert terminated.tolist() == [True, False] and not truncated.any()
    assert reward[0] == -1.0 and info["gap_touched"].tolist() == [1.0, 0.0]


def test_gaps_each_newly_reached_platform_pays_once():
    env = BatchEnv("gaps", 1, seed=3)
    env.reset()
    starts = env.task.platform_starts[0]
    rewards = []
    for x in (starts[0] + 0.5, starts[1] + 0.5, starts[0] + 0.5, starts[1] + 0.6):
        obs = _place(env, 0, x)
        _, reward, terminated, _, info = env.step(_hold(env))
        assert not terminated[0]
        rewards.append(reward[0])
    assert rewards == [1.0, 1.0, 0.0, 0.0] and info["platforms_reached"][0] == 2.0
    x = env.root_pos[0, 0]
    np.testing.assert_allclose(obs["gaps"][0, :2], [env.task.gap_starts[0, 2] - x, starts[2] - x], atol=0.05)


def test_butterflies_net_catches_a_sphere_once():
    """The robot is placed via qpos (lifted and shifted) so that its net sits on one of the spheres."""
    env = BatchEnv("butterflies", 2, seed=4)
    env.reset()
    target = env.task.spheres[0, 3].copy()
    assert 1.43 <= target[2] <= 2.73 and np.all(np.abs(target[:2]) <= 2.0)
    net = env.buf.geom_xpos[0, 0]
    qpos = env.qpos[0]
    qpos[:3] += target - net - [0.05, 0.0, 0.0]  # the net 5 cm short of the sphere's centre
    env.set_state(0, qpos, act=env.datas[0].act.copy())
    assert np.linalg.norm(env.buf.geom_xpos[0, 0] - target) == pytest.approx(0.05, abs=1e-6)
    others = [k for k in range(10) if k != 3]
    far = np.linalg.norm(env.task.spheres[0, others] - env.buf.geom_xpos[0, 0], axis=1) > 0.5
    _, reward, _, _, info = env.step(_hold(env))
    assert reward[0] >= 1.0 and not env.task.alive[0, 3]
    assert reward[0] == 10 - int(env.task.alive[0].sum()) and np.all(env.task.alive[0, others][far])
    assert reward[1] == 0.0 and info["caught"][1] == 0.0  # env 1 stands at the origin, spheres above reach
    caught = info["caught"][0]
    env.task.spheres[0, 3] = env.buf.geom_xpos[0, 0]  # still at the net: already caught, no second reward
    _, reward, _, _, info = env.step(_hold(env))
    assert reward[0] == info["caught"][0] - caught  # only spheres caught now pay; sphere 3 never again


def test_butterflies_raster_by_hand():
    env = BatchEnv("butterflies", 1, seed=5)
    task = env.task
    head, yaw = np.array([[0.0, 0.0, 1.5]]), np.array([0.0])
    spheres = np.array([[[2.0, 0.0, 1.5], [0.0, 3.0, 1.5], [3.0, 0.0, 1.5], [0.0, 0.0, 4.0]]])
    alive = np.array([[True, True, True, False]])
    grid = task.raster(head, yaw, spheres, alive).reshape(18, 36)
    expected = np.zeros((18, 36))
    expected[9, 18] = np.exp(-2.0)  # ahead, level: latitude row 9 (0..10 deg), longitude column 18; closer of two
    expected[9, 27] = np.exp(-3.0)  # to the left (+90 deg)
    np.testing.assert_allclose(grid, expected)
    turned = task.raster(head, np.array([np.pi / 2]), spheres[:, 1:2], alive[:, 1:2]).reshape(18, 36)
    assert turned[9, 18] == pytest.approx(np.exp(-3.0))  # facing +Y, the sphere at +Y is straight ahead


def test_stairs_each_newly_reached_stair_pays_once_and_rel_z_is_height_above_the_step():
    env = BatchEnv("stairs", 1, seed=6)
    env.reset()
    centers, heights = env.task.centers[0], env.task.heights
    _, reward, *_ = env.step(_hold(env))
    assert reward[0] == 0.0
    obs = _place(env, 0, centers[2] + 0.05, z_offset=heights[2])  # standing on the third stair
    assert obs["stairs"][0, 3] == pytest.approx(robot.UPRIGHT_POS[2], abs=1e-3)
    np.testing.assert_allclose(obs["stairs"][0, :3], [centers[3] - centers[2] - 0.05, centers[4] - centers[2] - 0.05, 1.0],
                               atol=1e-3)
    _, reward, _, _, info = env.step(_hold(env))
    assert reward[0] == 3.0 and info["stairs_reached"][0] == 3.0
    _place(env, 0, centers[1] + 0.05, z_offset=heights[1])
    _, reward, *_ = env.step(_hold(env))
    assert reward[0] == 0.0


def test_gotosphere_success_ends_the_episode():
    env = BatchEnv("gotosphere", 2, seed=7)
    env.reset()
    goals = env.task.goals[:, 0].copy()
    np.testing.assert_allclose(np.linalg.norm(goals, axis=1), 4.0)
    _place(env, 0, *(goals[0] * 0.95))  # 0.2 m short
    _, reward, terminated, _, info = env.step(_hold(env))
    assert terminated.tolist() == [True, False] and info["success"].tolist() == [1.0, 0.0]
    assert reward[0] == pytest.approx(-0.2, abs=0.05) and reward[1] == pytest.approx(-4.0, abs=0.1)


@pytest.mark.parametrize("task", ["gaps", "stairs", "butterflies", "gototargets"])
def test_same_seed_same_episode(task):
    a, b, c = BatchEnv(task, 2, seed=11), BatchEnv(task, 2, seed=11), BatchEnv(task, 2, seed=12)
    oa, ob, oc = a.reset(), b.reset(), c.reset()
    key = [k for k in oa if k not in ("proprio", "ref_offset_xy")][0]
    assert np.array_equal(oa[key], ob[key]) and not np.array_equal(oa[key], oc[key])
    for act in np.random.default_rng(0).uniform(-1, 1, (10, 2, 56)):
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])
    np.testing.assert_array_equal(ra, rb)


def test_butterflies_a_fast_swing_through_a_sphere_counts():
    """The net passes a sphere between two control steps: the swept test catches it."""
    env = BatchEnv("butterflies", 1, seed=8)
    env.reset()
    env.task.spheres[0] = [50.0, 50.0, 2.0]
    env.task.prev_net[0] = [0.0, 0.0, 2.0]
    env.buf.geom_xpos[0, 0] = [2.0, 0.0, 2.0]  # where the net ended up, 2 m further in one step
    env.task.spheres[0, 0] = [1.0, 0.1, 2.0]  # 1 m from both ends, 0.1 m off the path
    env.task.spheres[0, 1] = [1.0, 0.6, 2.0]  # 0.6 m off the path: missed
    reward, _, _, info = env.task.evaluate(env.buf, env.datas)
    assert reward[0] == 1.0 and env.task.alive[0].tolist() == [False] + [True] * 9


def test_per_episode_geometry_is_per_env():
    env = BatchEnv("gaps", 2, seed=9)
    env.reset()
    box = env.task.boxes[1]
    assert env.models[0] is not env.models[1]
    assert not np.allclose(env.models[0].geom_size[box], env.models[1].geom_size[box])
    lengths = 2 * np.array([m.geom_size[env.task.boxes[1:], 0] for m in env.models])
    assert lengths.min() >= 1.3 * 1.0 - 1e-9 and lengths.max() <= 1.3 * 2.5 + 1e-9  # App. B: x 1.3
