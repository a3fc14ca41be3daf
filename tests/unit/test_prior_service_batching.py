"""The prior service's workers take turns at the model (services/prior/service.py ``model_lock``): queries that
arrive while one worker runs the model are answered in its next batch, one sampler call, not a batch per worker.

Queries go through the real queue, decoding, engine and reply encoding; only the bus transport is replaced by
a stand-in that carries the payload bytes and records the reply (what a Zenoh query offers the service)."""
from __future__ import annotations

import threading
import time

import numpy as np
import torch

from lsp_core import wire
from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig
from services.prior.service import PriorEngine, PriorService

torch.set_num_threads(1)


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


class _Query:
    """What the service reads from a Zenoh query: ``payload`` and ``reply(key, bytes)``."""

    def __init__(self, payload: bytes, replies: list, done: threading.Event, expect: int) -> None:
        self.payload, self.replies, self.done, self.expect = _Payload(payload), replies, done, expect

    def reply(self, key: str, data: bytes) -> None:
        self.replies.append(wire.decode(data, expect="prior_reply"))
        if len(self.replies) == self.expect:
            self.done.set()


def _wait(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_queries_arriving_while_the_model_runs_form_the_next_batch():
    torch.manual_seed(0)
    prior = TransformerPrior(TransformerPriorConfig(embed_dim=32, mlp_hidden=32, num_blocks=1, max_len=8)).eval()
    service = PriorService(PriorEngine(None, prior), workers=2)
    replies, done = [], threading.Event()
    payload = wire.encode("prior_query", op="explore", context=np.zeros((1, 1, 32), np.float32), n=1, horizon=3,
                          temperature=1.0, mixture_temperature=1.0)

    def send():
        service.enqueue("prior/sample", _Query(payload, replies, done, expect=10))

    for t in service.threads:
        t.start()
    try:
        with service.model_lock:  # the model is busy: each worker takes one query and waits for its turn
            send()
            _wait(lambda: service.channel.qsize() == 0)
            send()
            _wait(lambda: service.channel.qsize() == 0)
            for _ in range(8):
                send()
            time.sleep(0.3)
            assert service.channel.qsize() == 8  # both workers hold a query and wait for the model
        assert done.wait(30)
    finally:
        service.close()
    assert all(r["ok"] and r["latents"].shape == (1, 1, 3, 32) for r in replies)
    # the first worker to get the model takes the 8 that waited: 2 batches for 10 queries (3+ without the turn-taking)
    assert service.counts["prior/batches"] == 2 and service.counts["prior/queries"] == 10
