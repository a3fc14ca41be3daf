"""``lsp eval highlevel``: evaluate every checkpoint of distributed high-level SAC runs (App. C.4 protocol).

The learner of ``lsp up --algo sac`` writes ``checkpoints/learner_<version>.pt`` (version 0 is the untrained
policy and is always kept) and ``metrics.jsonl``. Each checkpoint's policy is rebuilt from its state and run
deterministically on ``episodes`` task instances with the fixed seeds ``EVAL_SEED_BASE + i``
(:func:`lsp_core.highlevel.harness.evaluate`), one episode each; the checkpoint's sample count (or the
learner's metrics) places it on the curve. For the first and the final checkpoint the mean prior log-probability
log pi_0 per step of the latents the policy emits is reported too (paper App. "Coverage of Demonstration Data";
:func:`lsp_core.highlevel.harness.prior_log_prob`), and several runs get one table row each (method, final return,
log pi_0): none vs explore vs regularize vs options. The last line is one JSON object (``{"runs": [...]}`` for several
``--run-dir``); ``--out`` draws the curves, one panel per task.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from services.cli.common import STAGE_PRESETS, add_preset_flag, print_json


def register(cli) -> None:
    p = cli.command("eval", "highlevel", cmd_eval_highlevel, help="evaluate each checkpoint of a high-level SAC run on "
                    "fixed seeds; learning-curve PNG", example="lsp eval highlevel --run-dir runs/hl --episodes 20 --json")
    p.add_argument("--run-dir", action="append", required=True, metavar="DIR",
                   help="run dir of `lsp up --algo sac` (checkpoints/, metrics.jsonl); repeat to draw several runs")
    p.add_argument("--vae-run-dir", "--vae-run", dest="vae_run_dir", default=None, metavar="DIR",
                   help="frozen low level (default: from highlevel_launch.json)")
    p.add_argument("--task", default=None, help="transfer task (default: from highlevel_launch.json, else gototargets)")
    add_preset_flag(p, None, "task settings (default: the launch's)", STAGE_PRESETS["highlevel"], "high-level SAC")
    p.add_argument("--method", default=None, help="method the policy was trained with (default: the launch's)")
    p.add_argument("--prior-run-dir", "--prior-run", dest="prior_run_dir", default=None, metavar="DIR",
                   help="prior for method options (default: the launch's prior or VAE run)")
    p.add_argument("--episodes", type=int, default=20, help="fixed-seed evaluation instances (paper 50)")
    p.add_argument("--every", type=int, default=1, help="evaluate every N-th checkpoint (first and last always)")
    p.add_argument("--out", default=None, help="learning-curve PNG path (default: no picture)")
    p.add_argument("--title", default=None, help="plot title (default: task, preset and method)")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")


def launch_settings(args) -> dict:
    """vae_run, task, preset, method, prior_run: flags first, then ``highlevel_launch.json``, then defaults."""
    from lsp_core.runio import read_json
    from services.launch.highlevel import LAUNCH_FILE

    path = Path(args.run_dir) / LAUNCH_FILE
    saved = read_json(path) if path.exists() else {}
    out = {"task": "gototargets", "preset": "tiny", "method": "none", "prior_run": None, "vae_run": None}
    out.update({k: v for k, v in saved.items() if k in out and v is not None})
    flags = {"vae_run": "vae_run_dir", "prior_run": "prior_run_dir"}      # launch key -> flag dest
    out.update({k: getattr(args, flags.get(k, k)) for k in out if getattr(args, flags.get(k, k), None) is not None})
    if not out["vae_run"]:
        raise SystemExit(f"lsp eval highlevel: give --vae-run-dir (no {LAUNCH_FILE} in {args.run_dir})")
    return out


def policy_from_checkpoint(state: dict):
    """(TanhGaussianPolicy, version, samples or None, option length) of a SAC learner checkpoint."""
    from lsp_core.highlevel.sac import TanhGaussianPolicy

    if "policy" not in state or "config" not in state:
        raise ValueError("not a SAC learner checkpoint: it has no 'policy' and 'config' (was the learner --algo sac?)")
    cfg = state["config"]
    policy = TanhGaussianPolicy(state["obs_dim"], state["act_dim"], cfg["hidden"], cfg["layers"])
    policy.load_state_dict(state["policy"])
    samples = state.get("feeder", {}).get("num_added")
    return policy.eval(), int(state["version"]), None if samples is None else int(samples), int(cfg.get("option_length", 1))


def samples_at_versions(metrics: list[dict], versions: list[int]) -> dict[int, int | None]:
    """Env samples the learner had received when it reached each version (first metrics row at or past it)."""
    rows = [(r["policy_version"], r.get("learner/env_steps", 0)) for r in metrics if "policy_version" in r]
    out = {}
    for v in versions:
        last = rows[-1][1] if rows else None            # the final checkpoint comes after the last metrics row
        out[v] = 0 if v == 0 else next((steps for version, steps in rows if version >= v), last)
    return out


def _eval_config(settings: dict, episodes: int, option_length: int):
    """The harness config whose controller matches the trained policy (options / repeat: its k)."""
    from lsp_core.highlevel import harness
    from lsp_core.highlevel.integrations import OptionsConfig

    extra = {"options": OptionsConfig(length=option_length)} if settings["method"] == "options" else {}
    if settings["method"] == "repeat":
        extra["repeat"] = option_length
    return harness.preset(settings["preset"], method=settings["method"], eval_episodes=episodes, **extra)


def evaluate_run(run_dir, settings: dict, episodes: int = 20, every: int = 1) -> list[dict]:
    """One row per evaluated checkpoint, oldest first: version, samples, mean/std return, success rate."""
    import torch

    from lsp_core.highlevel import harness
    from lsp_core.highlevel.kinematic_tasks import make_kinematic_task
    from lsp_core.models.vae import load_vae
    from lsp_core.runio import load_torch, read_metrics
    from services.learner.service import Checkpoints

    torch.set_num_threads(1)
    paths = list(reversed(Checkpoints(Path(run_dir) / "checkpoints", 1).paths()))
    if not paths:
        raise SystemExit(f"lsp eval highlevel: no learner_*.pt under {Path(run_dir) / 'checkpoints'}")
    paths = [p for i, p in enumerate(paths) if i % every == 0 or i == len(paths) - 1]
    vae = load_vae(settings["vae_run"]).requires_grad_(False).eval()
    overrides = harness.preset(settings["preset"]).task_settings(settings["task"])
    task = make_kinematic_task(settings["task"], vae, episodes, **overrides)
    prior = _prior_source(settings) if settings["method"] == "options" else None
    scorer = _scoring_prior(settings)
    rows = []
    for i, path in enumerate(paths):
        policy, version, samples, k = policy_from_checkpoint(load_torch(path))
        if policy.obs_dim != task.obs_dim:   # e.g. trained before the observation held the decoder's window
            raise SystemExit(f"lsp eval highlevel: {path.name} has a policy for {policy.obs_dim}-d observations, "
                             f"the {settings['task']} task on this VAE gives {task.obs_dim} (docs/envs.md, "
                             "kinematic stand-in observation); retrain it")
        cfg = _eval_config(settings, episodes, k)
        latents = [] if scorer is not None and i in (0, len(paths) - 1) else None
        row = {"version": version, "samples": samples, "checkpoint": path.name,
               **harness.evaluate(policy, task, cfg, prior, latents_out=latents)}
        if latents is not None:  # the first (version 0) and the final policy's latents under the prior
            row.update(harness.prior_log_prob(scorer, latents))
        rows.append(row)
    from_metrics = samples_at_versions(read_metrics(Path(run_dir) / "metrics.jsonl"), [r["version"] for r in rows])
    for row in rows:
        row["samples"] = from_metrics[row["version"]] if row["samples"] is None else row["samples"]
    return rows


def _scoring_prior(settings: dict):
    """The prior that scores the emitted latents (the launch's prior run, else the VAE run), or None if there is none."""
    from lsp_core.highlevel.pretrained import load_frozen

    run = settings["prior_run"] or settings["vae_run"]
    if not (Path(run) / "prior.pt").exists():
        print(f"lsp eval highlevel: no prior.pt in {run}; the prior log-probability of the latents is not reported",
              flush=True)
        return None
    return load_frozen(settings["vae_run"], run)[1].eval()


def _prior_source(settings: dict):
    from lsp_core.highlevel.pretrained import load_frozen
    from lsp_core.highlevel.integrations import LocalPrior

    _, prior = load_frozen(settings["vae_run"], settings["prior_run"] or settings["vae_run"])
    return LocalPrior(prior.eval(), seed=0)


def plot_curves(runs: list[dict], path, title: str | None) -> Path:
    """One panel per task; per run the mean return of each checkpoint, +- one standard error over instances."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from lsp_core.runio import save_png

    tasks = sorted({r["task"] for r in runs})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for run in (r for r in runs if r["task"] == task):
            rows = run["checkpoints"]
            use_samples = all(r["samples"] is not None for r in rows)
            x = np.array([r["samples"] if use_samples else r["version"] for r in rows], float)
            mean = np.array([r["mean_return"] for r in rows])
            err = np.array([r["std_return"] for r in rows]) / np.sqrt(run["episodes"])
            line, = ax.plot(x, mean, marker="o", markersize=3, label=f"method {run['method']} ({Path(run['run_dir']).name})")
            ax.fill_between(x, mean - err, mean + err, alpha=0.2, color=line.get_color())
            ax.axhline(rows[0]["mean_return"], color=line.get_color(), linestyle=":", linewidth=1)
        ax.set_xlabel("environment samples received by the learner")
        ax.set_ylabel(f"mean return, {runs[0]['episodes']} fixed seeds (dotted: version 0)")
        ax.set_title(title or f"{task} ({runs[0]['preset']}): distributed SAC, deterministic policy")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def _run_result(run_dir: str, args) -> dict:
    settings = launch_settings(argparse.Namespace(**{**vars(args), "run_dir": run_dir}))
    rows = evaluate_run(run_dir, settings, args.episodes, args.every)
    for row in rows:
        print(f"{run_dir}: version {row['version']:>7d} samples {row['samples']}: mean return {row['mean_return']:.3f} "
              f"(std {row['std_return']:.3f}, success {row['success_rate']:.2f})", flush=True)
    result = {"run_dir": str(run_dir), **settings, "episodes": args.episodes, "checkpoints": rows,
              "baseline_return": rows[0]["mean_return"], "final_return": rows[-1]["mean_return"],
              "final_version": rows[-1]["version"], "improvement": rows[-1]["mean_return"] - rows[0]["mean_return"]}
    if "prior_log_prob" in rows[-1]:
        result["final_prior_log_prob"] = rows[-1]["prior_log_prob"]
        result["baseline_prior_log_prob"] = rows[0]["prior_log_prob"]
        print(f"{run_dir}: mean log pi_0 per step of the emitted latents (method {settings['method']}): version "
              f"{rows[0]['version']} {rows[0]['prior_log_prob']:.2f}, version {rows[-1]['version']} "
              f"{rows[-1]['prior_log_prob']:.2f} (+- {rows[-1]['prior_log_prob_std']:.2f} over {args.episodes} episodes)",
              flush=True)
    if rows[0]["version"] != 0:
        result["warning"] = "no version-0 checkpoint: the baseline is the oldest checkpoint kept"
    return result


def cmd_eval_highlevel(args) -> int:
    if args.episodes < 1 or args.every < 1:
        raise SystemExit(f"lsp eval highlevel: --episodes and --every must be >= 1, got {args.episodes}, {args.every}")
    runs = [_run_result(run_dir, args) for run_dir in args.run_dir]
    result = runs[0] if len(runs) == 1 else {"runs": runs}
    if len(runs) > 1:  # the paper's coverage table at small scale: one row per run
        print("method | final return | mean log pi_0 per step of the emitted latents (final policy)")
        for run in runs:
            score = run.get("final_prior_log_prob")
            print(f"{run['method']} | {run['final_return']:.3f} | {'n/a' if score is None else f'{score:.2f}'}")
    if args.out:
        result["png"] = str(plot_curves(runs, args.out, args.title))
    if args.json:
        print_json(result)
    return 0
