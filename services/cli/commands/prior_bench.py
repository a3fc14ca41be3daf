"""``lsp bench prior``: plan-query FLOPs and time against the machine's matmul throughput (fp32 and bf16, measured
in the same run), and explore-query latency / throughput from concurrent clients of a real prior service
(docs/results.md).

With ``--sampler fast`` (the default), ``--precision bf16`` or ``--compile`` the plan query is timed with that
sampler and with the reference (fp32, eager) in the same run, explore-sized samples are timed in-process on both
paths alternately (``explore_sampling``). The explore part runs the configured service (``--samplers N`` sampler
processes behind the queryable) and, beside it, a baseline (``--samplers 0``: the model in the queryable's own
process, the service before the pool) with the same sampler flags; at each of ``--clients`` (1, 16, 64) the two
alternate, and each phase reports queries/s, p50 and p99 and the CPU time per query of every process (router,
the queryable, each sampler, the clients). The model's own time for the same explore query (decoded, in this
process, one torch thread like a sampler) is measured between the phases (``explore.model``), so the service's
overhead over the model is a ratio within the run (``explore.solo_over_model``)."""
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
    p.add_argument("--clients", type=int, nargs="+", default=[1, 16, 64],
                   help="concurrent explore clients, one phase per count (default 1 16 64)")
    p.add_argument("--samplers", type=int, default=None,
                   help="sampler processes of the benchmarked service (default: the usable cores)")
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
                   help="no baseline service (--samplers 0: the model in the queryable's process, the service "
                        "before the sampler pool) beside the configured one (default off)")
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


def _cpu_seconds(procs: dict) -> dict[str, float]:
    """name -> user + system CPU seconds of each psutil process (0 for one that is gone)."""
    import psutil

    out = {}
    for name, proc in procs.items():
        try:
            t = proc.cpu_times()
            out[name] = t.user + t.system
        except psutil.Error:
            out[name] = 0.0
    return out


def _service_procs(router, service) -> dict:
    """The processes whose CPU a phase counts: router, the queryable, its samplers, this one (the clients)."""
    import psutil

    queryable = psutil.Process(service.pid)
    samplers = [c for c in queryable.children() if "resource_tracker" not in " ".join(c.cmdline())]
    return {"router": psutil.Process(router.pid), "queryable": queryable,
            **{f"sampler_{i}": c for i, c in enumerate(samplers)}, "clients": psutil.Process()}


def _model_time(engine, payload: bytes, repeats: int = 30) -> list[float]:
    """Seconds per ``engine`` answer of the decoded explore query, ``repeats`` times (one torch thread)."""
    import torch

    from lsp_core import wire

    query = wire.decode(payload, expect="prior_query", limits=engine.limits)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            engine.answer_batch([query])
            times.append(time.perf_counter() - start)
        return times
    finally:
        torch.set_num_threads(threads)


def _timed_phase(record: dict, procs: dict, sessions: list, ctx, seconds: float) -> None:
    """One concurrent phase added to ``record``: latencies, queries, seconds and each process's CPU seconds."""
    before = _cpu_seconds(procs)
    latencies, queries, elapsed = _explore_phase(sessions, ctx, seconds)
    after = _cpu_seconds(procs)
    record["latencies"] += latencies
    record["queries"] += queries
    record["seconds"] += elapsed
    record["queries_per_s"].append(queries / elapsed)
    for name in record["cpu"]:
        record["cpu"][name] += after[name] - before[name]


def _phase_figures(record: dict, n: int) -> dict:
    from lsp_core.highlevel.bench import latency_stats

    cpu = {name: 1000 * sec / max(1, record["queries"]) for name, sec in record["cpu"].items()}
    return {**latency_stats(record["latencies"]), "clients": n, "queries_per_s": record["queries"] / record["seconds"],
            "queries_per_s_by_repeat": record["queries_per_s"], "cpu_ms_per_query": {**cpu, "total": sum(cpu.values())},
            "cores_used": {name: sec / record["seconds"] for name, sec in record["cpu"].items()}}


def _explore_clients(run_dir: Path, client_counts: list[int], seconds: float, services: dict[str, list[str]],
                     repeats: int = 1, engine=None) -> dict:
    """A router and one `lsp serve prior` per entry of ``services`` (name -> flags), all up at once; per service
    ``max(client_counts)`` sessions. Each repetition times 50 solo queries per service (alternating query by
    query) and, with ``engine``, the model alone on the same query; then for each client count ``seconds`` of
    concurrent queries from that many of a service's clients, service after service (the order alternates between
    repetitions), so the services are measured interleaved under the same machine load.
    -> name -> {"solo", "by_clients": {count: {...}}} (and "model" with ``engine``)."""
    import socket
    import subprocess
    import sys
    import uuid

    import numpy as np

    from lsp_core import wire
    from lsp_core.highlevel.bench import latency_stats
    from services.bus.prior_client import PriorClient

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    names = {key: f"bench{uuid.uuid4().hex[:6]}" for key in services}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint], **quiet)
    served = {key: subprocess.Popen([sys.executable, "-m", "services.cli", "serve", "prior", "--run-dir", str(run_dir),
                                     "--connect", endpoint, "--namespace", names[key], *flags], **quiet)
              for key, flags in services.items()}
    sessions: dict[str, list] = {}
    most = max(client_counts)
    try:
        sessions = {key: [PriorClient(connect=endpoint, run=names[key], timeout_s=10.0, open_timeout_s=30.0)
                          for _ in range(most)] for key in services}   # 30 s: the router above is still starting
        ctx = np.zeros((1, 1, 32), np.float32)
        payload = wire.encode("prior_query", op="explore", context=ctx, n=1, horizon=4, temperature=1.0,
                              mixture_temperature=1.0)
        for group in sessions.values():
            _wait_for_service(group[0], ctx)
            for _ in range(20):  # warm-up: first-call allocations and kernel choices
                group[0].explore(ctx, 1, 4)
        procs = {key: _service_procs(router, served[key]) for key in services}
        solo = {key: [] for key in services}
        model: list[float] = []
        phases = {key: {n: {"latencies": [], "queries": 0, "seconds": 0.0, "queries_per_s": [],
                            "cpu": dict.fromkeys(procs[key], 0.0)} for n in client_counts} for key in services}
        order = list(services)
        for rep in range(repeats):
            keys = order if rep % 2 == 0 else order[::-1]
            if engine is not None:
                model += _model_time(engine, payload)
            for _ in range(50):  # solo queries alternate between the services, one by one
                for key in keys:
                    start = time.perf_counter()
                    sessions[key][0].explore(ctx, 1, 4)
                    solo[key].append(time.perf_counter() - start)
            for n in client_counts:
                for key in keys:
                    _timed_phase(phases[key][n], procs[key], sessions[key][:n], ctx, seconds)
            if engine is not None:
                model += _model_time(engine, payload)

        out = {key: {"solo": latency_stats(solo[key]),
                     "by_clients": {str(n): _phase_figures(phases[key][n], n) for n in client_counts}}
               for key in services}
        if engine is not None:
            stats = latency_stats(model)
            for key in services:
                out[key]["model"] = stats
                out[key]["solo_over_model"] = out[key]["solo"]["p50_ms"] / stats["p50_ms"]
        return out
    finally:
        for group in sessions.values():
            for client in group:
                client.close()
        for proc in [*served.values(), router]:
            proc.terminate()
            proc.wait(30)


def _plan_figures(plan: dict, rates: dict) -> dict:
    rate = plan["flops_per_s"] / 1e9
    return {"seconds": plan["seconds"], "gflop_per_s": rate, "sample_seconds": plan["sample_seconds"],
            "ratio_to_matmul": rate / rates["fp32_gflop_per_s"], "ratio_to_best_matmul": rate / rates["best_gflop_per_s"]}


BASELINE_FLAGS = ["--samplers", "0"]     # the model in the queryable's own process (the service before the pool)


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


def _explore_part(args, run_dir: Path, engine) -> dict:
    from services.prior.pool import default_samplers

    flags = ["--precision", args.precision, "--sampler", args.sampler] + (["--compile"] if args.compile else [])
    samplers = default_samplers() if args.samplers is None else args.samplers
    configured = flags + ["--samplers", str(samplers)]
    services = {"configured": configured} if args.skip_baseline else \
        {"configured": configured, "baseline": flags + BASELINE_FLAGS}
    figures = _explore_clients(run_dir, args.clients, args.seconds, services, args.repeats, engine)
    counts = [str(n) for n in args.clients]
    main = "16" if "16" in counts else counts[-1]
    out = {"explore": {**figures["configured"], "concurrent": figures["configured"]["by_clients"][main],
                       "flags": configured, "samplers": samplers}}
    if "baseline" in figures:
        new, base = figures["configured"], figures["baseline"]
        out["explore_baseline"] = {**base, "concurrent": base["by_clients"][main], "flags": flags + BASELINE_FLAGS}
        out["explore_speedup"] = {"solo_p50": base["solo"]["p50_ms"] / new["solo"]["p50_ms"],
                                  **{f"queries_per_s_{n}_clients": new["by_clients"][n]["queries_per_s"] /
                                     base["by_clients"][n]["queries_per_s"] for n in counts},
                                  **{f"p99_{n}_clients": base["by_clients"][n]["p99_ms"] / new["by_clients"][n]["p99_ms"]
                                     for n in counts}}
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
        rates = None if args.skip_plan else matmul_rates()      # the plan figures' yardstick (minutes when loaded)
        result = {"device": "cpu", "torch_threads": torch.get_num_threads(), "matmul": rates,
                  "matmul_gflop_per_s": rates and rates["fp32_gflop_per_s"],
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
            from services.prior.service import PriorEngine

            result.update(_explore_part(args, run_dir, PriorEngine(vae, prior, seed=0)))
    print(json.dumps(result, indent=1))
    if args.json:
        print_json(result)
    return 0
