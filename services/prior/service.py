"""``lsp serve prior``: the latent space prior as a Zenoh queryable (docs/DESIGN.md "Prior service").

By default (``--samplers N``, N the usable cores) the model runs in N sampler processes behind the queryables
(:mod:`services.prior.pool`: this module's admission and reply code, :func:`serve_payloads` in each sampler);
``--samplers 0`` runs it in this process, as follows. Queryables ``prior/sample`` (explore / option / plan) and
``prior/score`` put each query on a bounded
channel; ``workers`` threads drain it, and one worker at a time runs the model (``model_lock``; off with
``--concurrent-inference``): the queries that arrive while it does are taken, with the one the next worker
already holds, as the next batch. On a loaded or small host this gives larger batches and no two threads
contending for the GIL between small torch ops (docs/results.md, prior service); the price is that a long
plan query delays explore queries until it is answered. A worker takes everything waiting (up to ``max_batch_queries``), groups
unseeded explore queries with the same (context length, horizon, temperatures) into one batched call
and answers the rest one by one; a query with a ``seed`` is answered on its own, in one piece, with a generator
seeded by it, so its latents are exactly those of the in-process prior for that query and seed (both go through
:func:`~lsp_core.highlevel.integrations.sample_ragged`, which gives rows with ``context_len`` 0 only the
prior's start token); plan queries are already one large batch (N candidates, KV-cached
sampling, one batched decode). Metrics (queries, errors, busy, deadline, batch sizes, latency) go to
``metrics/prior/0``.

What keeps the service serving (:class:`ServiceLimits`): a query that fails validation (the ``prior_query``
wire kind, :func:`lsp_core.wire.decode`, whose per-query work cap covers every op) gets an error reply naming
the field; when ``max_queued`` queries or ``max_queued_bytes`` are waiting a new one gets a ``busy`` error reply
at once (memory stays bounded under a flood); a query not answered ``deadline_s`` after it arrived gets a
``deadline`` error reply (inference runs in chunks of ``chunk_work`` latents and the deadline is checked between
them; a seeded query is checked before it starts, since splitting it would change its random draws); an
exception while answering one query is that query's error reply; and nothing a query does ends a
worker thread (a failure outside any query is logged and counted as ``prior/worker_errors``).
"""
from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import torch

from lsp_core import wire
from lsp_core.highlevel.integrations import sample_ragged
from lsp_core.highlevel.kinematic_lowlevel import rollout_root_paths

log = logging.getLogger("lsp.prior")


class DeadlineExceeded(RuntimeError):
    """A query ran past its deadline (:attr:`ServiceLimits.deadline_s`)."""


@dataclass(frozen=True)
class ServiceLimits:
    """How much the service takes on at once (``lsp serve prior --max-queued --deadline-s``)."""

    max_queued: int = 256              # queries waiting or being answered; beyond: a "busy" reply at once
    max_queued_bytes: int = 64 << 20   # their payload bytes; beyond: "busy" (memory stays flat under a flood)
    deadline_s: float = 10.0           # from arrival; past it a query gets a "deadline" reply instead of its answer
    chunk_work: int = 1 << 14          # latents per inference chunk; the deadline is checked between chunks
    heavy_work: int = 1 << 14          # latents; a larger query is heavy: the pool keeps a sampler free of them

    def __post_init__(self) -> None:
        if self.max_queued < 1 or self.max_queued_bytes < 1 or self.deadline_s <= 0 or self.chunk_work < 1 or \
                self.heavy_work < 1:
            raise ValueError(f"ServiceLimits needs max_queued, max_queued_bytes, chunk_work, heavy_work >= 1 and "
                             f"deadline_s > 0, got {self}")


class PriorEngine:
    """Answers decoded queries with a frozen prior and VAE (no bus); ``answer_batch(list) -> list[dict | Exception]``."""

    def __init__(self, vae, prior, seed: int = 0, chunk_work: int = ServiceLimits.chunk_work) -> None:
        self.vae, self.prior = vae, prior
        self.limits = wire.QueryLimits(latent_dim=prior.latent_dim)
        self.chunk_work = chunk_work
        self.generator = torch.Generator().manual_seed(seed)
        self.lock = threading.Lock()  # torch generators are not thread-safe

    def _rows(self, n_rows: int, per_row: int, deadline: float):
        """Row slices of at most ``chunk_work`` latents each; raises DeadlineExceeded between chunks."""
        step = max(1, self.chunk_work // max(1, per_row))
        for start in range(0, n_rows, step):
            if time.monotonic() > deadline:
                raise DeadlineExceeded(f"not answered within the deadline ({start} of {n_rows} rows done)")
            yield slice(start, min(n_rows, start + step))

    def _generator(self, seed: int | None) -> torch.Generator:
        """The query's own generator (``seed`` given), else a fresh one drawn from the service's stream."""
        if seed is None:
            with self.lock:
                seed = int(torch.randint(0, 2**62, (1,), generator=self.generator))
        return torch.Generator().manual_seed(int(seed))

    def _sample(self, context: np.ndarray, horizon: int, temperature: float, mixture_temperature: float,
                deadline: float = float("inf"), seed: int | None = None) -> torch.Tensor:
        g = self._generator(seed)
        ctx = torch.as_tensor(context)
        if seed is not None:
            next(self._rows(1, 1, deadline))             # a seeded query runs whole: its deadline is checked first
            return self.prior.sample(ctx, horizon, temperature, mixture_temperature, g)
        parts = [self.prior.sample(ctx[rows], horizon, temperature, mixture_temperature, g)
                 for rows in self._rows(ctx.shape[0], ctx.shape[1] + horizon, deadline)]
        return torch.cat(parts)

    def explore_group(self, queries: list[dict], deadline: float = float("inf")) -> list[dict]:
        """Explore queries of one shape in one pass (a seeded query comes alone: its answer is its own)."""
        ctx = np.concatenate([np.repeat(q["context"], q["n"], axis=0) for q in queries])
        width = ctx.shape[1]
        lengths = np.concatenate([np.repeat(q["context_len"] if q.get("context_len") is not None
                                            else np.full(len(q["context"]), width), q["n"]) for q in queries])
        q0 = queries[0]
        seed = q0["seed"] if len(queries) == 1 else None
        g = self._generator(seed)
        if seed is not None:
            next(self._rows(1, 1, deadline))
            z = sample_ragged(self.prior, ctx, lengths, q0["horizon"], q0["temperature"], q0["mixture_temperature"], g)
        else:
            z = np.concatenate([sample_ragged(self.prior, ctx[rows], lengths[rows], q0["horizon"], q0["temperature"],
                                              q0["mixture_temperature"], g)
                                for rows in self._rows(len(ctx), width + q0["horizon"], deadline)])
        out, start = [], 0
        for q in queries:
            b, n = q["context"].shape[0], q["n"]
            out.append({"latents": z[start:start + b * n].reshape(b, n, q["horizon"], -1)})
            start += b * n
        return out

    def option(self, q: dict, deadline: float = float("inf")) -> dict:
        first = q["first"]
        if q["k"] == 1:
            return {"latents": first[:, None].copy()}
        rest = self._sample(first[:, None], q["k"] - 1, 0.0, 1.0, deadline).numpy()
        return {"latents": np.concatenate([first[:, None], rest], axis=1)}

    @torch.no_grad()
    def plan(self, q: dict, deadline: float = float("inf")) -> dict:
        ctx, n, h = q["context"], q["n"], q["horizon"]
        b = ctx.shape[0]
        rep = np.repeat(ctx, n, axis=0)
        z = self._sample(rep, h, q["temperature"], q["mixture_temperature"], deadline, q.get("seed"))
        history = torch.as_tensor(rep) if rep.shape[1] else torch.zeros(b * n, 1, z.shape[-1])
        paths = torch.cat([rollout_root_paths(self.vae, history[rows], z[rows])
                           for rows in self._rows(z.shape[0], history.shape[1] + h, deadline)])
        return {"latents": z.numpy().reshape(b, n, h, -1), "root_xy": paths.numpy().reshape(b, n, h, 2)}

    @torch.no_grad()
    def score(self, q: dict, deadline: float = float("inf")) -> dict:
        z = torch.as_tensor(q["z"])
        parts = [self.prior.log_prob(z[rows]) for rows in self._rows(z.shape[0], z.shape[1], deadline)]
        return {"log_prob": torch.cat(parts).numpy()}

    def _split(self, queries: list[dict], group: list[int]) -> list[list[int]]:
        """A group of explore queries in parts of at most ``limits.max_work`` latents (memory per call bounded)."""
        parts, work = [[]], 0
        for i in group:
            q = queries[i]
            cost = q["context"].shape[0] * q["n"] * (q["context"].shape[1] + q["horizon"])
            if parts[-1] and work + cost > self.limits.max_work:
                parts.append([])
                work = 0
            parts[-1].append(i)
            work += cost
        return parts

    def answer_batch(self, queries: list[dict], deadlines: list[float] | None = None) -> list:
        """One result per query: the reply's arrays, or the exception that query raised (the others still answer)."""
        deadlines = deadlines or [float("inf")] * len(queries)
        results: list = [None] * len(queries)
        groups = defaultdict(list)
        for i, q in enumerate(queries):
            if q["op"] == "explore":
                alone = ("seed", i) if q.get("seed") is not None else ()
                groups[(q["context"].shape[1], q["horizon"], q["temperature"], q["mixture_temperature"], *alone)].append(i)
        for idx in (part for group in groups.values() for part in self._split(queries, group)):
            try:  # the group's latest deadline: no query's short timeout fails the others
                answers = self.explore_group([queries[i] for i in idx], max(deadlines[i] for i in idx))
            except Exception as exc:  # noqa: BLE001 -- the group's queries get this as their error reply
                answers = [exc.with_traceback(None)] * len(idx)    # no frames kept: zenoh queries finalise at once
            for i, r in zip(idx, answers):
                results[i] = r
        for i, q in enumerate(queries):
            if results[i] is None:
                try:
                    results[i] = getattr(self, q["op"])(q, deadlines[i])
                except Exception as exc:  # noqa: BLE001
                    results[i] = exc.with_traceback(None)
        return results


def reply_bytes(ok: bool, **fields) -> bytes:
    return wire.encode("prior_reply", ok=ok, **fields)


def _error_field(exc: Exception) -> str:
    return "deadline" if isinstance(exc, DeadlineExceeded) else "query"


class PriorService:
    """Bounded queue + worker threads around a :class:`PriorEngine`; ``attach(session)`` declares the queryables."""

    COUNTS = ("prior/queries", "prior/errors", "prior/busy", "prior/deadline", "prior/worker_errors",
              "prior/reply_failures", "prior/batches", "prior/latency_ms_sum", "prior/queued")

    def __init__(self, engine: PriorEngine, workers: int = 2, max_batch_queries: int = 64,
                 limits: ServiceLimits | None = None, concurrent_inference: bool = False) -> None:
        self.engine, self.max_batch = engine, max_batch_queries
        self.limits = limits or ServiceLimits()
        self.channel: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.counts = dict.fromkeys(self.COUNTS, 0)
        self.counts["prior/latency_ms_sum"] = 0.0
        self.count_lock = threading.Lock()
        self._queued_bytes = 0
        self.model_lock = contextlib.nullcontext() if concurrent_inference else threading.Lock()
        self.threads = [threading.Thread(target=self._work, name=f"prior-worker-{i}", daemon=True) for i in range(workers)]
        self.entities: list = []

    def attach(self, declare, session) -> None:
        for key in ("prior/sample", "prior/score"):
            declare(session.declare_queryable(key, lambda query, key=key: self.enqueue(key, query)))
        for t in self.threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5)

    def _count(self, **deltas) -> None:
        with self.count_lock:
            for name, delta in deltas.items():
                self.counts[f"prior/{name}"] += delta

    def _reply(self, query, key: str, data: bytes) -> None:
        try:
            query.reply(key, data)
        except Exception as exc:  # noqa: BLE001 -- the querier may be gone; the service goes on
            self._count(reply_failures=1)
            log.debug("reply on %s failed: %s", key, exc)

    def enqueue(self, key: str, query) -> None:
        """The queryable's callback: admit the query, or reply ``busy`` at once when the queue is full."""
        payload = query.payload
        size = 0 if payload is None else len(payload)
        if size > wire.MAX_BYTES["prior_query"]:       # refused before it is copied or takes queue memory
            self._count(queries=1, errors=1)
            self._reply(query, key, reply_bytes(False, field="size", error=f"{size} bytes exceeds the cap of "
                                                f"{wire.MAX_BYTES['prior_query']}"))
            return
        with self.count_lock:
            waiting = self.counts["prior/queued"]
            busy = waiting >= self.limits.max_queued or self._queued_bytes + size > self.limits.max_queued_bytes
            if busy:
                self.counts["prior/busy"] += 1
                self.counts["prior/queries"] += 1
            else:
                self.counts["prior/queued"] += 1
                self._queued_bytes += size
        if busy:
            self._reply(query, key, reply_bytes(False, field="busy", error=f"the prior service is busy ({waiting} "
                                                "queries waiting); retry later"))
            return
        self._admit((time.monotonic(), key, query, size))

    def _admit(self, item: tuple) -> None:
        """An admitted ``(arrival, key, query, size)`` onto the channel the workers drain."""
        self.channel.put(item)

    def _drain(self) -> list:
        try:
            items = [self.channel.get(timeout=0.2)]
        except queue.Empty:
            return []
        return self._take_waiting(items)

    def _take_waiting(self, items: list) -> list:
        """``items`` plus the queries waiting on the channel, up to ``max_batch_queries`` in all."""
        while len(items) < self.max_batch:
            try:
                items.append(self.channel.get_nowait())
            except queue.Empty:
                break
        return items

    def _release(self, items: list) -> None:
        """The queue budget of ``items`` is free again once they are answered (not when drained)."""
        with self.count_lock:
            self.counts["prior/queued"] -= len(items)
            self._queued_bytes -= sum(item[3] for item in items)

    def _work(self) -> None:
        torch.set_num_threads(1)
        while not self.stop.is_set():
            items = self._drain()
            if not items:
                continue
            try:
                with self.model_lock:  # one worker at a time runs the model; what arrived meanwhile joins its batch
                    self._serve(self._take_waiting(items))
            except Exception:  # noqa: BLE001 -- a worker never dies: log, count, take the next queries
                log.exception("prior worker: failure outside any query")
                self._count(worker_errors=1)
            finally:
                self._release(items)
            del items  # a zenoh query is finalised when its last reference goes

    def _serve(self, items: list) -> None:
        payloads = [(key, b"" if query.payload is None else query.payload.to_bytes(), arrived)
                    for arrived, key, query, *_ in items]
        self._finish(items, serve_payloads(self.engine, payloads, self.limits.deadline_s))

    def _finish(self, items: list, outcomes: list) -> None:
        """Reply to each of ``items`` with its ``(outcome, reply bytes)`` (:func:`serve_payloads`) and count them."""
        now, latency = time.monotonic(), 0.0
        counted = {"ok": 0, "error": 0, "deadline": 0}
        for (arrived, key, query, *_), (outcome, data) in zip(items, outcomes):
            counted[outcome] += 1
            if outcome == "ok":
                latency += 1000 * (now - arrived)
            self._reply(query, key, data)
        self._count(queries=len(items), errors=counted["error"], deadline=counted["deadline"], batches=1,
                    latency_ms_sum=latency)


def serve_payloads(engine: PriorEngine, items: list, deadline_s: float) -> list[tuple[str, bytes]]:
    """Answer ``(key, payload bytes, arrival time)`` items with ``engine``: one ``(outcome, reply bytes)`` each,
    outcome ``ok``, ``error`` (the wire field named) or ``deadline``; one batch, never raises for a query.

    The in-process service (:class:`PriorService`) and each sampler process of the pool
    (:mod:`services.prior.pool`) call this: decoding with the work caps of ``engine.limits``, the op-vs-key check,
    the deadline and the reply encoding are the same in both (arrival times are ``time.monotonic``, one clock
    for all processes of a host)."""
    out: list = [None] * len(items)
    good = []
    for i, (key, payload, arrived) in enumerate(items):
        try:
            if time.monotonic() - arrived > deadline_s:
                raise DeadlineExceeded("waited past the deadline before a worker was free")
            decoded = wire.decode(payload, expect="prior_query", limits=engine.limits)
            if (key == "prior/score") != (decoded["op"] == "score"):
                raise wire.WireError("op", f"op {decoded['op']!r} is not served on {key}")
            if decoded.get("timeout_s") is not None and time.monotonic() - arrived > decoded["timeout_s"]:
                raise DeadlineExceeded("its client stopped waiting (timeout_s) before a worker was free: not computed")
            good.append((i, arrived + min(deadline_s, decoded.get("timeout_s") or deadline_s), decoded))
        except wire.WireError as exc:
            out[i] = ("error", reply_bytes(False, field=exc.field, error=exc.reason))
        except DeadlineExceeded as exc:
            out[i] = ("deadline", reply_bytes(False, field="deadline", error=str(exc)))
    results = engine.answer_batch([d for *_, d in good], [until for _, until, _ in good]) if good else []
    for (i, _, _), result in zip(good, results):
        if not isinstance(result, Exception):
            try:
                out[i] = ("ok", reply_bytes(True, **result))
                continue
            except Exception as exc:  # noqa: BLE001 -- an answer the wire refuses is that query's error reply
                result = exc
        late = isinstance(result, DeadlineExceeded)
        if not late:
            log.warning("prior query failed: %s: %s", type(result).__name__, result)
        out[i] = ("deadline" if late else "error",
                  reply_bytes(False, field=_error_field(result), error=f"{type(result).__name__}: {result}"))
    return out


def return_large_buffers_to_the_os(threshold: int = 1 << 20) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes: query payloads and inference buffers above it are
    mapped and unmapped, so memory is given back after a flood instead of fragmenting the heap (glibc would
    otherwise raise the threshold after the first large free). False where there is no glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, threshold))       # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


def main(args) -> int:
    """Run the service until SIGINT/SIGTERM (``lsp serve prior``): ``--samplers N`` sampler processes behind the
    queryables (:mod:`services.prior.pool`), or with ``--samplers 0`` the model in this process (worker threads)."""
    from services.bus.session import Bus, StopOnSignal, bus_config_from_args
    from services.prior.pool import PriorPool, SamplerSpec, default_samplers

    logging.basicConfig(level=logging.INFO, format="%(asctime)s prior %(levelname)s %(message)s")
    return_large_buffers_to_the_os()
    torch.set_num_threads(max(1, args.threads))
    limits = ServiceLimits(max_queued=args.max_queued, deadline_s=args.deadline_s)
    samplers = default_samplers() if getattr(args, "samplers", None) is None else args.samplers
    if samplers > 0:
        spec = SamplerSpec(run_dir=str(args.run_dir), prior_name=args.prior_name, precision=args.precision,
                           compile=args.compile, device=args.device, sampler=args.sampler, threads=args.threads,
                           seed=args.seed)
        service = PriorPool(spec, samplers, limits=limits)
        try:
            service.start()
        except RuntimeError as exc:
            from services.cli.common import ConfigError

            raise ConfigError(f"--run-dir {args.run_dir}: {exc}") from None
        shape = f"{samplers} sampler processes (pids {', '.join(str(p) for p in service.pids())})"
    else:
        from lsp_core.highlevel.pretrained import load_models
        from lsp_core.models.prior_sampler import configure_prior

        vae, prior = load_models(args.run_dir, args.prior_name)
        configure_prior(prior, args.precision, args.compile, args.device, args.sampler)  # --precision ... --sampler
        service = PriorService(PriorEngine(vae, prior, args.seed, limits.chunk_work), workers=args.workers,
                               limits=limits, concurrent_inference=args.concurrent_inference)
        shape = f"{args.workers} workers in this process"
    try:
        with StopOnSignal() as stop, Bus(bus_config_from_args(args), "prior", "0", stop) as bus:
            service.attach(bus.declare, bus.session)
            print(f"prior service ready: namespace {args.namespace!r}, run dir {args.run_dir}, {shape}", flush=True)
            last = time.monotonic()
            while not stop.wait(0.5):
                if time.monotonic() - last >= args.metrics_every_s:
                    last = time.monotonic()
                    with service.count_lock:
                        counts = dict(service.counts)
                    bus.publish_metrics(counts)
                    log.info("queries %d errors %d busy %d deadline %d batches %d", counts["prior/queries"],
                             counts["prior/errors"], counts["prior/busy"], counts["prior/deadline"],
                             counts["prior/batches"])
            service.close()                  # while the session is open: the last queries still get their replies
    finally:
        service.close()
    return 0
