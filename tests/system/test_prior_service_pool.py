"""The prior service's sampler pool (services/prior/pool.py, docs/DESIGN.md "Prior service"): real sampler
processes; a sampler killed with SIGKILL while it holds queries is restarted and every query is answered or
refused with an error reply, none lost; a query whose sampler dies twice is refused (field ``sampler``).

The bus test runs a router and ``lsp serve prior --samplers 2`` as subprocesses; the pool test drives
:class:`PriorPool` directly, with the Zenoh query replaced by a stand-in that carries the payload bytes and
records the reply (what a Zenoh query offers the service), as in tests/unit/test_prior_service_batching.py."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch

from lsp_core import wire
from services.bus.prior_client import PriorClient
from services.prior.pool import PriorPool, SamplerSpec
from services.prior.service import ServiceLimits
from tests.system.proc_helpers import stop_group

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    """An untrained small prior and VAE (the pool's behaviour does not depend on training)."""
    from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig, prior_checkpoint
    from lsp_core.models.vae import VAE, vae_checkpoint
    from lsp_core.runio import save_torch

    run = tmp_path_factory.mktemp("pool_models")
    torch.manual_seed(0)
    save_torch(run / "vae.pt", vae_checkpoint(VAE()))
    cfg = TransformerPriorConfig(embed_dim=64, mlp_hidden=64, num_blocks=2, max_len=16)
    save_torch(run / "prior.pt", prior_checkpoint(TransformerPrior(cfg), "transformer"))
    return run


def _samplers(pid: int) -> list[int]:
    """The sampler processes of the service ``pid`` (not multiprocessing's resource tracker)."""
    return [c.pid for c in psutil.Process(pid).children()
            if "resource_tracker" not in " ".join(c.cmdline()) and "multiprocessing" in " ".join(c.cmdline())]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(log, *argv) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "services.cli", *argv], env=env, stdout=log, stderr=log,
                            start_new_session=True)



def test_a_sampler_killed_under_load_loses_no_query(small_run, tmp_path):
    port, name = _free_port(), f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / "prior.log"
    with open(log_path, "w") as log:
        router = _spawn(subprocess.DEVNULL, "router", "--listen", endpoint)
        service = _spawn(log, "serve", "prior", "--run-dir", str(small_run), "--connect", endpoint, "--namespace",
                         name, "--samplers", "2", "--deadline-s", "60")
    clients = []
    try:
        clients = [PriorClient(connect=endpoint, run=name, timeout_s=5.0, open_timeout_s=60.0) for _ in range(6)]
        deadline = time.monotonic() + 120
        while True:
            try:
                clients[0].explore(np.zeros((1, 1, 32), np.float32), 1, 2)
                break
            except Exception:  # noqa: BLE001 -- not up yet
                assert time.monotonic() < deadline, "prior service did not come up"
                time.sleep(0.3)
        before = _samplers(service.pid)
        assert len(before) == 2
        # each query: 256 sequences of 8 latents (tens of ms), so a kill finds queries in a sampler's hands
        payload = wire.encode("prior_query", op="explore", context=np.zeros((1, 1, 32), np.float32), n=256,
                              horizon=8, temperature=1.0, mixture_temperature=1.0)
        outcomes: list[str] = []
        stop = threading.Event()

        def load(client):
            while not stop.is_set():
                got = "lost"
                for reply in client.session.get("prior/sample", payload=payload, timeout=30.0):
                    if reply.ok is None:
                        got = "zenoh-error"
                        continue
                    msg = wire.decode(reply.ok.payload.to_bytes(), expect="prior_reply")
                    got = "answered" if msg["ok"] else f"refused:{msg['field']}"
                    break
                outcomes.append(got)

        threads = [threading.Thread(target=load, args=(c,)) for c in clients]
        for t in threads:
            t.start()
        time.sleep(3.0)
        os.kill(before[0], signal.SIGKILL)
        time.sleep(2.0)
        os.kill(before[1], signal.SIGKILL)               # both original samplers die under load
        restarted = time.monotonic() + 90
        while len(set(_samplers(service.pid)) - set(before)) < 2:
            assert time.monotonic() < restarted, "the samplers were not restarted"
            time.sleep(0.5)
        time.sleep(2.0)                                  # the restarted samplers answer too
        stop.set()
        for t in threads:
            t.join(60)
        assert not any(t.is_alive() for t in threads)
    finally:
        for c in clients:
            c.close()
        stop_group(service, 20.0)
        stop_group(router, 20.0)
    text = log_path.read_text()
    counts = {o: outcomes.count(o) for o in set(outcomes)}
    restarts = [line for line in text.splitlines() if "restarted (pid" in line or "queries in hand" in line]
    print(f"outcomes {counts}; " + "; ".join(line.split(" WARNING ")[-1] for line in restarts))
    assert counts.get("lost", 0) == 0 and counts.get("zenoh-error", 0) == 0, counts
    assert set(counts) <= {"answered", "refused:sampler", "refused:deadline"}, counts
    assert counts["answered"] > 20, counts
    held = [int(line.split(" with ")[1].split()[0]) for line in text.splitlines() if "queries in hand" in line]
    assert len(held) == 2 and sum(held) >= 1, text[-3000:]      # the kills found queries in flight, and no one lost
    assert text.count("restarted (pid") == 2, text[-3000:]


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


class _Query:
    def __init__(self, payload: bytes, replies: list) -> None:
        self.payload, self.replies = _Payload(payload), replies

    def reply(self, key: str, data: bytes) -> None:
        self.replies.append(wire.decode(data, expect="prior_reply"))


def _wait(condition, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_a_query_whose_sampler_dies_twice_is_refused_and_the_pool_serves_on(small_run):
    pool = PriorPool(SamplerSpec(run_dir=str(small_run)), samplers=1, limits=ServiceLimits(deadline_s=120.0))
    pool.start()
    for t in pool.threads:
        t.start()
    heavy = wire.encode("prior_query", op="plan", context=np.zeros((1, 1, 32), np.float32), n=4096, horizon=12,
                        temperature=1.0, mixture_temperature=1.0)      # seconds of work: still running at each kill
    replies: list = []
    try:
        pool.enqueue("prior/sample", _Query(heavy, replies))
        for restarts in (0, 1):
            _wait(lambda: pool.counts["prior/sampler_restarts"] == restarts and pool.samplers[0].alive()
                  and pool.lanes.waiting() == 0)
            time.sleep(0.3)                        # it is in the sampler's hands
            os.kill(pool.samplers[0].pid, signal.SIGKILL)
        _wait(lambda: replies)
        assert replies[0]["ok"] is False and replies[0]["field"] == "sampler", replies
        assert pool.counts["prior/sampler_retried"] == 1 and pool.counts["prior/sampler_refused"] == 1
        light = wire.encode("prior_query", op="explore", context=np.zeros((2, 1, 32), np.float32), n=1, horizon=3,
                            temperature=1.0, mixture_temperature=1.0)
        pool.enqueue("prior/sample", _Query(light, replies))
        _wait(lambda: len(replies) == 2)
        assert replies[1]["ok"] and replies[1]["latents"].shape == (2, 1, 3, 32)
        _wait(lambda: pool.counts["prior/queued"] == 0, 5)      # the queue budget is free again
    finally:
        pool.close()
    assert pool.counts["prior/sampler_restarts"] == 2 and pool.counts["prior/queries"] == 2


# --- fairness (issue 26 item 4): a light query is not held up by heavy ones; what nobody waits for is not computed

def _light(timeout_s: float | None = None) -> bytes:
    extra = {} if timeout_s is None else {"timeout_s": timeout_s}
    return wire.encode("prior_query", op="explore", context=np.zeros((1, 1, 32), np.float32), n=1, horizon=4,
                       temperature=1.0, mixture_temperature=1.0, **extra)


_HEAVY = wire.encode("prior_query", op="plan", context=np.zeros((1, 1, 32), np.float32), n=4096, horizon=12,
                     temperature=1.0, mixture_temperature=1.0)        # 53k latents and the VAE rollout: seconds


def _ask(pool, payload: bytes, timeout_s: float = 120.0) -> tuple[dict, float]:
    replies: list = []
    start = time.monotonic()
    pool.enqueue("prior/sample", _Query(payload, replies))
    _wait(lambda: replies, timeout_s)
    return replies[0], time.monotonic() - start


def test_peek_reads_the_work_and_the_timeout_without_decoding():
    z = np.zeros((3, 5, 32), np.float32)
    assert wire.peek_prior_query(wire.encode("prior_query", op="score", z=z)) == (15, None)
    assert wire.peek_prior_query(wire.encode("prior_query", op="option", first=z[:, 0], k=7, timeout_s=2.0)) == (21, 2.0)
    assert wire.peek_prior_query(_HEAVY) == (4096 * 13, None)
    assert wire.peek_prior_query(b"\xc1garbage") == (0, None)
    with pytest.raises(wire.WireError, match="timeout_s"):
        wire.decode(_light(timeout_s=float("nan")), expect="prior_query")


def test_a_light_query_is_answered_within_twice_its_solo_latency_while_heavy_ones_run(small_run):
    pool = PriorPool(SamplerSpec(run_dir=str(small_run)), samplers=2, limits=ServiceLimits(deadline_s=120.0))
    pool.start()
    for t in pool.threads:
        t.start()
    stop, heavy_done = threading.Event(), []
    try:
        for _ in range(10):                                   # warm-up of both samplers
            _ask(pool, _light())
        solo = [_ask(pool, _light())[1] for _ in range(20)]

        def heavy_client():
            while not stop.is_set():
                reply, seconds = _ask(pool, _HEAVY)
                assert reply["ok"], reply
                heavy_done.append(seconds)

        clients = [threading.Thread(target=heavy_client) for _ in range(3)]
        for t in clients:
            t.start()
        _wait(lambda: pool.counts["prior/heavy"] >= 1, 30)
        time.sleep(0.5)                                       # a heavy query is in a sampler's hands
        loaded = []
        for _ in range(20):
            reply, seconds = _ask(pool, _light())
            assert reply["ok"] and reply["latents"].shape == (1, 1, 4, 32)
            loaded.append(seconds)
        heavy_running = pool.lanes.heavy_running
        stop.set()
        for t in clients:
            t.join(120)
    finally:
        stop.set()
        pool.close()
    solo_p50, loaded_p50 = float(np.median(solo)), float(np.median(loaded))
    print(f"light query p50: solo {1000 * solo_p50:.1f} ms, under 3 heavy clients {1000 * loaded_p50:.1f} ms; heavy "
          f"queries {len(heavy_done)}, median {np.median(heavy_done) if heavy_done else float('nan'):.2f} s")
    assert heavy_running == 1 and heavy_done and min(heavy_done) > 5 * loaded_p50   # they ran, and they are heavy
    assert loaded_p50 <= 2 * solo_p50, (solo_p50, loaded_p50)


def test_a_query_its_client_stopped_waiting_for_is_dropped_not_computed(small_run):
    pool = PriorPool(SamplerSpec(run_dir=str(small_run)), samplers=1, limits=ServiceLimits(deadline_s=120.0))
    pool.start()                                              # one sampler: no sampler kept free of heavy queries
    for t in pool.threads:
        t.start()
    replies: list = []
    try:
        pool.enqueue("prior/sample", _Query(_HEAVY, replies))
        _wait(lambda: pool.counts["prior/heavy"] == 1)
        pool.enqueue("prior/sample", _Query(_light(timeout_s=0.2), replies))   # waits behind it, past its timeout
        pool.enqueue("prior/sample", _Query(_light(), replies))                # no timeout: answered
        _wait(lambda: len(replies) == 3)
    finally:
        pool.close()
    late = [r for r in replies if not r["ok"]]
    assert len(late) == 1 and late[0]["field"] == "deadline" and "not computed" in late[0]["error"], replies
    assert pool.counts["prior/dropped_expired"] == 1 and pool.counts["prior/queries"] == 3
    assert pool.counts["prior/batches"] == 2          # the heavy query and the light one that was waited for


def test_bench_reports_rates_latencies_cpu_per_process_and_the_model_time(small_run, capsys):
    """`lsp bench prior --json` (item 3): per client count queries/s, p50, p99 and CPU ms per query of every
    process, for the pool and the single-process baseline in the same run, and the model's own time."""
    import json

    from services.cli import main

    assert main(["bench", "prior", "--run-dir", str(small_run), "--skip-plan", "--seconds", "0.5", "--repeats", "1",
                 "--clients", "1", "3", "--samplers", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pool, base = result["explore"], result["explore_baseline"]
    assert pool["flags"][-2:] == ["--samplers", "1"] and base["flags"][-2:] == ["--samplers", "0"]
    for figures, processes in ((pool, {"router", "queryable", "sampler_0", "clients"}),
                               (base, {"router", "queryable", "clients"})):
        assert set(figures["by_clients"]) == {"1", "3"}
        for phase in figures["by_clients"].values():
            assert phase["queries_per_s"] > 0 and 0 < phase["p50_ms"] <= phase["p99_ms"]
            cpu = phase["cpu_ms_per_query"]
            assert set(cpu) == processes | {"total"} and cpu["queryable"] > 0
            assert abs(cpu["total"] - sum(v for k, v in cpu.items() if k != "total")) < 1e-9
        assert figures["model"]["p50_ms"] > 0
        assert figures["solo_over_model"] == pytest.approx(figures["solo"]["p50_ms"] / figures["model"]["p50_ms"])
    assert pool["by_clients"]["3"]["cpu_ms_per_query"]["sampler_0"] > 0                # the model ran in the sampler
    assert set(result["explore_speedup"]) >= {"queries_per_s_1_clients", "queries_per_s_3_clients", "p99_3_clients"}
