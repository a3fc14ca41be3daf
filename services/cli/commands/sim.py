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
    env = BatchEnv(args.task, 1, seed=args.seed, **_task_kwargs(args.task, args.data))
    renderer = Renderer(env)
    result = record_episode(env, _load_policy(args.policy), args.steps, every=max(1, args.every), renderer=renderer)
    out = save_frames(result.pop("frames"), args.out)
    renderer.close()
    print(f"wrote {out}: {result['steps']} steps, return {result['return']:.3f}")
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
