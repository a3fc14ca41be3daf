"""Methods side by side on one task (App. C.4 protocol): learning curves over seeds, mean and spread.

``compare(methods, seeds, ...)`` trains every (method, seed) with :class:`~lsp_core.highlevel.harness.HighLevelTrainer`
and summarises: per method the seeds' final evaluation returns (``mean_return`` is their mean),
their spread, and the mean over every evaluation point (``auc_return``, area under the curve); every method
beside ``none`` gets its paired difference to ``none`` over seeds with a t- and a bootstrap interval
(:func:`paired_difference`), and ``_budget`` says what each run spent.
``plot_curves`` writes the PNG (one curve per method, shaded +-1 std over seeds).

The primary statistic is ``late_return``: per seed, the mean evaluation return over the evaluation points of the
curve's second half (samples > half the budget), with its paired differences ``late_vs_<baseline>``; a single
final evaluation is noisy when every curve sits at the untrained level until late in the run. With ``results_dir``
each finished (method, seed) curve is stored as ``<results_dir>/runs/<method>/seed_<s>.json`` and reused when the
comparison runs again, so a study can span several working periods.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsp_core.highlevel import harness
from lsp_core.highlevel import integrations as integ
from lsp_core.highlevel import methods
from lsp_core.runio import save_png


def prior_sources_for(method: str, models: dict, seed: int):
    """The prior a method uses: transformer (explore/regularize/options), LSTM or dataset prior, or none."""
    row = methods.method(method)
    if not row.needs_prior:
        return None
    key = row.prior_kind
    if models.get(key) is None:
        need = {"lstm": "an LSTM prior (lstm_prior.pt in --vae-run-dir)",
                "dataset": "a clip store (--data) for the dataset prior", "prior": "a prior"}[key]
        raise ValueError(f"method {method!r} needs {need}")
    return integ.LocalPrior(models[key], seed + integ.PRIOR_SEED_OFFSET)  # apart from the trainer's torch stream


def paired_difference(returns, baseline, level: float = 0.95, num_resamples: int = 10_000, seed: int = 0) -> dict:
    """A method's per-seed returns [S] minus the baseline's on the same seeds [S] (same task and evaluation seeds).

    Returns the per-seed differences, their mean, a Student-t interval (mean +- t_{S-1} sd / sqrt(S)) and a
    bootstrap percentile interval over seeds (``num_resamples`` resamples of the S differences), both at
    ``level``, and ``significant``: the t-interval excludes 0. With one seed there is no interval (None).
    The bootstrap interval is narrower than the t-interval at small S; the verdict uses the t-interval.
    """
    from scipy import stats

    returns, baseline = np.asarray(returns, float), np.asarray(baseline, float)
    if returns.ndim != 1 or returns.shape != baseline.shape or len(returns) == 0:
        raise ValueError(f"paired_difference needs two equal-length lists of per-seed returns, got {len(returns)} "
                         f"and {len(baseline)}")
    diff = returns - baseline
    out = {"per_seed": [float(d) for d in diff], "mean": float(diff.mean()), "seeds": len(diff), "level": level,
           "t_interval": None, "bootstrap_interval": None, "significant": False}
    if len(diff) < 2:
        return out
    half = float(stats.t.ppf(0.5 + level / 2, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff)))
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), size=(num_resamples, len(diff)))].mean(axis=1)
    tail = (1 - level) / 2
    out["t_interval"] = [out["mean"] - half, out["mean"] + half]
    out["bootstrap_interval"] = [float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))]
    out["significant"] = bool(out["t_interval"][0] > 0 or out["t_interval"][1] < 0)
    return out


def late_return(run: list[dict]) -> float:
    """Mean evaluation return over the points past half of the run's samples (the last point when there is one)."""
    half = run[-1]["samples"] / 2
    late = [p["mean_return"] for p in run if p["samples"] > half] or [run[-1]["mean_return"]]
    return float(np.mean(late))


def summarise(curves: dict[str, list[list[dict]]], baseline: str | None = "none") -> dict:
    """Per method: final returns per seed, their mean and spread, the mean over the curve (AUC) and the
    samples per run; with ``baseline`` among the methods, every other method also gets ``vs_<baseline>``,
    the :func:`paired_difference` of its final returns (and ``auc_vs_<baseline>`` of its AUCs), seed by seed;
    where the curves carry ``train/reward_per_sample`` (the harness's training reward), ``seed_train_reward`` and
    ``train_vs_<baseline>`` do the same for the reward collected while training (exploration included)."""
    out = {}
    for method, runs in curves.items():
        finals = [run[-1]["mean_return"] for run in runs]
        auc = [np.mean([p["mean_return"] for p in run]) for run in runs]
        late = [late_return(run) for run in runs]
        out[method] = {"mean_return": float(np.mean(finals)), "std_return": float(np.std(finals)),
                       "seed_returns": [float(f) for f in finals], "auc_return": float(np.mean(auc)),
                       "seed_auc": [float(a) for a in auc], "late_return": float(np.mean(late)),
                       "seed_late": [float(v) for v in late], "samples": int(runs[0][-1]["samples"])}
        if all("train/reward_per_sample" in run[-1] for run in runs):
            out[method]["seed_train_reward"] = [float(run[-1]["train/reward_per_sample"]) for run in runs]
    if baseline in out:
        base = out[baseline]
        for method, row in out.items():
            if method != baseline and len(row["seed_returns"]) == len(base["seed_returns"]):
                row[f"vs_{baseline}"] = paired_difference(row["seed_returns"], base["seed_returns"])
                row[f"auc_vs_{baseline}"] = paired_difference(row["seed_auc"], base["seed_auc"])
                row[f"late_vs_{baseline}"] = paired_difference(row["seed_late"], base["seed_late"])
                if "seed_train_reward" in row and "seed_train_reward" in base:
                    row[f"train_vs_{baseline}"] = paired_difference(row["seed_train_reward"], base["seed_train_reward"])
    return out


def describe_difference(method: str, baseline: str, diff: dict, fmt: str = "+.3f") -> str:
    """One line for the terminal: mean paired difference, its intervals and the verdict (numbers in ``fmt``)."""
    if diff["t_interval"] is None:
        return f"{method} - {baseline}: {diff['mean']:{fmt}} on 1 seed (no interval)"
    lo, hi = diff["t_interval"]
    blo, bhi = diff["bootstrap_interval"]
    verdict = "excludes 0" if diff["significant"] else "not significant"
    return (f"{method} - {baseline}: {diff['mean']:{fmt}} over {diff['seeds']} paired seeds, {diff['level']:.0%} t-interval "
            f"[{lo:{fmt}}, {hi:{fmt}}] ({verdict}), bootstrap [{blo:{fmt}}, {bhi:{fmt}}]")


def plot_curves(curves: dict[str, list[list[dict]]], path: str | Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, runs in curves.items():
        length = min(len(r) for r in runs)
        x = np.array([p["samples"] for p in runs[0][:length]])
        y = np.array([[p["mean_return"] for p in r[:length]] for r in runs])
        mean, std = y.mean(0), y.std(0)
        ax.plot(x, mean, label=f"{method} ({len(runs)} seeds)")
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("environment samples")
    ax.set_ylabel("mean evaluation return")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return save_png(fig, path)


def budget_of(cfg, seeds: list[int]) -> dict:
    """What one comparison spent per method: seeds, samples and gradient steps per run, evaluation protocol."""
    from lsp_core.highlevel.sac import grad_steps_due

    return {"seeds": list(seeds), "samples_per_run": cfg.total_samples, "grad_steps_per_run": grad_steps_due(
        cfg.total_samples, cfg.sac), "eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
        "num_envs": cfg.num_envs}


def _stored_run(results_dir: Path | None, method: str, seed: int) -> Path | None:
    return None if results_dir is None else Path(results_dir) / "runs" / method / f"seed_{seed}.json"


def compare(methods: list[str], seeds: list[int], make_cfg, make_task, models: dict, log=print,
            results_dir: str | Path | None = None) -> tuple[dict, dict]:
    """Train each method on each seed; returns (summary by method plus ``_budget``, raw curves by method).

    ``make_task(num_envs, method)`` builds the task a method runs on (``raw`` needs the physics task
    without pi_lo; every other method the same task with it). Seed s of every method sees the same training
    and evaluation task instances, so the summary's differences to ``none`` are paired by seed.
    """
    import json

    from lsp_core.runio import config_to_dict, read_json, write_json

    curves: dict[str, list[list[dict]]] = {}
    for method in methods:
        for seed in seeds:
            cfg = make_cfg(method)
            stored = _stored_run(results_dir, method, seed)
            signature = json.loads(json.dumps(config_to_dict(cfg), default=str))    # as it reads back from JSON
            if stored is not None and stored.exists():
                saved = read_json(stored)
                if saved.get("config") == signature:
                    log(f"compare: {method} seed {seed}: reusing {stored}")
                    curves.setdefault(method, []).append(saved["curve"])
                    continue
                log(f"compare: {stored} was run with another config; running it again")
            trainer = harness.HighLevelTrainer(cfg, lambda n, m=method: make_task(n, m), seed,
                                               prior_sources_for(method, models, seed), log)
            curve = trainer.run()
            if stored is not None:
                write_json(stored, {"method": method, "seed": seed, "config": signature, "curve": curve})
            curves.setdefault(method, []).append(curve)
    return {**summarise(curves), "_budget": budget_of(make_cfg(methods[0]), seeds)}, curves
