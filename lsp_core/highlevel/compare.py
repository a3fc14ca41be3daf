"""Methods side by side on one task (App. C.4 protocol): learning curves over seeds, mean and spread.

``compare(methods, seeds, ...)`` trains every (method, seed) with :class:`~lsp_core.highlevel.harness.HighLevelTrainer`
and summarises: per method the seeds' final evaluation returns (``mean_return`` is their mean),
their spread, and the mean over every evaluation point (``auc_return``, area under the curve).
``plot_curves`` writes the PNG (one curve per method, shaded +-1 std over seeds).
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
    return integ.LocalPrior(models[key], seed)


def summarise(curves: dict[str, list[list[dict]]]) -> dict:
    out = {}
    for method, runs in curves.items():
        finals = [run[-1]["mean_return"] for run in runs]
        auc = [np.mean([p["mean_return"] for p in run]) for run in runs]
        out[method] = {"mean_return": float(np.mean(finals)), "std_return": float(np.std(finals)),
                       "seed_returns": [float(f) for f in finals], "auc_return": float(np.mean(auc)),
                       "samples": int(runs[0][-1]["samples"])}
    return out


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


def compare(methods: list[str], seeds: list[int], make_cfg, make_task, models: dict, log=print) -> tuple[dict, dict]:
    """Train each method on each seed; returns (summary by method, raw curves by method).

    ``make_task(num_envs, method)`` builds the task a method runs on (``raw`` needs the physics task
    without pi_lo; every other method the same task with it).
    """
    curves: dict[str, list[list[dict]]] = {}
    for method in methods:
        for seed in seeds:
            cfg = make_cfg(method)
            trainer = harness.HighLevelTrainer(cfg, lambda n, m=method: make_task(n, m), seed,
                                               prior_sources_for(method, models, seed), log)
            curves.setdefault(method, []).append(trainer.run())
    return summarise(curves), curves
