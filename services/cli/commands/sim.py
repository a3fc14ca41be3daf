"""Humanoid simulation commands: ``lsp render``, ``lsp bench env`` and the demo's task episodes (docs/envs.md)."""
from __future__ import annotations

from pathlib import Path

from services.cli.common import add_data_flag, print_json, resolve_data

TASKS = ("tracking", "gototargets", "gaps", "butterflies", "stairs", "gotosphere")


def register(cli) -> None:
    p = cli.top("render", cmd_render, help="render an episode of a humanoid task to a PNG strip, GIF or MP4",
                example="lsp render --task gototargets --policy random --out ep.png")
    p.add_argument("--task", required=True, choices=TASKS, help="humanoid task (docs/envs.md)")
    p.add_argument("--policy", default="random", help="'random' or a checkpoint with a low-level policy (arch + params)")
    p.add_argument("--out", required=True, help="output file: .png (strip of frames), .gif or .mp4 (needs ffmpeg)")
    p.add_argument("--steps", type=int, default=150, help="control steps to run (0.03 s each)")
    p.add_argument("--every", type=int, default=3, help="keep every k-th frame")
    p.add_argument("--seed", type=int, default=0, help="env and random-policy seed")
    add_data_flag(p, help="clip store for --task tracking (default: $LSP_DATA)")
    g = p.add_argument_group("pi_lo (--task tracking)", "play a V-MPO low level on held-out clips or under prior latents")
    g.add_argument("--lowlevel-run-dir", default=None, metavar="DIR",
                   help="low-level run, model bundle or learner_*.pt to play (e.g. models/lowlevel_cpu; default: none)")
    g.add_argument("--vae-run-dir", default=None, metavar="DIR",
                   help="the VAE run whose latents feed pi_lo (default: --lowlevel-run-dir when it is a bundle)")
    g.add_argument("--source", default="heldout", choices=["heldout", "prior"],
                   help="heldout: the longest held-out --tag clip from its first frame; prior: a held-out clip's end, "
                        "then the prior's latents until a fall (default heldout)")
    g.add_argument("--tag", default="walk", help="clip tag for --source heldout (default walk)")

    b = cli.command("bench", "env", cmd_bench_env, help="BatchEnv steps/s vs raw mj_step on the same model (one JSON line)",
                    example="lsp bench env --task tracking --n 16 --seconds 6 --json")
    b.add_argument("--task", required=True, choices=TASKS, help="humanoid task (docs/envs.md)")
    b.add_argument("--n", type=int, default=16, help="environments per batch")
    b.add_argument("--seconds", type=float, default=10.0, help="total measuring time, raw and env interleaved")
    b.add_argument("--seed", type=int, default=0, help="env seed")
    b.add_argument("--json", action="store_true", help="print only the JSON object")
    b.add_argument("--gym", action="store_true", help="measure the single Gymnasium env (gym.make) instead of "
                   "BatchEnv, against raw mj_step on one core (default: off)")
    b.add_argument("--composer", action="store_true",
                   help="also time dm_control's composer GoToTarget with the same walker (context, 1 env)")
    add_data_flag(b, help="clip store for --task tracking (default: $LSP_DATA)")


def _task_kwargs(task: str, data: str | None) -> dict:
    if task != "tracking":
        return {}
    from lsp_core.mocap.store import ClipStore

    store = ClipStore(resolve_data(data))
    return {"store": str(store.path), "split": "all", "use_latents": False}  # latents belong to a VAE run: zeros here


def _load_policy(spec: str):
    """'random' -> uniform actions; else a checkpoint holding {"arch", "params"} (maybe under "policy")."""
    import numpy as np

    if spec == "random":
        rng = np.random.default_rng(0)
        return lambda obs: rng.uniform(-1.0, 1.0, size=(len(obs["proprio"]), 56))
    import torch

    from lsp_core.envs.render import zero_latent_policy
    from lsp_core.models.d2rl import policy_from_arch
    from lsp_core.runio import load_torch

    path = Path(spec)
    if not path.exists():
        raise SystemExit(f"--policy {spec}: no such checkpoint (or pass 'random')")
    ckpt = load_torch(path)
    weights = ckpt.get("policy", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(weights, dict) or "arch" not in weights or "params" not in weights:
        raise SystemExit(f"--policy {spec}: expected a checkpoint with 'arch' and 'params' (optionally under 'policy')")
    policy = policy_from_arch(weights["arch"])
    policy.load_state_dict({k: torch.as_tensor(np.asarray(v)) for k, v in weights["params"].items()})
    return zero_latent_policy(policy.eval())


def cmd_render(args) -> int:
    from lsp_core.envs import BatchEnv
    from lsp_core.envs.render import Renderer, gl_available, record_episode, save_frames

    ok, message = gl_available()
    if not ok:
        print(f"lsp render: skipped: {message}")
        return 0
    args.out = _render_target(Path(args.out))
    if args.lowlevel_run_dir:
        return _render_lowlevel(args)
    env = BatchEnv(args.task, 1, seed=args.seed, **_task_kwargs(args.task, args.data))
    renderer = Renderer(env)
    result = record_episode(env, _load_policy(args.policy), args.steps, every=max(1, args.every), renderer=renderer)
    out = save_frames(result.pop("frames"), args.out)
    renderer.close()
    print(f"wrote {out}: {result['steps']} steps, return {result['return']:.3f}")
    return 0


def _render_lowlevel(args) -> int:
    """``lsp render --task tracking --lowlevel-run-dir DIR``: pi_lo on a held-out clip or under prior latents."""
    from lsp_core.envs import BatchEnv, make_config
    from lsp_core.envs.render import Renderer, save_frames
    from lsp_core.lowlevel.evaluate import policy_controller
    from lsp_core.lowlevel.policy import load_frozen_lowlevel
    from lsp_core.lowlevel.watch import longest_clip, play
    from services.cli.common import ConfigError

    if args.task != "tracking":
        raise ConfigError(f"--lowlevel-run-dir plays pi_lo on --task tracking, not {args.task!r}")
    run = Path(args.lowlevel_run_dir)
    vae_run = Path(args.vae_run_dir) if args.vae_run_dir else run
    if not (vae_run / "vae.pt").exists():
        raise ConfigError(f"--vae-run-dir {vae_run}: no vae.pt (name the VAE whose latents feed this pi_lo)")
    store = _task_kwargs("tracking", args.data)["store"]
    try:
        policy, version = load_frozen_lowlevel(run)
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigError(f"--lowlevel-run-dir {run}: {exc}") from None
    kwargs = {"store": store, "split": "valid", "use_latents": True, "vae_run": str(vae_run.resolve())}
    if args.source == "prior":
        from services.launch.lowlevel_runs import evaluation_continuations

        cont = evaluation_continuations(run, store, vae_run, vae_run)
        if cont is None:
            raise ConfigError(f"--source prior: no prior.pt in {vae_run} to sample continuations from")
        kwargs.update(continuations=str(cont.resolve()), continuation_share=1.0)
    try:
        env = BatchEnv(make_config("tracking", **kwargs), 1, seed=args.seed)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigError(f"lsp render: {exc}") from None
    task = env.task
    if args.source == "prior":
        continued = [k for k in range(len(task.clip_ids)) if task.seams[k] < task.frames[k]]
        k = continued[args.seed % len(continued)]
        start = (task.clip_ids[k], int(task.seams[k]) - 1)
    else:
        start = (longest_clip(task, args.tag), 0)
    renderer = Renderer(env)
    result = play(env, policy_controller(policy), start, args.steps, renderer, every=max(1, args.every))
    out = save_frames(result.pop("frames"), args.out, fps=33.3 / max(1, args.every))
    renderer.close()
    end = "fell / terminated" if result["terminated"] else "still up"
    print(f"wrote {out}: pi_lo v{version}, {args.source} latents from {start[0]} frame {start[1]}, {result['steps']} "
          f"steps ({end}), reward/step {result['reward_per_step']:.3f}")
    return 0


def _render_target(out: Path) -> Path:
    """Checked before simulating: a known suffix, and ffmpeg for .mp4 (without it: the same name as .gif, said so)."""
    import shutil

    from services.cli.common import ConfigError

    suffix = out.suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise ConfigError(f"--out {out}: use .png (a strip of frames), .gif or .mp4")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        gif = out.with_suffix(".gif")
        print(f"lsp render: ffmpeg is not on PATH, so writing {gif} instead of {out} "
              "(apt-get install -y ffmpeg for .mp4)", flush=True)
        return gif
    return out


def cmd_bench_env(args) -> int:
    import torch

    from lsp_core.envs.bench import bench_env

    torch.set_num_threads(1)
    kwargs = _task_kwargs(args.task, args.data)
    if not args.json:
        print(f"bench env {args.task}: n={args.n}, {args.seconds} s (raw mj_step and BatchEnv interleaved)", flush=True)
    if args.gym:
        from lsp_core.envs.bench import bench_gym_single

        print_json(bench_gym_single(args.task, seconds=args.seconds, seed=args.seed, **kwargs))
        return 0
    result = bench_env(args.task, n=args.n, seconds=args.seconds, seed=args.seed, composer=args.composer, **kwargs)
    print_json(result)
    return 0


def demo_tasks(args, out_dir: Path) -> dict:
    """A short random-policy episode per task (tracking if the demo's store exists), rendered where GL is."""
    from lsp_core.envs import BatchEnv
    from lsp_core.envs.render import Renderer, gl_available, record_episode, save_frames

    ok, message = gl_available()
    if not ok:
        print(f"rendering skipped: {message}")
    ok = ok and bool(getattr(args, "env_demo_render", True))
    summary: dict = {"gl": message}
    store = getattr(args, "store", None)
    steps = int(getattr(args, "env_demo_steps", 60))
    for task in TASKS:
        if task == "tracking" and not store:
            summary[task] = "skipped: no clip store"
            continue
        kwargs = _task_kwargs(task, store) if task == "tracking" else {}
        env = BatchEnv(task, 1, seed=getattr(args, "seed", 0), **kwargs)
        renderer = Renderer(env, width=240, height=180) if ok else None
        result = record_episode(env, _load_policy("random"), steps, every=max(1, steps // 10), renderer=renderer)
        frames = result.pop("frames")
        if renderer is not None:
            summary[f"{task}_png"] = str(save_frames(frames, out_dir / "envs" / f"{task}_random.png"))
            renderer.close()
        summary[task] = {"steps": result["steps"], "return": round(result["return"], 3), **result["last_info"]}
        print(f"{task}: {result['steps']} steps, return {result['return']:.3f}", flush=True)
    return summary


DEMO_STEPS = [(15, "humanoid tasks: one random-policy episode each", demo_tasks)]
