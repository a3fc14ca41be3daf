"""Mocap tracking task (App. C.3): the CoMic reward against dm_control's, termination, latents, references."""
from __future__ import annotations

import shutil

import mujoco
import numpy as np
import pytest

from lsp_core.body import humanoid
from lsp_core.envs import BatchEnv, MissingLatentsForTracking, reference, rewards

CLIPS = ("02_01", "16_35")


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory, amc_dir):
    from lsp_core.mocap.importer import import_clips

    out = tmp_path_factory.mktemp("envs_store")
    import_clips([amc_dir / f"{c}.amc" for c in CLIPS], out, log=lambda m: None, progress=False)
    return out


@pytest.fixture(scope="module")
def latent_store(store_dir, tmp_path_factory):
    """The same clips with latents written by hand (mu, std [T, 32]) into a VAE run directory, with the
    meta.json `lsp encode` writes (encoder half width k = 6, the paper VAE's); returns (store dir, VAE run dir)."""
    from lsp_core.mocap.store import ClipStore
    from lsp_core.runio import write_json

    out = tmp_path_factory.mktemp("envs_store_latents") / "store"
    shutil.copytree(store_dir, out)
    run = out.parent / "vae_run"
    store = ClipStore(out).with_latents(run)
    for i, c in enumerate(store.ids()):
        T = len(store.qpos(c))
        mu = np.linspace(-2, 2, T * 32).reshape(T, 32) + i
        store.write_latents(c, mu, np.full((T, 32), 0.1))
    write_json(store.latents_dir / "meta.json", {"vae_run": str(run.resolve()), "store": str(store.path),
                                                 "encoder_half_width": 6, "latent_dim": 32})
    return out, run


def _env(store, n=2, seed=0, **kw):
    kw.setdefault("use_latents", False)
    return BatchEnv("tracking", n, seed=seed, store=str(store), split="all", **kw)


@pytest.fixture(scope="module")
def dm_walker():
    from dm_control import mjcf

    mjcf_model, walker = humanoid.make_floor_mjcf()
    return mjcf.Physics.from_mjcf_model(mjcf_model), walker


def _dm_features(dm_walker, qpos, qvel):
    from dm_control.locomotion.tasks.reference_pose import utils

    physics, walker = dm_walker
    physics.data.qpos[:], physics.data.qvel[:] = qpos, qvel
    physics.forward()
    return utils.get_features(physics, walker)


def _dm_comic(dm_walker, qpos, qvel, ref_qpos, ref_qvel, threshold=0.3):
    """dm_control's comic reward on features dm_control computes itself; termination error as its task does."""
    from dm_control.locomotion.tasks.reference_pose import rewards as dm_rewards

    walker = _dm_features(dm_walker, qpos, qvel)
    ref = _dm_features(dm_walker, ref_qpos, ref_qvel)
    error = 0.5 * np.mean(np.abs(ref["body_positions"] - walker["body_positions"])) + \
        0.5 * np.mean(np.abs(ref["joints"] - walker["joints"]))
    out = dm_rewards.comic_reward_fn(termination_error=error, termination_error_threshold=threshold,
                                     walker_features=walker, reference_features=ref)
    return out, error


def test_reference_state_scores_every_term_at_its_maximum(store_dir):
    env = _env(store_dir)
    env.reset()
    terms, error = env.task.score(env.buf)
    np.testing.assert_allclose(error, 0.0, atol=1e-12)
    maxima = {"appendages": 0.075, "body_quaternions": 0.325, "center_of_mass": 0.05, "joints_velocity": 0.5,
              "termination": 0.5}
    for name, top in maxima.items():
        np.testing.assert_allclose(terms[name], top, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(sum(terms.values()), rewards.PERFECT_REWARD, atol=1e-9)


def test_terms_equal_dm_control_comic_reward_on_perturbed_states(store_dir, dm_walker):
    env = _env(store_dir, n=3, seed=1)
    env.reset()
    rng = np.random.default_rng(0)
    for i in range(3):
        ref = env.task.refs[i]
        t = env.task.t[i]
        qpos, qvel = ref.qpos[t].copy(), ref.qvel[t].copy()
        qpos[:3] += rng.normal(0, 0.03 * (i + 1), 3)
        qpos[7:] += rng.normal(0, 0.05 * (i + 1), 56)
        qvel += rng.normal(0, 0.5, 62)
        env.set_state(i, qpos, qvel)
    terms, error = env.task.score(env.buf)
    for i in range(3):
        ref = env.task.refs[i]
        t = env.task.t[i]
        dm, dm_error = _dm_comic(dm_walker, env.buf.qpos[i], env.buf.qvel[i], ref.qpos[t], ref.qvel[t])
        assert error[i] == pytest.approx(dm_error, rel=1e-6)
        assert sum(v[i] for v in terms.values()) == pytest.approx(dm.reward, rel=1e-6)
        for name, value in dm.reward_terms.items():
            assert terms[name][i] == pytest.approx(value, rel=1e-6, abs=1e-12), name
        assert 0 < dm.reward < rewards.PERFECT_REWARD - 0.05  # a real perturbation


def test_reward_falls_monotonically_as_the_pose_is_perturbed(store_dir):
    env = _env(store_dir, n=1, seed=2)
    env.reset()
    ref, t = env.task.refs[0], env.task.t[0]
    direction = np.random.default_rng(3).normal(0, 1, 56)
    values = []
    for scale in (0.0, 0.02, 0.05, 0.1, 0.2, 0.4):
        qpos = ref.qpos[t].copy()
        qpos[7:] += scale * direction
        env.set_state(0, qpos, ref.qvel[t])
        terms, _ = env.task.score(env.buf)
        values.append(float(sum(v[0] for v in terms.values())))
    assert values[0] == pytest.approx(rewards.PERFECT_REWARD)
    assert all(a > b for a, b in zip(values, values[1:])), values


def test_early_termination_triggers_past_the_threshold(store_dir):
    env = _env(store_dir, n=2, seed=4)
    env.reset()
    for i, shift in enumerate((0.6, 2.4)):  # body error 0.5 * shift / 3: 0.1 (go on) and 0.4 (> 0.3: stop)
        ref, t = env.task.refs[i], env.task.t[i]
        env.task.t[i] -= 1  # step() advances to t: compare against the frame the state was placed at
        qpos = ref.qpos[t].copy()
        qpos[0] += shift
        env.set_state(i, qpos, ref.qvel[t], ref.activation[t])
    hold = np.stack([env.datas[i].act.copy() for i in range(2)])
    _, reward, terminated, truncated, info = env.step(hold)
    assert info["termination_error"][0] < 0.3 < info["termination_error"][1]
    assert terminated.tolist() == [False, True] and not truncated.any()
    assert info["termination"][1] < 0  # 0.5 * (1 - e / 0.3) goes negative past the threshold
    assert "final_obs" in info and env.episode_step[1] == 0  # env 1 was reset


def test_clip_end_truncates(store_dir):
    env = _env(store_dir, n=1, seed=5)
    env.reset()
    clip = env.task.clip_ids[0]
    T = env.task.clip(clip).frames
    env.task.start_at(0, env.datas[0], clip, T - 2)
    mujoco.mj_forward(env.models[0], env.datas[0])
    env.buf.gather(0, env.datas[0], True)
    _, _, terminated, truncated, info = env.step(env.datas[0].act.copy()[None])
    assert truncated[0] and not terminated[0] and info["clip_end"][0] == 1.0


def test_missing_latents_name_the_command(store_dir):
    with pytest.raises(MissingLatentsForTracking, match="lsp encode"):
        _env(store_dir, use_latents=True)


def test_latent_offset_and_root_observations(latent_store):
    """k = 6 comes from the latents' meta.json (no latent_offset given): the policy sees tanh(mu) of frame t + 6."""
    from lsp_core.mocap.store import ClipStore

    store_dir, run = latent_store
    env = _env(store_dir, n=2, seed=6, use_latents=True, vae_run=str(run), future_root_steps=(1, 3))
    assert env.task.latent_offset == 6
    obs = env.reset()
    store = ClipStore(store_dir).with_latents(run)
    for i in range(2):
        ref, t = env.task.refs[i], env.task.t[i]
        mu, _ = store.latents(ref.clip_id)
        np.testing.assert_allclose(obs["latent"][i], np.tanh(mu[min(t + 6, ref.frames - 1)]), rtol=1e-6)
        np.testing.assert_allclose(obs["ref_offset_xy"][i], 0.0, atol=1e-6)  # placed on the reference
        expected = np.concatenate([ref.qpos[min(t + s, ref.frames - 1), :3] - ref.qpos[t, :3] for s in (1, 3)])
        np.testing.assert_allclose(obs["future_root"][i], expected, atol=1e-5)
    qpos = env.qpos[0]
    qpos[:2] += (0.3, -0.2)
    obs = env.set_state(0, qpos)
    np.testing.assert_allclose(obs["ref_offset_xy"][0], (-0.3, 0.2), atol=1e-5)


def test_a_latent_offset_other_than_the_encoders_half_width_is_refused(latent_store, tmp_path):
    store_dir, run = latent_store
    with pytest.raises(ValueError, match=r"latent_offset = 4, but the VAE .* half width k = 6"):
        _env(store_dir, use_latents=True, vae_run=str(run), latent_offset=4)
    assert _env(store_dir, use_latents=True, vae_run=str(run), latent_offset=6).task.latent_offset == 6
    with pytest.raises(MissingLatentsForTracking, match="VAE run"):
        _env(store_dir, use_latents=True)                  # latents belong to a VAE run: it must be named
    other = tmp_path / "store_copy"                        # latents of another clip store are refused
    shutil.copytree(store_dir, other)
    with pytest.raises(ValueError, match="encoded from the clip store"):
        _env(other, use_latents=True, vae_run=str(run))


def test_cli_env_flags_pick_the_latents_of_the_named_vae_run(latent_store):
    """`--vae-run RUN` (actors, learner, `lsp up --algo vmpo`) feeds that run's latents with its k; without it, zeros;
    the flags handed to child processes carry the same run."""
    import argparse

    from services.actors.lowlevel import make_envs
    from services.cli.commands.bus import _task_kwargs
    from services.launch.lowlevel_runs import tracking_argv

    store_dir, run = latent_store
    args = argparse.Namespace(task="tracking", latents="auto", vae_run_dir=str(run), data=str(store_dir))
    kwargs = _task_kwargs(args)
    assert kwargs == {"use_latents": True, "vae_run": str(run.resolve())}
    env = make_envs("tracking", 1, 0, str(store_dir), **kwargs)
    assert env.task.latent_offset == 6 and np.abs(env.reset()["latent"]).max() > 0
    assert tracking_argv("tracking", store_dir, kwargs)[-2:] == ["--vae-run-dir", str(run.resolve())]
    assert _task_kwargs(argparse.Namespace(task="tracking", latents="auto", vae_run_dir=None, data=str(store_dir))) == {
        "use_latents": False}
    with pytest.raises(SystemExit, match="--vae-run"):
        _task_kwargs(argparse.Namespace(task="tracking", latents="yes", vae_run_dir=None, data=str(store_dir)))


def test_finite_difference_velocities_match_hand_computed_rates():
    """Hinges at constant rates and a root turning at 0.5 rad/s about world z: central differences
    recover the rates; the root's angular velocity comes out in its local frame (MuJoCo's convention)."""
    from lsp_core.envs import robot

    model = humanoid.floor_model()
    T, dt, w = 12, 0.03, 0.5
    qpos = np.stack([robot.upright_qpos(x=0.1 * t, heading=w * dt * t) for t in range(T)])
    rates = np.linspace(-1, 1, 56)
    qpos[:, 7:] += np.arange(T)[:, None] * dt * rates
    qvel = reference.finite_difference_qvel(model, qpos, dt)
    np.testing.assert_allclose(qvel[:, 6:], np.tile(rates, (T, 1)), atol=1e-9)
    np.testing.assert_allclose(qvel[:, :3], np.tile([0.1 / dt, 0, 0], (T, 1)), atol=1e-9)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, qpos[5, 3:7])
    np.testing.assert_allclose(qvel[5, 3:6], rot.reshape(3, 3).T @ [0, 0, w], atol=1e-6)


def test_same_seed_same_episode(store_dir):
    a, b = _env(store_dir, n=2, seed=7), _env(store_dir, n=2, seed=7)
    oa, ob = a.reset(), b.reset()
    assert [r.clip_id for r in a.task.refs] == [r.clip_id for r in b.task.refs]
    np.testing.assert_array_equal(a.task.t, b.task.t)
    acts = np.random.default_rng(0).uniform(-1, 1, (5, 2, 56))
    for act in acts:
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    np.testing.assert_array_equal(oa["proprio"], ob["proprio"])
    np.testing.assert_array_equal(ra, rb)


def test_bounded_quat_dist_matches_dm_control_on_unnormalised_quaternions():
    from dm_control.locomotion.tasks.reference_pose import rewards as dm_rewards

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 4)) * 3, rng.normal(size=(7, 4))
    np.testing.assert_allclose(rewards.bounded_quat_dist(a, b), dm_rewards.bounded_quat_dist(a.copy(), b.copy())[:, 0])
    assert rewards.bounded_quat_dist(a, a) == pytest.approx(np.zeros(7), abs=1e-6)
    assert rewards.bounded_quat_dist(a, -a) == pytest.approx(np.zeros(7), abs=1e-6)  # q and -q: the same rotation


def test_open_loop_reference_targets_track_better_than_random_actions(store_dir):
    """Actions set to the next reference pose's activations (so the actuator order and scaling must be
    right) keep the walker on the clip far longer and scoring higher than random actions from the same starts."""
    def run(policy: str) -> tuple[float, int]:
        env = _env(store_dir, n=4, seed=8)
        env.reset()
        rng = np.random.default_rng(0)
        total, alive, live = 0.0, 0, np.ones(4, bool)
        for _ in range(12):
            if policy == "reference":
                rows = env.task._frame_rows(np.arange(4), 1)
                actions = env.task._flat["activation"][rows]
            else:
                actions = rng.uniform(-1, 1, (4, 56))
            _, reward, terminated, truncated, _ = env.step(actions)
            total += float(reward[live].sum())
            alive += int(live.sum())
            live &= ~(terminated | truncated)
        return total / max(alive, 1), alive

    ref_reward, ref_alive = run("reference")
    rand_reward, rand_alive = run("random")
    assert ref_alive > rand_alive and ref_reward > rand_reward + 0.2, (ref_reward, ref_alive, rand_reward, rand_alive)


def test_prebuilt_references_equal_the_ones_a_reset_builds(store_dir):
    lazy, eager = _env(store_dir, n=1, use_latents=False), _env(store_dir, n=1, use_latents=False)
    assert eager.task.prebuild_references() == len(CLIPS) and eager.task.prebuild_references() == 0
    for clip_id in CLIPS:
        built_at_reset, prebuilt = lazy.task.clip(clip_id), eager.task._cache[clip_id]
        np.testing.assert_array_equal(built_at_reset.qpos, prebuilt.qpos)
        np.testing.assert_array_equal(built_at_reset.qvel, prebuilt.qvel)
    zero = np.zeros((1, 56))
    for obs_lazy, obs_eager in ((lazy.reset(), eager.reset()), (lazy.step(zero)[0], eager.step(zero)[0])):
        assert obs_lazy.keys() == obs_eager.keys()
        for key in obs_lazy:
            np.testing.assert_array_equal(obs_lazy[key], obs_eager[key])


def _hand_continuation(store_dir, path):
    """A continuations file written by hand: clip 02_01 continued by 10 frames of its last pose moved 2.4 m along x
    (upright, far off the walker: error > 0.3) and 10 frames of that pose lying on its back, the root at 0.25 m
    (a fall)."""
    from lsp_core.lowlevel.continuations import Continuations, save_continuations
    from lsp_core.mocap.store import ClipStore

    last = ClipStore(store_dir).qpos("02_01")[-1]
    far, low = np.repeat(last[None], 10, 0), np.repeat(last[None], 10, 0)
    far[:, 0] += 2.4
    low[:, 2] = 0.25
    low[:, 3:7] = [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]      # pitched back 90 degrees: lying
    cont = Continuations(["02_01"], [np.concatenate([far, low])], [np.zeros((20, 32), np.float32)],
                         {"format": "lsp-continuations-1"})
    return save_continuations(path, cont)


def test_continued_clip_ends_on_a_fall_not_on_the_error_cut(store_dir, tmp_path):
    path = _hand_continuation(store_dir, tmp_path / "continuations.npz")
    env = _env(store_dir, n=2, seed=6, continuations=str(path))
    task = env.task
    cid = "02_01~c0"
    real_T = task.clip("02_01").frames
    assert cid in task.clip_ids and task.clip(cid).frames == real_T + 20
    np.testing.assert_allclose(task.clip(cid).qpos[:real_T], task.clip("02_01").qpos)
    env.reset()
    # env 0 on the upright, far-off frames past the seam; env 1 at the same error on the real clip's last frames
    for i, (clip, frame) in enumerate(((cid, real_T + 2), ("02_01", real_T - 5))):
        task.start_at(i, env.datas[i], clip, frame)
        ref = task.clip(clip)
        qpos = ref.qpos[frame].copy()
        if i == 0:
            qpos[0] -= 2.4        # the walker where the clip was: 2.4 m behind its continued reference
        else:
            qpos[0] += 2.4
        task.t[i] -= 1
        env.set_state(i, qpos, ref.qvel[frame], ref.activation[frame])
    _, _, terminated, truncated, info = env.step(np.stack([env.datas[i].act.copy() for i in range(2)]))
    assert (info["termination_error"] > 0.3).all()
    assert terminated.tolist() == [False, True] and info["continued"].tolist() == [1.0, 0.0]
    assert info["termination"][0] == 0.0 and info["termination"][1] < 0      # floored at 0 past the seam only
    # a start on the lying frames: the root is below 0.5 m, so the continued episode ends as a fall
    env.reset()
    task.start_at(0, env.datas[0], cid, real_T + 14)
    mujoco.mj_forward(env.models[0], env.datas[0])
    env.buf.gather(0, env.datas[0], True)
    _, _, terminated, _, info = env.step(np.stack([env.datas[i].act.copy() for i in range(2)]))
    assert terminated[0] and info["continued"][0] == 1.0


def test_continuation_share_picks_continued_clips(store_dir, tmp_path):
    path = _hand_continuation(store_dir, tmp_path / "continuations.npz")
    for share, expected in ((0.0, 0), (1.0, 32)):
        env = _env(store_dir, n=32, seed=7, continuations=str(path), continuation_share=share)
        env.reset()
        assert sum(r.clip_id.endswith("~c0") for r in env.task.refs) == expected


def test_a_malformed_continuations_file_is_refused_by_name(store_dir, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="bad.npz"):
        _env(store_dir, continuations=str(bad))
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        _env(store_dir, continuations=str(tmp_path / "missing.npz"))
