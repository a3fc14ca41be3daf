"""``lsp bench prior``: plan-query FLOPs and time against the machine's matmul throughput (fp32 and bf16, measured
in the same run), and explore-query latency / throughput from concurrent clients of a real prior service
(docs/results.md).

With ``--sampler fast`` (the default), ``--precision bf16`` or ``--compile`` the plan query is timed with that
sampler and with the reference (fp32, eager) in the same run, explore-sized samples are timed in-process on both
paths alternately (``explore_sampling``), and the served prior uses the same sampler settings. Beside the
configured service a baseline one runs (``BASELINE_FLAGS``: the reference sampler, workers running the model
concurrently), and the explore phases alternate between the two (``explore_baseline``, ``explore_speedup``)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from services.cli.common import print_json


def register(cli) -> None:
    p = cli.command("bench", "prior", cmd_bench_prior, help="prior service / plan query benchmark",
                    example="lsp bench prior --seconds 5 --json")
    p.add_argument("--run-dir", "--run", dest="run_dir", default=None, metavar="DIR",
                   help="run directory with vae.pt and prior.pt (default: paper-sized, untrained)")
    p.add_argument("--candidates", type=int, default=1024, help="N: candidates of the plan query (App. \"Planning\")")
    p.add_argument("--horizon", type=int, default=64, help="h: latents per candidate")
    p.add_argument("--clients", type=int, default=16, help="concurrent explore clients")
    p.add_argument("--seconds", type=float, default=5.0, help="duration of the concurrent explore phase")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="sampler arithmetic for the plan query and the served prior (default fp32)")
    p.add_argument("--compile", action="store_true", help="torch.compile the sampler's per-token step (default off)")
    p.add_argument("--sampler", choices=("fast", "reference"), default="fast",
                   help="sampling code for the plan query and the served prior: fast (fused single-token step) or "
                        "reference (the model's own modules) (default fast)")
    p.add_argument("--repeats", type=int, default=3,
                   help="interleaved repetitions of the explore phases and of the in-process explore samples (default 3)")
    p.add_argument("--skip-explore", action="store_true", help="plan query only, no prior service (default off)")
    p.add_argument("--skip-plan", action="store_true", help="no plan query, explore figures only (default off)")
    p.add_argument("--skip-baseline", action="store_true",
                   help="no baseline service (reference sampler, workers running the model concurrently: the service "
                        "before batching through one model lock) beside the configured one (default off)")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")


def _bench_models(args, tmp: Path):
    """The run's models, or paper-sized untrained ones saved to ``tmp`` (timing does not need training)."""
    from lsp_core.highlevel.pretrained import load_models
    from lsp_core.models.prior import TransformerPrior, prior_checkpoint
    from lsp_core.models.vae import VAE, vae_checkpoint
    from lsp_core.runio import save_torch

    if args.run_dir:
        return Path(args.run_dir), *load_models(args.run_dir)
    save_torch(tmp / "vae.pt", vae_checkpoint(VAE()))
    save_torch(tmp / "prior.pt", prior_checkpoint(TransformerPrior(), "transformer"))
    return tmp, *load_models(tmp)


def _wait_for_service(client, ctx, timeout_s: float = 180.0) -> None:
    from lsp_core.highlevel.integrations import PriorUnavailable

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client.explore(ctx, 1, 4)
            return
        except PriorUnavailable:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _explore_phase(sessions: list, ctx, seconds: float) -> tuple[list[float], int, float]:
    """``len(sessions)`` threads send explore queries for ``seconds``: (latencies, queries, elapsed seconds)."""
    import threading

    latencies: list[float] = []
    stop_at = time.monotonic() + seconds

    def work(client):
        while time.monotonic() < stop_at:
            start = time.perf_counter()
            client.explore(ctx, 1, 4)
            latencies.append(time.perf_counter() - start)

    threads = [threading.Thread(target=work, args=(c,)) for c in sessions]
    begin = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies, len(latencies), time.perf_counter() - begin


def _explore_clients(run_dir: Path, clients: int, seconds: float, services: dict[str, list[str]],
                     repeats: int = 1) -> dict:
    """A router and one `lsp serve prior` per entry of ``services`` (name -> sampler/worker flags), all up at once;
    per service ``clients`` sessions. Each repetition times 50 solo queries per service (alternating query by
    query), then ``seconds`` of concurrent ones from all of a service's clients, service after service (the order
    alternates between repetitions), so the services are measured interleaved under the same machine load.
    -> name -> {"solo", "concurrent"}."""
    import socket
    import subprocess
    import sys
    import uuid

    import numpy as np

    from lsp_core.highlevel.bench import latency_stats
    from services.bus.prior_client import PriorClient

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    names = {key: f"bench{uuid.uuid4().hex[:6]}" for key in services}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint], **quiet)]
    procs += [subprocess.Popen([sys.executable, "-m", "services.cli", "serve", "prior", "--run-dir", str(run_dir),
                                "--connect", endpoint, "--namespace", names[key], *flags], **quiet)
              for key, flags in services.items()]
    sessions: dict[str, list] = {}
    try:
        sessions = {key: [PriorClient(connect=endpoint, run=names[key], timeout_s=5.0, open_timeout_s=30.0)
                          for _ in range(clients)] for key in services}   # 30 s: the router above is still starting
        ctx = np.zeros((1, 1, 32), np.float32)
        for group in sessions.values():
            _wait_for_service(group[0], ctx)
            for _ in range(20):  # warm-up: first-call allocations and kernel choices
                group[0].explore(ctx, 1, 4)
        solo = {key: [] for key in services}
        concurrent = {key: {"latencies": [], "queries": 0, "seconds": 0.0, "queries_per_s": []} for key in services}
        order = list(services)
        for rep in range(repeats):
            keys = order if rep % 2 == 0 else order[::-1]
            for _ in range(50):  # solo queries alternate between the services, one by one
                for key in keys:
                    start = time.perf_counter()
                    sessions[key][0].explore(ctx, 1, 4)
                    solo[key].append(time.perf_counter() - start)
            for key in keys:
                latencies, queries, elapsed = _explore_phase(sessions[key], ctx, seconds)
                record = concurrent[key]
                record["latencies"] += latencies
                record["queries"] += queries
                record["seconds"] += elapsed
                record["queries_per_s"].append(queries / elapsed)
        return {key: {"solo": latency_stats(solo[key]),
                      "concurrent": {**latency_stats(concurrent[key]["latencies"]), "clients": clients,
                                     "queries_per_s": concurrent[key]["queries"] / concurrent[key]["seconds"],
                                     "queries_per_s_by_repeat": concurrent[key]["queries_per_s"]}}
                for key in services}
    finally:
        for group in sessions.values():
            for client in group:
                client.close()
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(15)


def _plan_figures(plan: dict, rates: dict) -> dict:
    rate = plan["flops_per_s"] / 1e9
    return {"seconds": plan["seconds"], "gflop_per_s": rate, "sample_seconds": plan["sample_seconds"],
            "ratio_to_matmul": rate / rates["fp32_gflop_per_s"], "ratio_to_best_matmul": rate / rates["best_gflop_per_s"]}


BASELINE_FLAGS = ["--precision", "fp32", "--sampler", "reference", "--concurrent-inference"]


def _plan_part(args, vae, prior, rates: dict, fast: bool) -> dict:
    """The plan query with the configured sampler; when that is not the reference, the reference (fp32 eager) and
    it alternate ``--repeats`` times (medians reported, each run's seconds in ``seconds_by_repeat``)."""
    import statistics

    from lsp_core.highlevel.bench import plan_query
    from lsp_core.models.prior_sampler import configure_prior

    configure_prior(prior, args.precision, args.compile, "cpu", args.sampler)
    sampler = getattr(prior, "sampler", None)
    if sampler is not None:
        plan_query(vae, prior, min(args.candidates, 64), 4)  # warm-up (compiles once)
    runs: dict[str, list[dict]] = {"reference": [], "configured": []}
    counted = None
    for rep in range(args.repeats if fast else 1):
        keys = ("reference", "configured") if rep % 2 == 0 else ("configured", "reference")
        for key in keys if fast else ("configured",):
            prior.sampler = None if key == "reference" else sampler
            run = plan_query(vae, prior, args.candidates, args.horizon, flops=counted, warmup=rep == 0)
            counted = (run["flops"], run["sample_flops"])
            runs[key].append(run)
    prior.sampler = sampler

    def median(group: list[dict]) -> dict:
        seconds = statistics.median(r["seconds"] for r in group)
        return {**group[0], "seconds": seconds, "flops_per_s": group[0]["flops"] / seconds,
                "sample_seconds": statistics.median(r["sample_seconds"] for r in group)}

    plan = median(runs["configured"])
    out = {"plan": {"candidates": args.candidates, "horizon": args.horizon, "gflop": plan["flops"] / 1e9,
                    "mflop_per_latent": plan["mflop_per_latent"], **_plan_figures(plan, rates),
                    "seconds_by_repeat": [r["seconds"] for r in runs["configured"]]}}
    if runs["reference"]:
        reference = median(runs["reference"])
        out["plan_reference_fp32_eager"] = {**_plan_figures(reference, rates),
                                            "seconds_by_repeat": [r["seconds"] for r in runs["reference"]]}
        out["plan"]["speedup_vs_reference"] = reference["seconds"] / plan["seconds"]
    return out


def _explore_part(args, run_dir: Path) -> dict:
    flags = ["--precision", args.precision, "--sampler", args.sampler] + (["--compile"] if args.compile else [])
    services = {"configured": flags} if args.skip_baseline else {"configured": flags, "baseline": BASELINE_FLAGS}
    figures = _explore_clients(run_dir, args.clients, args.seconds, services, args.repeats)
    out = {"explore": {**figures["configured"], "flags": flags}}
    if "baseline" in figures:
        new, base = figures["configured"], figures["baseline"]
        out["explore_baseline"] = {**base, "flags": BASELINE_FLAGS}
        out["explore_speedup"] = {"solo_p50": base["solo"]["p50_ms"] / new["solo"]["p50_ms"],
                                  "concurrent_p50": base["concurrent"]["p50_ms"] / new["concurrent"]["p50_ms"],
                                  "queries_per_s": new["concurrent"]["queries_per_s"] / base["concurrent"]["queries_per_s"]}
    return out


def cmd_bench_prior(args) -> int:
    import tempfile

    import torch

    from lsp_core.highlevel.bench import explore_sampling, matmul_rates
    from lsp_core.models.prior_sampler import SamplerConfig, configure_prior

    if args.repeats < 1:
        raise SystemExit(f"--repeats must be >= 1, got {args.repeats}")
    sampler = SamplerConfig(precision=args.precision, compile=args.compile)
    fast = args.sampler == "fast" or sampler != SamplerConfig()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir, vae, prior = _bench_models(args, Path(tmp))
        rates = matmul_rates()
        result = {"device": "cpu", "torch_threads": torch.get_num_threads(), "matmul": rates,
                  "matmul_gflop_per_s": rates["fp32_gflop_per_s"],
                  "sampler": {"precision": args.precision, "compile": args.compile}, "sampler_path": args.sampler,
                  "plan": None, "explore": None,
                  "models": "run " + str(args.run_dir) if args.run_dir else "paper-sized, untrained"}
        if args.skip_plan:
            configure_prior(prior, args.precision, args.compile, "cpu", args.sampler)
        else:
            result.update(_plan_part(args, vae, prior, rates, fast))
        if getattr(prior, "sampler", None) is not None:
            result["explore_sampling"] = explore_sampling(prior, prior.sampler, repeats=10 * args.repeats)
        if not args.skip_explore:
            result.update(_explore_part(args, run_dir))
    print(json.dumps(result, indent=1))
    if args.json:
        print_json(result)
    return 0
