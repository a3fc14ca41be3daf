"""``lsp serve prior``: the latent space prior as a Zenoh queryable (DESIGN.md "Prior service").

Queryables ``prior/sample`` (explore / option / plan) and ``prior/score`` put each query on a channel;
``workers`` threads drain it. A worker takes everything waiting (up to ``max_batch_queries``), groups
explore queries with the same (context length, horizon, temperature) into one batched ``sample`` call
and answers the rest one by one: plan queries are already one large batch (N candidates, KV-cached
sampling, one batched decode). A query that fails validation gets an error reply naming the field
(:func:`services.bus.prior_client.decode_query`); an exception while answering is replied as an error too,
so the service keeps serving. Metrics (queries, errors, batch sizes, latency) go to ``metrics/prior/0``.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict

import numpy as np
import torch

from lsp_core import wire
from lsp_core.highlevel.kinematic_lowlevel import rollout_root_paths
from services.bus.prior_client import QueryLimits, decode_query, encode_msg

log = logging.getLogger("lsp.prior")


class PriorEngine:
    """Answers decoded queries with a frozen prior and VAE (no bus); ``answer_batch(list) -> list[dict]``."""

    def __init__(self, vae, prior, seed: int = 0) -> None:
        self.vae, self.prior = vae, prior
        self.limits = QueryLimits(latent_dim=prior.latent_dim)
        self.generator = torch.Generator().manual_seed(seed)
        self.lock = threading.Lock()  # torch generators are not thread-safe

    def _sample(self, context: np.ndarray, horizon: int, temperature: float, mixture_temperature: float) -> torch.Tensor:
        with self.lock:
            g = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,), generator=self.generator)))
        return self.prior.sample(torch.as_tensor(context), horizon, temperature, mixture_temperature, g)

    def explore_group(self, queries: list[dict]) -> list[dict]:
        """Same-shaped explore queries in one forward pass."""
        ctx = np.concatenate([np.repeat(q["context"], q["n"], axis=0) for q in queries])
        q0 = queries[0]
        z = self._sample(ctx, q0["horizon"], q0["temperature"], q0["mixture_temperature"]).numpy()
        out, start = [], 0
        for q in queries:
            b, n = q["context"].shape[0], q["n"]
            out.append({"latents": z[start:start + b * n].reshape(b, n, q["horizon"], -1)})
            start += b * n
        return out

    def option(self, q: dict) -> dict:
        first = q["first"]
        if q["k"] == 1:
            return {"latents": first[:, None].copy()}
        rest = self._sample(first[:, None], q["k"] - 1, 0.0, 1.0).numpy()
        return {"latents": np.concatenate([first[:, None], rest], axis=1)}

    @torch.no_grad()
    def plan(self, q: dict) -> dict:
        ctx, n, h = q["context"], q["n"], q["horizon"]
        b = ctx.shape[0]
        rep = np.repeat(ctx, n, axis=0)
        z = self._sample(rep, h, q["temperature"], q["mixture_temperature"])
        history = torch.as_tensor(rep) if rep.shape[1] else torch.zeros(b * n, 1, z.shape[-1])
        paths = rollout_root_paths(self.vae, history, z)
        return {"latents": z.numpy().reshape(b, n, h, -1), "root_xy": paths.numpy().reshape(b, n, h, 2)}

    @torch.no_grad()
    def score(self, q: dict) -> dict:
        return {"log_prob": self.prior.log_prob(torch.as_tensor(q["z"])).numpy()}

    def answer_batch(self, queries: list[dict]) -> list[dict]:
        results: list[dict | None] = [None] * len(queries)
        groups = defaultdict(list)
        for i, q in enumerate(queries):
            if q["op"] == "explore":
                groups[(q["context"].shape[1], q["horizon"], q["temperature"], q["mixture_temperature"])].append(i)
        for idx in groups.values():
            for i, r in zip(idx, self.explore_group([queries[i] for i in idx])):
                results[i] = r
        for i, q in enumerate(queries):
            if results[i] is None:
                results[i] = getattr(self, q["op"])(q)
        return results


def reply_bytes(ok: bool, **fields) -> bytes:
    return encode_msg("prior_reply", ok=ok, **fields)


class PriorService:
    """Queue + worker threads around a :class:`PriorEngine`; ``attach(session)`` declares the queryables."""

    def __init__(self, engine: PriorEngine, workers: int = 2, max_batch_queries: int = 64) -> None:
        self.engine, self.max_batch = engine, max_batch_queries
        self.channel: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.counts = {"prior/queries": 0, "prior/errors": 0, "prior/batches": 0, "prior/latency_ms_sum": 0.0}
        self.count_lock = threading.Lock()
        self.threads = [threading.Thread(target=self._work, name=f"prior-worker-{i}", daemon=True) for i in range(workers)]
        self.entities: list = []

    def attach(self, declare, session) -> None:
        for key in ("prior/sample", "prior/score"):
            declare(session.declare_queryable(key, lambda query, key=key: self.channel.put((time.monotonic(), key, query))))
        for t in self.threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5)

    def _drain(self) -> list:
        try:
            items = [self.channel.get(timeout=0.2)]
        except queue.Empty:
            return []
        while len(items) < self.max_batch:
            try:
                items.append(self.channel.get_nowait())
            except queue.Empty:
                break
        return items

    def _work(self) -> None:
        torch.set_num_threads(1)
        while not self.stop.is_set():
            items = self._drain()
            if items:
                self._serve(items)
            del items  # a zenoh query is finalised when its last reference goes

    def _serve(self, items: list) -> None:
        good, errors = [], 0
        for arrived, key, query in items:
            try:
                payload = query.payload
                decoded = decode_query(b"" if payload is None else payload.to_bytes(), self.engine.limits)
                if (key == "prior/score") != (decoded["op"] == "score"):
                    raise wire.WireError("op", f"op {decoded['op']!r} is not served on {key}")
                good.append((arrived, key, query, decoded))
            except wire.WireError as exc:
                errors += 1
                query.reply(key, reply_bytes(False, field=exc.field, error=exc.reason))
        try:
            results = self.engine.answer_batch([d for *_, d in good]) if good else []
        except Exception as exc:  # answer every waiting query, keep serving
            log.exception("prior batch failed")
            results = None
            for _, key, query, _ in good:
                errors += 1
                query.reply(key, reply_bytes(False, field="query", error=f"{type(exc).__name__}: {exc}"))
        now = time.monotonic()
        for (arrived, key, query, _), result in zip(good, results or []):
            query.reply(key, reply_bytes(True, **result))
        with self.count_lock:
            self.counts["prior/queries"] += len(items)
            self.counts["prior/errors"] += errors
            self.counts["prior/batches"] += 1
            self.counts["prior/latency_ms_sum"] += sum(1000 * (now - a) for a, *_ in good)


def main(args) -> int:
    """Run the service until SIGINT/SIGTERM (``lsp serve prior``)."""
    from lsp_core.highlevel.pretrained import load_models
    from lsp_core.models.prior_sampler import configure_prior
    from services.bus.session import Bus, StopOnSignal, bus_config_from_args

    logging.basicConfig(level=logging.INFO, format="%(asctime)s prior %(levelname)s %(message)s")
    torch.set_num_threads(max(1, args.threads))
    vae, prior = load_models(args.checkpoint, args.prior_name)
    configure_prior(prior, args.precision, args.compile, args.device)  # --precision / --compile / --device
    service = PriorService(PriorEngine(vae, prior, args.seed), workers=args.workers)
    with StopOnSignal() as stop, Bus(bus_config_from_args(args), "prior", "0", stop) as bus:
        service.attach(bus.declare, bus.session)
        print(f"prior service ready: run {args.run!r}, checkpoint {args.checkpoint}, {args.workers} workers", flush=True)
        last = time.monotonic()
        while not stop.wait(0.5):
            if time.monotonic() - last >= args.metrics_every_s:
                last = time.monotonic()
                with service.count_lock:
                    counts = dict(service.counts)
                bus.publish_metrics(counts)
                log.info("queries %d errors %d batches %d", counts["prior/queries"], counts["prior/errors"],
                         counts["prior/batches"])
        service.close()
    return 0

