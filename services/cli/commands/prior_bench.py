"""``lsp bench prior``: plan-query FLOPs and time against the machine's matmul throughput (fp32 and bf16, measured
in the same run), and explore-query latency / throughput from concurrent clients of a real prior service
(docs/results.md).

With ``--precision bf16`` or ``--compile`` the plan query is timed with that sampler and with the reference
(fp32, eager) in the same run, and the served prior uses the same sampler settings."""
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
    p.add_argument("--skip-explore", action="store_true", help="plan query only, no prior service (default off)")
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


def _wait_for_service(client, ctx, timeout_s: float = 120.0) -> None:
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


def _explore_clients(run_dir: Path, clients: int, seconds: float, sampler_flags: list[str]) -> dict:
    """Router + `lsp serve prior` subprocesses; ``clients`` threads with one session each send explore queries."""
    import socket
    import subprocess
    import sys
    import threading
    import uuid

    import numpy as np

    from lsp_core.highlevel.bench import latency_stats
    from services.bus.prior_client import PriorClient

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint, name = f"tcp/127.0.0.1:{port}", f"bench{uuid.uuid4().hex[:6]}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([sys.executable, "-m", "services.cli", *argv], **quiet)
             for argv in (["router", "--listen", endpoint],
                          ["serve", "prior", "--run-dir", str(run_dir), "--connect", endpoint, "--namespace", name,
                           *sampler_flags])]
    sessions = []
    try:
        sessions = [PriorClient(connect=endpoint, run=name, timeout_s=5.0) for _ in range(clients)]
        ctx = np.zeros((1, 1, 32), np.float32)
        _wait_for_service(sessions[0], ctx)
        solo = []
        for _ in range(50):
            start = time.perf_counter()
            sessions[0].explore(ctx, 1, 4)
            solo.append(time.perf_counter() - start)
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
        elapsed = time.perf_counter() - begin
        return {"solo": latency_stats(solo), "concurrent": {**latency_stats(latencies), "clients": clients,
                                                            "queries_per_s": len(latencies) / elapsed}}
    finally:
        for client in sessions:
            client.close()
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(15)


def _plan_figures(plan: dict, rates: dict) -> dict:
    rate = plan["flops_per_s"] / 1e9
    return {"seconds": plan["seconds"], "gflop_per_s": rate, "sample_seconds": plan["sample_seconds"],
            "ratio_to_matmul": rate / rates["fp32_gflop_per_s"], "ratio_to_best_matmul": rate / rates["best_gflop_per_s"]}


def cmd_bench_prior(args) -> int:
    import tempfile

    import torch

    from lsp_core.highlevel.bench import matmul_rates, plan_query
    from lsp_core.models.prior_sampler import SamplerConfig

    sampler = SamplerConfig(precision=args.precision, compile=args.compile)
    fast = sampler != SamplerConfig()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir, vae, prior = _bench_models(args, Path(tmp))
        rates = matmul_rates()
        reference = plan_query(vae, prior, args.candidates, args.horizon) if fast else None
        if fast:
            prior.configure_sampling(sampler)
            plan_query(vae, prior, min(args.candidates, 64), 4)  # warm-up (compiles once)
        counted = None if reference is None else (reference["flops"], reference["sample_flops"])
        plan = plan_query(vae, prior, args.candidates, args.horizon, flops=counted)
        flags = ["--precision", args.precision] + (["--compile"] if args.compile else [])
        explore = None if args.skip_explore else _explore_clients(run_dir, args.clients, args.seconds, flags)
    result = {"device": "cpu", "torch_threads": torch.get_num_threads(), "matmul": rates,
              "matmul_gflop_per_s": rates["fp32_gflop_per_s"],
              "sampler": {"precision": args.precision, "compile": args.compile},
              "plan": {"candidates": args.candidates, "horizon": args.horizon, "gflop": plan["flops"] / 1e9,
                       "mflop_per_latent": plan["mflop_per_latent"], **_plan_figures(plan, rates)},
              "explore": explore, "models": "run " + str(args.run_dir) if args.run_dir else "paper-sized, untrained"}
    if reference is not None:
        result["plan_reference_fp32_eager"] = _plan_figures(reference, rates)
        result["plan"]["speedup_vs_reference"] = reference["seconds"] / plan["seconds"]
    print(json.dumps(result, indent=1))
    if args.json:
        print_json(result)
    return 0
