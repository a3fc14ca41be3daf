"""The prior service with real processes (docs/DESIGN.md "Prior service"): a router and `lsp serve prior` as
subprocesses; answers agree with the same checkpoint loaded here; bad queries get error replies naming
the field while the service keeps serving; 16 concurrent clients; a service that dies makes Explore
fall back to the policy (counted) and queries succeed again once it is back."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

import msgpack
import numpy as np
import pytest
import torch

from lsp_core import wire
from services.bus.prior_client import PriorClient, PriorQueryError
from lsp_core.highlevel import integrations as integ

torch.set_num_threads(1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(*argv) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "services.cli", *argv], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_ready(client: PriorClient, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            client.explore(np.zeros((1, 1, 32), np.float32), 1, 1)
            return
        except integ.PriorUnavailable:
            time.sleep(0.3)
    raise AssertionError("prior service did not come up")


@pytest.fixture(scope="module")
def service(tiny_models):
    run_dir = tiny_models[0]
    port, name = _free_port(), f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{port}"
    router = _spawn("router", "--listen", endpoint)
    argv = ("serve", "prior", "--run-dir", str(run_dir), "--connect", endpoint, "--namespace", name, "--workers", "2")
    state = {"proc": _spawn(*argv), "argv": argv}
    client = None
    try:
        client = PriorClient(connect=endpoint, run=name, timeout_s=3.0, open_timeout_s=60.0)   # the router is starting
        _wait_ready(client)
        yield client, state, tiny_models
    finally:
        if client is not None:
            client.close()
        _stop(state["proc"])
        _stop(router)


def test_service_answers_match_the_checkpoint(service):
    client, _, (_, vae, prior) = service
    first = np.tanh(np.random.default_rng(0).normal(size=(3, 32))).astype(np.float32)
    option = client.option(first, 4)
    expected = prior.sample(torch.as_tensor(first)[:, None], 3, temperature=0.0).numpy()
    assert option.shape == (3, 4, 32) and np.allclose(option[:, 0], first) and np.allclose(option[:, 1:], expected, atol=1e-5)
    z = prior.sample(torch.zeros(2, 1, 32), 6, generator=torch.Generator().manual_seed(1))
    assert np.allclose(client.score(z.numpy()), prior.log_prob(z).detach().numpy(), atol=1e-3)
    explore = client.explore(np.zeros((2, 1, 32), np.float32), n=3, horizon=5)
    assert explore.shape == (2, 3, 5, 32) and (np.abs(explore) < 1).all()
    latents, paths = client.plan(np.zeros((1, 1, 32), np.float32), n=16, horizon=8)
    assert latents.shape == (1, 16, 8, 32) and paths.shape == (1, 16, 8, 2) and np.isfinite(paths).all()


def test_seeded_query_matches_the_in_process_prior(service):
    """The same seeded query (ragged context: row 0 just reset, others with 1 and 3 real latents; both
    temperatures) returns identical latents from ``lsp serve prior`` and from LocalPrior; the seed, the
    mixture temperature and every context latent change the answer, so each is honoured."""
    client, _, (_, _, prior) = service
    local = integ.LocalPrior(prior, seed=123)
    rng = np.random.default_rng(3)
    context = np.tanh(rng.normal(size=(3, 3, 32))).astype(np.float32)
    context[0] = 0.0
    lengths = np.array([0, 1, 3])
    for temperature, mix in ((1.0, 1.0), (0.7, 0.3), (0.0, 1.0)):
        remote = client.sample(context, 4, temperature, mix, lengths=lengths, seed=77)
        mine = local.sample(context, 4, temperature, mix, lengths=lengths, seed=77)
        assert remote.shape == (3, 4, 32)
        np.testing.assert_array_equal(remote, mine)
    other_seed = client.sample(context, 4, 1.0, 1.0, lengths=lengths, seed=78)
    assert np.abs(other_seed - local.sample(context, 4, 1.0, 1.0, lengths=lengths, seed=77)).max() > 1e-3
    other_mix = client.sample(context, 4, 1.0, 0.0, lengths=lengths, seed=77)
    assert np.abs(other_mix - local.sample(context, 4, 1.0, 1.0, lengths=lengths, seed=77)).max() > 1e-3
    last_only = client.sample(context[:, -1:], 4, 0.0, lengths=np.minimum(lengths, 1), seed=77)   # temperature 0:
    whole = client.sample(context, 4, 0.0, lengths=lengths, seed=77)                              # the whole context
    assert np.abs(whole[2] - last_only[2]).max() > 1e-4       # the latents before the last one reached the prior
    np.testing.assert_allclose(whole[:2], last_only[:2], atol=1e-5)   # rows 0, 1 had no more (batching: float noise)


def _raw_query(client: PriorClient, key: str, payload: bytes) -> dict:
    for reply in client.session.get(key, payload=payload, timeout=3.0):
        return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    raise AssertionError("no reply")


def test_bad_queries_get_error_replies_naming_the_field(service):
    client = service[0]
    ctx = np.zeros((1, 1, 32), np.float32)
    nan_ctx = ctx.copy()
    nan_ctx[0, 0, 5] = np.nan
    with pytest.raises(PriorQueryError, match="'context'.*NaN"):
        client.explore(nan_ctx, 1, 3)
    with pytest.raises(PriorQueryError, match="'context'.*latent size 16"):
        client.explore(np.zeros((1, 1, 16), np.float32), 1, 3)
    with pytest.raises(PriorQueryError, match="'n'"):
        client.explore(ctx, 10**6, 3)
    with pytest.raises(PriorQueryError, match="'horizon'"):
        client.plan(ctx, 1024, 10**5)
    wrong_version = msgpack.packb({"schema": wire.SCHEMA_VERSION + 7, "kind": "prior_query", "op": "explore"})
    assert _raw_query(client, "prior/sample", wrong_version)["field"] == "schema"
    assert _raw_query(client, "prior/sample", b"\xc1garbage")["field"] == "msgpack"
    misrouted = wire.encode("prior_query", op="explore", context=ctx, n=1, horizon=2)
    assert _raw_query(client, "prior/score", misrouted)["field"] == "op"
    assert client.explore(ctx, 1, 2).shape == (1, 1, 2, 32)  # still serving


def test_sixteen_concurrent_clients_are_all_answered(service):
    client = service[0]
    results, errors = [], []

    def worker():
        try:
            for _ in range(5):
                results.append(client.explore(np.zeros((1, 1, 32), np.float32), 1, 4).shape)
        except Exception as exc:  # collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and results == [(1, 1, 4, 32)] * 80


def test_dead_service_means_fallback_then_recovery(service):
    client, state, _ = service
    explore = integ.Explore(integ.ExploreConfig(eps_start=1.0), client, num_envs=2, latent_dim=32, seed=0)
    history = np.zeros((2, 1, 32), np.float32)
    _stop(state["proc"])
    client.timeout_s = 0.5
    z, from_prior = explore.select(np.zeros((2, 32), np.float32), history, 0)
    assert not from_prior.any() and explore.counts["explore/prior_failures"] > 0 and (z == 0).all()
    state["proc"] = _spawn(*state["argv"])
    client.timeout_s = 3.0
    _wait_ready(client)
    for _ in range(20):  # eps = 1: an idle env starts a segment unless k = 0
        z, from_prior = explore.select(np.zeros((2, 32), np.float32), history, 0)
        if from_prior.any():
            break
    assert from_prior.any() and (np.abs(z[from_prior]) < 1).all()


# --- hostile clients (DESIGN.md "Trust"): overflow shapes, work caps, a flood, deadlines ---

def _overflow_query(op: str) -> bytes:
    name = "z" if op == "score" else "context"
    fields = {"z": np.zeros((1, 1, 32), np.float32)} if op == "score" else \
        {"context": np.zeros((1, 1, 32), np.float32), "n": 1, "horizon": 2}
    raw = msgpack.unpackb(wire.encode("prior_query", op=op, **fields), raw=False)
    raw[name] = {"dtype": "float32", "shape": [2**32, 2**32, 0], "data": b""}   # int64 size arithmetic wraps to 0
    return msgpack.packb(raw, use_bin_type=True)


def test_overflow_shapes_on_every_queryable_leave_every_worker_serving(service):
    client = service[0]
    for _ in range(3):                                   # more than the service's 2 workers
        assert _raw_query(client, "prior/sample", _overflow_query("explore"))["field"] == "context"
        assert _raw_query(client, "prior/sample", _overflow_query("plan"))["field"] == "context"
        assert _raw_query(client, "prior/score", _overflow_query("score"))["field"] == "z"
    with pytest.raises(PriorQueryError, match="'k'.*work cap"):
        client.option(np.zeros((4096, 32), np.float32), 1000)      # B x k is capped like every op
    shapes = [client.explore(np.zeros((1, 1, 32), np.float32), 1, 2).shape for _ in range(10)]
    assert shapes == [(1, 1, 2, 32)] * 10


def _flood(client, payload: bytes, count: int) -> list[dict]:
    handlers = [client.session.get("prior/sample", payload=payload, timeout=60.0) for _ in range(count)]
    replies = []
    for handler in handlers:
        for reply in handler:
            assert reply.ok is not None, f"error reply: {reply.err.payload.to_string()}"
            replies.append(wire.decode(reply.ok.payload.to_bytes(), expect="prior_reply"))
    return replies


def test_a_flood_gets_busy_replies_and_memory_stays_flat(service):
    import psutil

    client, state, _ = service
    proc = psutil.Process(state["proc"].pid)

    def resident() -> int:             # the queryable process and its sampler processes (--samplers, the pool)
        return sum(p.memory_info().rss for p in [proc, *proc.children()])

    rss = [resident()]
    big = wire.encode("prior_query", op="explore", context=np.zeros((4096, 14, 32), np.float32), n=1, horizon=1)
    assert len(big) > 7 << 20                          # 40 of them: 290 MB offered at once
    for _ in range(2):
        start = time.monotonic()
        replies = _flood(client, big, 40)
        busy = [r for r in replies if not r["ok"] and r["field"] == "busy"]
        late = [r for r in replies if not r["ok"] and r["field"] == "deadline"]
        answered = [r for r in replies if r["ok"]]
        assert len(replies) == 40 and len(busy) >= 20 and answered and len(busy) + len(late) + len(answered) == 40
        assert time.monotonic() - start < 50           # every query has its reply, none waits for the client timeout
        rss.append(resident())
    growth = np.diff(rss) / 2**20
    assert growth[0] < 400 and growth[1] < 100, f"the service grew {growth} MB over two floods"
    assert client.explore(np.zeros((1, 1, 32), np.float32), 1, 2).shape == (1, 1, 2, 32)


def test_engine_deadlines_and_chunking(tiny_models):
    from services.prior.service import DeadlineExceeded, PriorEngine

    _, vae, prior = tiny_models
    first = np.tanh(np.random.default_rng(0).normal(size=(6, 32))).astype(np.float32)
    whole = PriorEngine(vae, prior).option({"first": first, "k": 5})["latents"]
    chunked = PriorEngine(vae, prior, chunk_work=5).option({"first": first, "k": 5})["latents"]   # one row a chunk
    assert np.allclose(whole, chunked, atol=1e-5)      # deterministic option: chunks change nothing
    plan = {"op": "plan", "context": np.zeros((1, 1, 32), np.float32), "n": 64, "horizon": 8, "temperature": 1.0,
            "mixture_temperature": 1.0}
    results = PriorEngine(vae, prior, chunk_work=9).answer_batch([plan, {"op": "option", "first": first, "k": 2}],
                                                                 [time.monotonic() - 1.0, float("inf")])
    assert isinstance(results[0], DeadlineExceeded) and results[1]["latents"].shape == (6, 2, 32)
