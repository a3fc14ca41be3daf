"""Throughput of ``BatchEnv`` against raw MuJoCo stepping of the same model (docs/results.md, Environments).

raw: for each of n ``MjData`` on the task's model, ``ctrl = a; mj_step(model, data, 6)`` with
random actions, nothing else. env: ``BatchEnv.step`` with the same actions (observations,
rewards, auto-resets included). Both run in this process on this core, interleaved in blocks
of about 0.5 s so that clock drift or a neighbour's load hits both alike. reset_ms is the mean
time of one environment's reset (state, arena geometry, mj_forward). Also reported: the
time per env step spent outside MuJoCo's stepping (observations, rewards, resets, copies) and
inside it, since raw and env states differ (the raw humanoid lies where it fell; env episodes
restart), which moves MuJoCo's own cost per step.
"""
from __future__ import annotations

import copy
import os
import time

import mujoco
import numpy as np

from lsp_core.envs import config
from lsp_core.envs.batch import NUM_ACTIONS, BatchEnv

BLOCK_S = 0.5


def _raw_block(models, datas, actions: np.ndarray, start: int, seconds: float) -> tuple[int, int]:
    steps, k, t_end = 0, start, time.perf_counter() + seconds
    K = len(actions)
    while time.perf_counter() < t_end:
        a = actions[k % K]
        for i, (m, d) in enumerate(zip(models, datas)):
            d.ctrl[:] = a[i]
            mujoco.mj_step(m, d, config.SUBSTEPS)
        steps += 1
        k += 1
    return steps, k


def _env_block(env: BatchEnv, actions: np.ndarray, start: int, seconds: float) -> tuple[int, int, int]:
    steps, episodes, k, t_end = 0, 0, start, time.perf_counter() + seconds
    K = len(actions)
    while time.perf_counter() < t_end:
        _, _, term, trunc, _ = env.step(actions[k % K])
        episodes += int(np.count_nonzero(term | trunc))
        steps += 1
        k += 1
    return steps, episodes, k


def reset_ms(env: BatchEnv, repeats: int = 100) -> float:
    """Mean wall time (ms) of resetting one environment (no recompilation)."""
    t0 = time.perf_counter()
    for r in range(repeats):
        env._reset_env(r % env.n)
    return 1e3 * (time.perf_counter() - t0) / repeats


def _pin_to_one_core() -> tuple[set | None, int | None]:
    """Pin this process to one allowed core (Linux); returns (previous affinity, core) or (None, None)."""
    if not hasattr(os, "sched_setaffinity"):
        return None, None
    allowed = os.sched_getaffinity(0)
    core = min(allowed)
    os.sched_setaffinity(0, {core})
    return allowed, core


def bench_env(task: str, n: int = 16, seconds: float = 10.0, seed: int = 0, progress=None, composer: bool = False,
              **task_kwargs) -> dict:
    """{"task", "n", "env_steps_per_s", "raw_control_steps_per_s", "ratio", "reset_ms", ...}; steps are per env.

    The process is pinned to one core for the measurement (raw, env and, with ``composer``,
    dm_control's composer env all run there)."""
    allowed, core = _pin_to_one_core()
    try:
        result = _bench(task, n, seconds, seed, progress, **task_kwargs)
        if composer:
            result.update(bench_composer(seconds=min(5.0, seconds), seed=seed))
            result["env_vs_composer"] = round(result["env_steps_per_s"] / result["composer_steps_per_s"], 2)
    finally:
        if allowed is not None:
            os.sched_setaffinity(0, allowed)
    return {**result, "core": core}


def _bench(task: str, n: int, seconds: float, seed: int, progress, **task_kwargs) -> dict:
    env = BatchEnv(task, n, seed=seed, **task_kwargs)
    env.reset()
    models = [copy.copy(m) for m in env.models]
    datas = [copy.copy(d) for d in env.datas]
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(512, n, NUM_ACTIONS))
    raw_steps = env_steps = episodes = 0
    raw_time = env_time = 0.0
    k_raw = k_env = 0
    _env_block(env, actions, 0, 0.2)  # warm-up (reference caches, allocator)
    env.physics_s = 0.0
    while raw_time + env_time < seconds:
        block = min(BLOCK_S, max(0.05, (seconds - raw_time - env_time) / 2))
        t0 = time.perf_counter()
        s, k_raw = _raw_block(models, datas, actions, k_raw, block)
        raw_time += time.perf_counter() - t0
        raw_steps += s
        t0 = time.perf_counter()
        s, e, k_env = _env_block(env, actions, k_env, block)
        env_time += time.perf_counter() - t0
        env_steps += s
        episodes += e
        if progress is not None:
            progress(raw_time + env_time)
    env_rate = env_steps * n / env_time
    raw_rate = raw_steps * n / raw_time
    overhead_us = 1e6 * (env_time - env.physics_s) / (env_steps * n)
    return {
        "task": env.name, "n": n, "env_steps_per_s": round(env_rate, 1), "raw_control_steps_per_s": round(raw_rate, 1),
        "ratio": round(env_rate / raw_rate, 3), "reset_ms": round(reset_ms(env), 4), "episodes": episodes,
        "seconds": round(raw_time + env_time, 2),
        # wall time per env step outside MuJoCo's stepping (ctrl copy, gather, obs, reward, resets)
        "overhead_us_per_env_step": round(overhead_us, 1),
        "physics_us_per_env_step_in_env": round(1e6 * env.physics_s / (env_steps * n), 1),
        "raw_us_per_env_step": round(1e6 / raw_rate, 1),
    }


def bench_composer(seconds: float = 5.0, seed: int = 0) -> dict:
    """dm_control's composer GoToTarget with the same walker at the same rates, for context:
    {"composer_steps_per_s", "composer_reset_ms"} (one env; per-step Python observables)."""
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks import go_to_target

    from lsp_core.body import humanoid

    task = go_to_target.GoToTarget(humanoid.make_walker(), floors.Floor(), physics_timestep=config.PHYSICS_DT_S,
                                   control_timestep=config.CONTROL_DT_S)
    env = composer.Environment(task, random_state=seed, strip_singleton_obs_buffer_dim=True)
    rng = np.random.default_rng(seed)
    spec = env.action_spec()
    env.reset()
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if env.step(rng.uniform(spec.minimum, spec.maximum)).last():
            env.reset()
        steps += 1
    rate = steps / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(10):
        env.reset()
    return {"composer_steps_per_s": round(rate, 1), "composer_reset_ms": round(1e3 * (time.perf_counter() - t0) / 10, 2)}


def bench_gym_single(task: str, seconds: float = 6.0, seed: int = 0, block_s: float = 0.25, **task_kwargs) -> dict:
    """The single Gymnasium env against raw MuJoCo on one core: ``{"gym_steps_per_s", "raw_control_steps_per_s",
    "ratio", "made_steps_per_s", "made_ratio", "ratio_median", "made_ratio_median", "rounds", ...}``.

    ``gym``: ``HumanoidTaskEnv.step`` (reset when an episode ends); ``made``: the same through ``gym.make``'s
    wrappers (time limit, order enforcing, passive checker); raw: ``mj_step`` x 6 on the env's model. One round
    times a block of ``block_s`` of each, in alternating order (raw, gym, made / made, gym, raw) so a neighbour's
    load hits all three alike. ``ratio`` / ``made_ratio``: total steps/s over all rounds against raw's;
    ``*_ratio_median``: the median over rounds of the per-round ratio (robust on a loaded host). Tracking's per-clip
    references are built before timing (``references_prebuilt``), since each is a once-per-clip cost, not per step."""
    import gymnasium as gym

    from lsp_core.envs.gym_env import GYM_IDS, HumanoidTaskEnv

    allowed, core = _pin_to_one_core()
    try:
        env = HumanoidTaskEnv(task, **task_kwargs)
        made = gym.make(next(k for k, v in GYM_IDS.items() if v == env.batch_env.name), **task_kwargs)
        for e in (env, made):
            e.reset(seed=seed)
        # steady state: a clip's tracking reference is built once, at its first reset; build them all before timing
        prebuilt = sum(getattr(e.unwrapped.batch_env.task, "prebuild_references", lambda: 0)() for e in (env, made))
        model, data = copy.copy(env.batch_env.models[0]), copy.copy(env.batch_env.datas[0])
        actions = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(512, NUM_ACTIONS)).astype(np.float32)
        raw_actions = actions[:, None].astype(np.float64)
        totals = {"raw": [0, 0.0], "gym": [0, 0.0], "made": [0, 0.0]}

        def run(name, block):
            steps, t0 = 0, time.perf_counter()
            if name == "raw":
                steps, _ = _raw_block([model], [data], raw_actions, totals[name][0], block)
            else:
                e = env if name == "gym" else made
                while time.perf_counter() - t0 < block:
                    _, _, term, trunc, _ = e.step(actions[(totals[name][0] + steps) % 512])
                    if term or trunc:
                        e.reset()
                    steps += 1
            dt = time.perf_counter() - t0
            totals[name][0] += steps
            totals[name][1] += dt
            return steps / dt

        for name in totals:
            run(name, 0.1)                                   # warm-up
        totals = {k: [0, 0.0] for k in totals}
        env.batch_env.physics_s = 0.0
        per_round: list[dict] = []
        while sum(t for _, t in totals.values()) < seconds:
            order = list(totals) if len(per_round) % 2 == 0 else list(totals)[::-1]
            per_round.append({name: run(name, min(block_s, seconds / 6)) for name in order})
        rate = {k: n / t for k, (n, t) in totals.items()}
    finally:
        if allowed is not None:
            os.sched_setaffinity(0, allowed)
    median = {k: float(np.median([r[k] / r["raw"] for r in per_round])) for k in ("gym", "made")}
    return {"task": env.batch_env.name, "gym_steps_per_s": round(rate["gym"], 1), "made_steps_per_s": round(rate["made"], 1),
            "raw_control_steps_per_s": round(rate["raw"], 1), "ratio": round(rate["gym"] / rate["raw"], 3),
            "made_ratio": round(rate["made"] / rate["raw"], 3), "ratio_median": round(median["gym"], 3),
            "made_ratio_median": round(median["made"], 3), "rounds": len(per_round),
            "seconds": round(sum(t for _, t in totals.values()), 2),
            "overhead_us_per_step": round(1e6 / rate["gym"] - 1e6 / rate["raw"], 1),
            "physics_us_per_step_in_gym": round(1e6 * env.batch_env.physics_s / max(1, totals["gym"][0]), 1),
            "references_prebuilt": prebuilt, "core": core}
