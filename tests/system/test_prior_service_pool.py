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


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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
        _stop(service)
        _stop(router)
    text = log_path.read_text()
    counts = {o: outcomes.count(o) for o in set(outcomes)}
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
                  and pool.channel.qsize() == 0)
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
