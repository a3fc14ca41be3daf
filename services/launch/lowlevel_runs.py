"""Measured runs of the distributed low-level setup (docs/results.md, Bus and pool): ``lsp bench bus``,
``lsp bench pool``, ``lsp train lowlevel`` (and its evaluation on fixed seeds), ``lsp demo``'s step.

Every figure is measured in the same run as its baseline and reported as a ratio to it.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np

from lsp_core.lowlevel.policy import weights_from_checkpoint
from lsp_core.lowlevel.presets import LOWLEVEL_RUN_SIZES
from lsp_core.runio import save_png
from services.launch.supervisor import Supervisor, free_port, lsp_argv, make_children, supervise

log = logging.getLogger("lsp.lowlevel")
TRACKING_DIMS = {"obs_policy_dim": 252, "extra_dim": 15, "act_dim": 56, "terms": 5}   # proprio 218 + z 32 + xy 2


def synthetic_unroll(envs: int, steps: int = 32, seed: int = 0) -> dict:
    """An unroll with the tracking task's sizes (random contents) for bus benchmarks."""
    rng = np.random.default_rng(seed)
    d = TRACKING_DIMS
    return dict(obs_policy=rng.standard_normal((steps + 1, envs, d["obs_policy_dim"]), dtype=np.float32),
                obs_value_extra=rng.standard_normal((steps + 1, envs, d["extra_dim"]), dtype=np.float32),
                actions=rng.standard_normal((steps, envs, d["act_dim"]), dtype=np.float32),
                rewards=rng.random((steps, envs, d["terms"]), dtype=np.float32),
                terminated=np.zeros((steps, envs), bool), truncated=np.zeros((steps, envs), bool),
                reward_names=[f"r{i}" for i in range(d["terms"])], episode_lengths=[], episode_returns=[])


def _bench_publisher(endpoint: str, run: str, actor_id: int, envs: int, seconds: float, done) -> None:
    """Child process of :func:`bench_bus`: publish unrolls for ``seconds``; ack every weights message it decodes."""
    import msgpack

    from lsp_core import wire
    from services.bus.session import Bus, BusConfig, ZenohTrajectorySink

    with Bus(BusConfig(connect=[endpoint], run=run), "actor", str(actor_id)) as bus:
        ack = bus.declare(bus.session.declare_publisher("bench/ack"))

        def on_weights(sample) -> None:
            msg = wire.decode(sample.payload.to_bytes(), expect="weights")
            ack.put(msgpack.packb({"actor": actor_id, "version": msg["version"], "t": time.monotonic()}))
        bus.declare(bus.session.declare_subscriber("weights/bench", on_weights))
        sink = ZenohTrajectorySink(bus, actor_id)
        unroll = {**synthetic_unroll(envs, seed=actor_id), "actor_id": actor_id, "policy_version": 0}
        end, seq = time.monotonic() + seconds, 0
        while time.monotonic() < end:
            sink.put({**unroll, "seq": seq})
            seq += 1
        done.wait(60)


def bench_bus(num_actors: int, envs_per_actor: int, seconds: float, hidden: int) -> dict:
    """Unroll messages/s and MB/s from actor processes through a router to a validating learner,
    then the weight broadcast latency (publish -> decoded in every actor) of the hidden x 4 D2RL policy."""
    import msgpack

    from lsp_core.models.d2rl import GaussianPolicy
    from services.bus.session import Bus, BusConfig, TrajectoryInbox, WeightsServer

    endpoint, run = f"tcp/127.0.0.1:{free_port()}", "benchbus"
    router = Supervisor([_router_child(endpoint, run)])
    router.start()
    ctx = mp.get_context("spawn")
    done = ctx.Event()
    warmup_s = 1.5
    procs = [ctx.Process(target=_bench_publisher, args=(endpoint, run, i, envs_per_actor, seconds + warmup_s, done))
             for i in range(num_actors)]
    try:
        with Bus(BusConfig(connect=[endpoint], run=run), "learner", "bench") as bus:
            inbox, acks = TrajectoryInbox(bus, capacity=16), []     # validated and counted; old ones dropped
            on_ack = lambda sample: acks.append(msgpack.unpackb(sample.payload.to_bytes()))  # noqa: E731
            bus.declare(bus.session.declare_subscriber("bench/ack", on_ack))
            server = WeightsServer(bus, "bench")
            for p in procs:
                p.start()
            _wait_for(lambda: inbox.counts["received"] > 0, 60)
            time.sleep(warmup_s)
            c0, t0 = dict(inbox.counts), time.monotonic()
            time.sleep(seconds)
            c1, t1 = dict(inbox.counts), time.monotonic()
            policy = GaussianPolicy(TRACKING_DIMS["obs_policy_dim"], TRACKING_DIMS["act_dim"], hidden, 4)
            params = {k: v.detach().numpy() for k, v in policy.state_dict().items()}
            latencies, size = [], 0
            for version in range(1, 6):
                start = time.monotonic()
                size = server.publish(version, policy.arch(), params)
                _wait_for(lambda: sum(a["version"] == version for a in acks) >= num_actors, 30)
                latencies += [a["t"] - start for a in acks if a["version"] == version]
            encode_s = _time(lambda: server.publish(99, policy.arch(), params), repeat=3)
            torch_params = sum(v.numel() for v in policy.state_dict().values())
    finally:
        done.set()
        for p in procs:
            p.join(10)
        router.stop()
    dt = t1 - t0
    msgs = c1.get("received", 0) - c0.get("received", 0)
    mbytes = (c1.get("bytes", 0) - c0.get("bytes", 0)) / 1e6
    return {"actors": num_actors, "envs_per_actor": envs_per_actor, "unroll_msgs_per_s": msgs / dt,
            "unroll_mb_per_s": mbytes / dt,
            "unroll_kb": 1e3 * mbytes / max(msgs, 1), "dropped_bad": c1.get("dropped_bad", 0),
            "weights_mb": size / 1e6, "policy_params": torch_params, "weights_encode_publish_ms": 1e3 * encode_s,
            "weights_latency_ms_median": 1e3 * float(np.median(latencies)) if latencies else None,
            "weights_latency_ms_max": 1e3 * float(np.max(latencies)) if latencies else None,
            "load_avg_1min": os.getloadavg()[0]}


def _router_child(endpoint: str, run: str):
    from services.launch.supervisor import ChildSpec

    return ChildSpec("router", lsp_argv("router", "--listen", endpoint, "--namespace", run))


def _wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _time(fn, repeat: int) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


class _CountingSink:
    """TrajectorySink that encodes each unroll (as the bus sink does) and counts it, publishing nothing."""

    def __init__(self) -> None:
        self.messages = 0

    def ready(self) -> bool:
        return True

    def put(self, unroll: dict) -> None:
        from lsp_core import wire

        wire.encode("unroll", **unroll)
        self.messages += 1


def _policy_weights(spec, preset: str) -> dict:
    from services.learner.service import make_vmpo

    learner, _ = make_vmpo(spec, preset, {}, 0)
    arch, params = learner.policy_weights()
    return {"version": 0, "arch": arch, "params": params}


def tracking_argv(task: str, store, task_kwargs: dict) -> list[str]:
    """The env flags that give child processes the same task, store and latents (VAE run) as ``task_kwargs``."""
    argv = ["--task", task, "--data", str(store), "--latents", "yes" if task_kwargs.get("use_latents") else "no"]
    if task_kwargs.get("vae_run"):
        argv += ["--vae-run-dir", str(task_kwargs["vae_run"])]
    if task_kwargs.get("continuations"):
        argv += ["--continuations", str(task_kwargs["continuations"])]
    return argv


CONTINUATIONS_NAME = "continuations.npz"


def ensure_continuations(run_dir: Path, store, vae_run, prior_run, horizon_steps: int | None = None,
                         name: str = CONTINUATIONS_NAME) -> Path:
    """``run_dir/<name>``: the long-horizon references of ``lsp train lowlevel --long-horizon`` (continuations.npz),
    sampled once (every clip of the store, train and held-out) and kept, so a resumed run trains on the same ones."""
    import dataclasses

    from lsp_core.highlevel.pretrained import load_frozen
    from lsp_core.lowlevel.continuations import ContinuationConfig, generate_continuations, save_continuations
    from lsp_core.mocap import ClipStore

    path = Path(run_dir) / name
    if path.exists():
        log.info("long horizon: reusing %s", path)
        return path
    vae, prior = load_frozen(vae_run, prior_run)
    cfg = ContinuationConfig()
    if horizon_steps:
        cfg = dataclasses.replace(cfg, horizon_steps=int(horizon_steps))
    start = time.monotonic()
    cont = generate_continuations(vae.eval(), prior.eval(), ClipStore(store).with_latents(vae_run), cfg,
                                  log=lambda m: print(m, flush=True))
    save_continuations(path, cont)
    print(f"long horizon: {len(cont)} continuations of {cfg.horizon_steps} frames in {time.monotonic() - start:.1f} s "
          f"-> {path}", flush=True)
    return path

EVAL_CONTINUATIONS_NAME = "eval_continuations.npz"


def evaluation_continuations(run_dir: Path, store, vae_run, prior_run, horizon_steps: int | None = None) -> Path | None:
    """The continuations that ``lsp eval lowlevel`` and ``lsp render --source prior`` drive pi_lo with: the run's own
    (trained ``--long-horizon``), else ones sampled once into ``run_dir/eval_continuations.npz``; None without a
    prior to sample from."""
    own = Path(run_dir) / CONTINUATIONS_NAME
    if own.exists():
        return own
    if not (Path(run_dir) / EVAL_CONTINUATIONS_NAME).exists() and not (Path(prior_run) / "prior.pt").exists():
        return None
    return ensure_continuations(run_dir, store, vae_run, prior_run, horizon_steps, name=EVAL_CONTINUATIONS_NAME)


def measure_env_and_actor(store, task_kwargs: dict, task: str, envs_per_actor: int, preset: str, seconds: float) -> dict:
    """Same-run baselines on one core: the ``lsp bench env`` figure (BatchEnv steps/s with random
    actions, and raw mj_step) and one actor loop (policy inference, unroll assembly, encoding) without the bus."""
    import threading

    import torch

    from lsp_core.envs.bench import bench_env
    from services.actors.lowlevel import ActorConfig, InMemoryWeights, make_envs, obs_spec_from_env, run_actor

    torch.set_num_threads(1)
    env_kwargs = {**task_kwargs, **({"store": str(store)} if store is not None else {})}
    env_bench = bench_env(task, n=envs_per_actor, seconds=seconds, **env_kwargs)
    envs = make_envs(task, envs_per_actor, 0, store, **task_kwargs)
    source, stop, sink = InMemoryWeights(), threading.Event(), _CountingSink()
    source.set(**_policy_weights(obs_spec_from_env(envs), preset))
    cfg = ActorConfig(actor_id=0, envs_per_actor=envs_per_actor)
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if allowed:
        os.sched_setaffinity(0, {min(allowed)})          # one core, as bench env measures
    timer = threading.Timer(seconds, stop.set)
    try:
        start = time.perf_counter()
        timer.start()
        run_actor(cfg, envs, source, sink, stop)
        actor_sps = sink.messages * cfg.unroll_len * envs_per_actor / (time.perf_counter() - start)
    finally:
        if allowed:
            os.sched_setaffinity(0, allowed)
    return {"env_steps_per_s_single_core": env_bench["env_steps_per_s"],
            "raw_control_steps_per_s_single_core": env_bench["raw_control_steps_per_s"], "actor_steps_per_s_no_bus": actor_sps}


def _learner_counters(monitor) -> dict:
    snap = monitor.snapshot()
    learner = next((s for s in snap["services"] if s["role"] == "learner" and s["alive"]), {})
    return {"t": time.monotonic(), "env_steps": learner.get("learner/env_steps", 0),
            "updates": learner.get("learner/updates", 0),
            "actors": snap["num_actors_alive"], "dropped_overflow": learner.get("learner/dropped_overflow", 0),
            "dropped_bad": learner.get("learner/dropped_bad", 0), "dropped_stale": learner.get("learner/dropped_stale", 0),
            "dropped_buffer_full": learner.get("learner/dropped_buffer_full", 0)}


def bench_pool(args, store, task_kwargs: dict, extra_learner_args: tuple[str, ...] = ()) -> dict:
    """``lsp bench pool``: the pool's total env steps/s as ingested and validated by the learner
    (``--train``: while V-MPO trains), against same-run single-core baselines; learner memory growth."""
    import psutil

    from services.bus.session import Bus, BusConfig
    from services.launch.supervisor import StatusMonitor, env_argv

    baseline = measure_env_and_actor(store, task_kwargs, args.task, args.envs_per_actor, args.preset,
                                     min(5.0, args.seconds / 3))
    endpoint, run = f"tcp/127.0.0.1:{free_port()}", f"benchpool{os.getpid()}"
    run_dir = Path("runs") / run
    learner_args = ["--preset", args.preset] + ([] if args.train else ["--no-train"]) + list(extra_learner_args)
    env_args = env_argv(args) if store is None else tracking_argv(args.task, store, task_kwargs)
    sup = Supervisor(make_children(run, endpoint, run_dir, args.actors, args.envs_per_actor, env_args, learner_args))
    sup.start()
    try:
        with Bus(BusConfig(connect=[endpoint], run=run), "status", "benchpool") as bus:
            monitor = StatusMonitor(bus)
            def flowing() -> bool:
                return _learner_counters(monitor)["env_steps"] > 0 and monitor.snapshot()["num_actors_alive"] == args.actors
            _wait_for(flowing, 120)
            time.sleep(3.0)
            learner_proc = psutil.Process(sup.children["learner"].proc.pid)
            first, rss = _learner_counters(monitor), [learner_proc.memory_info().rss]
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                time.sleep(min(1.0, max(0.0, end - time.monotonic())))
                rss.append(learner_proc.memory_info().rss)
            last = _learner_counters(monitor)
    finally:
        sup.stop()
    dt = max(last["t"] - first["t"], 1e-9)
    pool_sps = (last["env_steps"] - first["env_steps"]) / dt
    env1 = baseline["env_steps_per_s_single_core"]
    return {"actors": args.actors, "envs_per_actor": args.envs_per_actor, "total_envs": args.actors * args.envs_per_actor,
            "train": bool(args.train), "preset": args.preset, "env_steps_per_s": pool_sps, **baseline,
            "ratio_vs_n_x_single_core_env": pool_sps / (args.actors * env1),
            "bus_overhead_per_actor": 1.0 - (pool_sps / args.actors) / baseline["actor_steps_per_s_no_bus"],
            "learner_updates_per_s": (last["updates"] - first["updates"]) / dt,
            "learner_rss_mb_start": rss[0] / 1e6, "learner_rss_mb_end": rss[-1] / 1e6, "learner_rss_mb_max": max(rss) / 1e6,
            "learner_rss_growth_mb_second_half": (rss[-1] - rss[len(rss) // 2]) / 1e6,
            "learner_dropped_buffer_full": last["dropped_buffer_full"],
            "dropped_overflow": last["dropped_overflow"], "dropped_bad": last["dropped_bad"],
            "dropped_stale": last["dropped_stale"], "measured_s": dt, "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0]}     # other work on the machine skews every ratio


def bench_loop(args, store, task_kwargs: dict) -> dict:
    """``lsp bench loop``: the pool while V-MPO trains with the training's learner flags (``LEARNER_ARGS``): env steps/s
    the learner consumes, against raw MuJoCo mj_step on every core of this host (the single-core figure measured
    in the same run, times the cores), and their ratio."""
    import argparse

    pool_args = argparse.Namespace(**{**vars(args), "train": True})
    learner_flags = tuple(LEARNER_ARGS.get(args.preset, []))
    out = bench_pool(pool_args, store, task_kwargs, learner_flags)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    raw_all = cores * out["raw_control_steps_per_s_single_core"]
    return {"env_steps_per_s_consumed": out["env_steps_per_s"], "raw_mujoco_steps_per_s_all_cores": raw_all,
            "ratio_vs_raw_mujoco": out["env_steps_per_s"] / raw_all, "cores": cores,
            "learner_updates_per_s": out["learner_updates_per_s"], "learner_flags": list(learner_flags), "pool": out}


LOWLEVEL_DEFAULTS = LOWLEVEL_RUN_SIZES     # per preset: envs per actor and run length (lsp_core.lowlevel.presets)
# The cpu preset keeps a checkpoint every 2 minutes (the curve of `lsp eval lowlevel --curve`).
# Its learner reuses each batch 3 times: measured on the loaded 2-core host, one update (0.9 s) takes a seventh of
# the time the actor needs to collect its 1024 steps (6.4 s), so the learner would otherwise sit idle.
LEARNER_ARGS = {"cpu": ["--checkpoint-every-s", "120", "--keep-checkpoints", "40", "--reuse", "3"]}
WARMSTART_NAME = "warmstart.pt"
EVAL_SEED = 12345


def rollout_rewards(weights: dict, store, task_kwargs: dict, task: str = "tracking", num_envs: int = 16,
                    max_steps: int = 200, seed: int = EVAL_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic (mean-action) rollouts on fixed seeds, each env's first episode only (until early
    termination, its end, or ``max_steps``). Returns rewards [T, n] and alive [T, n] (step t was taken)."""
    import torch

    from services.actors.lowlevel import POLICY_KEYS, flatten_obs, load_policy, make_envs

    torch.set_num_threads(1)
    policy = load_policy(weights)
    envs = make_envs(task, num_envs, seed, store, **task_kwargs)
    obs = envs.reset()
    running = np.ones(num_envs, bool)
    rewards, alive = np.zeros((max_steps, num_envs)), np.zeros((max_steps, num_envs), bool)
    for t in range(max_steps):
        with torch.no_grad():
            mean, _ = policy(torch.from_numpy(flatten_obs(obs, POLICY_KEYS)))
        obs, reward, terminated, truncated, _ = envs.step(np.clip(mean.numpy(), -1, 1))
        rewards[t], alive[t] = reward, running
        running = running & ~(terminated | truncated)
        if not running.any():
            break
    return rewards, alive


def compare_policies(before: dict, after: dict, store, task_kwargs: dict, task: str = "tracking", max_steps: int = 200,
                     num_envs: int = 16) -> dict:
    """The learning check on fixed evaluation seeds (same clips and start frames for both policies):
    mean episode length before early termination, mean per-step reward over each policy's own
    episodes, and the per-step reward on the steps both policies were alive (a paired comparison:
    later steps of an episode are harder to track, so longer episodes lower the unpaired mean)."""
    r0, a0 = rollout_rewards(before, store, task_kwargs, task, num_envs, max_steps)
    r1, a1 = rollout_rewards(after, store, task_kwargs, task, num_envs, max_steps)
    both = a0 & a1
    out = {"before": {"episode_length": float(a0.sum(0).mean()), "reward_per_step": float((r0 * a0).sum() / a0.sum()),
                      "reward_per_step_paired": float((r0 * both).sum() / both.sum()), "version": before["version"]},
           "after": {"episode_length": float(a1.sum(0).mean()), "reward_per_step": float((r1 * a1).sum() / a1.sum()),
                     "reward_per_step_paired": float((r1 * both).sum() / both.sum()), "version": after["version"]},
           "eval": {"seed": EVAL_SEED, "episodes": num_envs, "max_steps": max_steps}}
    b, a = out["before"], out["after"]
    out["improved"] = bool(a["episode_length"] >= 1.3 * b["episode_length"]
                           and a["reward_per_step_paired"] >= b["reward_per_step_paired"] + 0.03)
    return out


def plot_learning_curve(metrics_path: Path, out_png: Path) -> Path | None:
    """PNG of rollout reward per step and episode length against learner updates (from metrics.jsonl)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lsp_core.runio import read_metrics

    rows = [r for r in read_metrics(metrics_path) if "rollout/reward_per_step" in r and "learner/updates" in r]
    if not rows:
        return None
    x = [r["learner/updates"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].plot(x, [r["rollout/reward_per_step"] for r in rows])
    axes[0].set(xlabel="learner updates", ylabel="reward per step (actors)", title="CoMic reward (max 1.45)")
    axes[1].plot(x, [r.get("rollout/episode_length", float("nan")) for r in rows])
    axes[1].set(xlabel="learner updates", ylabel="episode length (steps)", title="episode length before termination")
    fig.tight_layout()
    return save_png(fig, out_png)


def prepare_warm_start(run_dir: Path, store, task_kwargs: dict, cfg=None, overrides: dict | None = None) -> dict | None:
    """The cpu preset's first stage (``lsp_core.lowlevel.warmstart``), in this process on one thread: the
    untrained learner as version 0 (the baseline), then the warm-started one as version 1 (also kept as
    ``warmstart.pt``), which the V-MPO learner resumes from. Skipped (None) when the run has checkpoints."""
    import torch

    from lsp_core.lowlevel.warmstart import WarmStartConfig, warm_start
    from lsp_core.runio import save_torch, write_json
    from services.actors.lowlevel import make_envs, obs_spec_from_env
    from services.learner.service import Checkpoints, make_vmpo

    checkpoints = Checkpoints(run_dir / "checkpoints", 1 << 30)
    if checkpoints.paths():
        log.info("warm start: %s has checkpoints; resuming from the newest", run_dir)
        return None
    torch.set_num_threads(1)
    cfg = cfg or WarmStartConfig()
    envs = make_envs("tracking", cfg.envs, cfg.seed, store, **task_kwargs)
    learner, _ = make_vmpo(obs_spec_from_env(envs), "cpu", overrides or {}, 0, seed=0)    # the learner service's seed
    checkpoints.save(learner.state_dict(), 0)
    start = time.monotonic()
    stats = warm_start(learner, envs, cfg, log=lambda m: print(m, flush=True))
    learner.version = 1
    state = learner.state_dict()
    save_torch(run_dir / WARMSTART_NAME, state)
    checkpoints.save(state, 1)
    stats["warmstart/wall_s"] = round(time.monotonic() - start, 1)
    write_json(run_dir / "warmstart.json", {"config": cfg, "stats": stats})
    return stats


LOG_HINTS = ("error", "traceback", "exception", "refused", "warning", "cannot", "failed", "no router", "killed")


def log_excerpt(logs_dir: Path, lines_per_log: int = 6) -> str:
    """The lines of each child's log in ``logs_dir`` that say why a run went wrong: its error, warning and
    traceback lines (else its last lines), each prefixed with the log's name, so a failure message quotes them."""
    out = []
    for path in sorted(Path(logs_dir).glob("*.log")):
        text = path.read_text(errors="replace").splitlines()
        hits = [line for line in text if any(h in line.lower() for h in LOG_HINTS)]
        for line in (hits or text)[-lines_per_log:]:
            out.append(f"  {path.name}: {line.rstrip()}")
    return "\n".join(out) if out else f"  (no logs in {logs_dir})"


def _check_progress(run_dir: Path, snap: dict, updates: int | None, seconds: float | None, hang_guard: bool) -> None:
    """With ``hang_guard`` (``seconds`` only guards against a hang, the budget is ``updates``): the run reached its
    updates, else RuntimeError naming how far it got, the logs and their relevant lines."""
    done = snap.get("learner_updates") or 0
    if hang_guard and updates and done < updates:
        raise RuntimeError(f"the low-level run made {done} of its {updates} learner updates before the {seconds:g} s "
                           f"hang guard ({snap.get('num_actors_alive', 0)} actors alive); from {run_dir / 'logs'}:\n"
                           + log_excerpt(run_dir / "logs"))


def train_lowlevel(args, store, task_kwargs: dict, evaluate_steps: int = 200, hang_guard: bool = False) -> dict:
    """``lsp train lowlevel``: router, V-MPO learner and ``--actors`` actor processes through the router for
    ``--updates`` or ``--seconds``; then the untrained (version 0) and final policies on fixed eval seeds.
    ``args.set`` (``--set KEY=VALUE``, checked by the CLI before the store opens) goes to the warm start's networks
    and, as flags, to the learner. With ``hang_guard`` the budget is ``--updates`` alone and ``--seconds`` only
    guards against a hang: reaching it first is an error that quotes the children's logs (the demo's use)."""
    from services.bus.session import BusConfig
    from services.launch.supervisor import env_argv
    from services.learner.service import parse_set_flags

    defaults = LOWLEVEL_DEFAULTS[args.preset]
    envs_per_actor = args.envs_per_actor or defaults["envs_per_actor"]
    seconds = args.seconds if args.seconds is not None else (None if args.updates else defaults["seconds"])
    run_dir = Path(args.run_dir or Path("runs") / f"lowlevel_{args.preset}")
    endpoint, run = f"tcp/127.0.0.1:{free_port()}", f"lowlevel{os.getpid()}"
    set_flags = list(getattr(args, "set", None) or [])
    overrides = parse_set_flags(set_flags)
    learner_args = ["--preset", args.preset, *LEARNER_ARGS.get(args.preset, ["--checkpoint-every-s", "30"]),
                    *(flag for item in set_flags for flag in ("--set", item))]
    if args.preset == "cpu":
        from lsp_core.lowlevel.warmstart import WarmStartConfig

        chosen = {"samples": getattr(args, "warmstart_samples", None), "steps": getattr(args, "warmstart_steps", None)}
        prepare_warm_start(run_dir, store, task_kwargs, WarmStartConfig(seed=getattr(args, "seed", 0) or 0,
                                                                      **{k: v for k, v in chosen.items() if v}),
                           overrides=overrides)
    env_args = env_argv(args) if store is None else tracking_argv(args.task, store, task_kwargs)
    env_args += ["--seed", str(getattr(args, "seed", 0))]      # learner and actors (actors add their id)
    sup = Supervisor(make_children(run, endpoint, run_dir, args.actors, envs_per_actor, env_args, learner_args))
    sup.start()
    start = time.monotonic()
    try:
        until = (lambda snap: snap["learner_updates"] >= args.updates) if args.updates else None
        snap = supervise(sup, BusConfig(connect=[endpoint], run=run), seconds, until=until, every_s=5.0)
    finally:
        sup.stop()
    wall_s = time.monotonic() - start
    from services.learner.service import Checkpoints

    paths = Checkpoints(run_dir / "checkpoints", 1 << 30).paths()
    if not paths:
        raise RuntimeError(f"the learner wrote no checkpoint under {run_dir / 'checkpoints'} in {wall_s:.0f} s; "
                           f"from {run_dir / 'logs'}:\n" + log_excerpt(run_dir / "logs"))
    _check_progress(run_dir, snap, args.updates, seconds, hang_guard)
    final = weights_from_checkpoint(paths[0])
    baseline = weights_from_checkpoint(paths[-1]) if paths[-1].name.endswith("_000000000.pt") else None
    result = {"run_dir": str(run_dir), "preset": args.preset, "actors": args.actors, "envs_per_actor": envs_per_actor,
              "wall_s": round(wall_s, 1), "final_version": final["version"], "final_checkpoint": str(paths[0]),
              "env_steps_per_s": snap.get("env_steps_per_s"), "learner_updates": snap.get("learner_updates")}
    if baseline is None:
        raise RuntimeError(f"no version-0 checkpoint in {run_dir / 'checkpoints'} (the run resumed from an older one?)")
    result.update(compare_policies(baseline, final, store, task_kwargs, args.task, max_steps=evaluate_steps))
    png = plot_learning_curve(run_dir / "metrics.jsonl", run_dir / "plots" / "lowlevel_learning_curve.png")
    result["learning_curve_png"] = str(png) if png else None
    from lsp_core.runio import write_json

    write_json(run_dir / "lowlevel_result.json", result)
    return result
