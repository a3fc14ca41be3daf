"""The Gymnasium vector env (lsp_core/envs/gym_vector.py) against Gymnasium's own reference: spaces are
``batch_space`` of the single env's, and step by step it returns exactly what ``SyncVectorEnv`` over the
single env returns with ``autoreset_mode=SAME_STEP`` (obs, rewards, flags, masked infos, final_obs /
final_info), seeds included; specs carry ``max_episode_steps``; Tracking reads ``$LSP_DATA``."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from lsp_core.envs import GYM_IDS, config
from lsp_core.envs.gym_vector import HumanoidVectorEnv


def test_specs_have_episode_limits_and_a_vector_entry_point():
    for gym_id, task in GYM_IDS.items():
        spec = gym.spec(gym_id)
        assert spec.max_episode_steps == config.CONFIGS[task].max_steps
        assert spec.vector_entry_point == "lsp_core.envs.gym_vector:HumanoidVectorEnv"
    assert gym.spec("lsp/GoToTargets-v0").max_episode_steps == 1000       # App. B: 30 s at 33.3 Hz


def test_make_vec_uses_batch_env_with_batched_spaces():
    env = gym.make_vec("lsp/GoToTargets-v0", num_envs=16, vectorization_mode="vector_entry_point")
    assert isinstance(env, HumanoidVectorEnv) and env.num_envs == env.batch_env.n == 16
    single = gym.make("lsp/GoToTargets-v0")
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert env.observation_space == batch_space(single.observation_space, 16)
    assert env.action_space == batch_space(single.action_space, 16)
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info == {}
    obs, reward, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and reward.shape == term.shape == trunc.shape == (16,)
    assert env.spec.id == "lsp/GoToTargets-v0" and env.spec.max_episode_steps == 1000
    env.close()
    single.close()


@pytest.mark.parametrize("gym_id", ["lsp/GoToTargets-v0", "lsp/Gaps-v0"])
def test_vector_env_matches_sync_vector_env_of_single_envs(gym_id):
    """Same seeds and actions: identical transitions, through terminations and time-limit truncations."""
    n, limit = 3, 15
    ours = gym.make_vec(gym_id, num_envs=n, vectorization_mode="vector_entry_point", max_episode_steps=limit)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make(gym_id, max_episode_steps=limit) for _ in range(n)],
                                   autoreset_mode=AutoresetMode.SAME_STEP)
    assert data_equivalence(ours.reset(seed=7), ref.reset(seed=7))
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(40):
        actions = rng.uniform(-1, 1, (n, 56)).astype(np.float32)
        got, want = ours.step(actions), ref.step(actions)
        for name, a, b in zip(("obs", "reward", "terminated", "truncated", "info"), got, want):
            assert data_equivalence(a, b), f"step {t}: {name} differs"
        ended += int(np.sum(got[2] | got[3]))
    assert ended >= n * 2                         # episodes ended and were auto-reset along the way
    seeds = [3, None, 5]                          # per-env seeds; None continues that env's generator
    assert data_equivalence(ours.reset(seed=seeds)[0]["proprio"][[0, 2]], ref.reset(seed=seeds)[0]["proprio"][[0, 2]])
    ours.close()
    ref.close()


def test_single_env_passes_gymnasium_check_env_and_rejects_bad_actions():
    env = gym.make("lsp/Butterflies-v0")
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(56,\)"):
        env.unwrapped.step(0.5)
    env.close()


def test_tracking_reads_lsp_data(small_store, monkeypatch):
    monkeypatch.setenv("LSP_DATA", str(small_store.path))
    env = gym.make_vec("lsp/Tracking-v0", num_envs=2, vectorization_mode="vector_entry_point", use_latents=False)
    assert str(env.batch_env.cfg.store) == str(small_store.path)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    single = gym.make("lsp/Tracking-v0", use_latents=False)
    assert str(single.unwrapped.batch_env.cfg.store) == str(small_store.path)
    monkeypatch.delenv("LSP_DATA")
    with pytest.raises(ValueError, match="store"):
        gym.make("lsp/Tracking-v0", use_latents=False)
