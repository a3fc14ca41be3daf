"""The prior service's sampler pool (``lsp serve prior --samplers N``; docs/DESIGN.md "Prior service").

The process that holds the Zenoh session keeps the one pair of queryables the clients know (``prior/sample``,
``prior/score``) and does only the bus work: admission (the size cap, ``max_queued`` and ``max_queued_bytes``,
a ``busy`` reply at once beyond them), handing queries on and sending the replies. N sampler processes
(``multiprocessing`` spawn, each loads the models once) do the rest: decoding with the per-query work caps,
the model, the deadline checks between chunks and the reply encoding (:func:`~services.prior.service.serve_payloads`,
the same code as the in-process service). One feeder thread per sampler takes what waits on the shared channel
(up to ``max_batch_queries``) whenever its sampler is idle, sends the payload bytes over a pipe and waits for the
reply bytes: an idle sampler pulls the next work, so the load spreads by itself and what arrives while a sampler
runs forms its next batch.

A sampler that dies (its pipe closes) or hangs (no answer ``hang_grace_s`` past its batch's last deadline: it is
killed) is restarted by its feeder; each query it held is put back on the channel once, for another sampler,
or, when it was already put back once (a query that kills samplers) or its deadline has passed, refused with an
error reply (field ``sampler`` or ``deadline``). No admitted query goes without a reply. Counted in
``prior/sampler_restarts``, ``prior/sampler_retried`` and ``prior/sampler_refused``; ``prior/samplers_alive``.
"""
from __future__ import annotations

import collections
import logging
import multiprocessing
import os
import signal
import threading
import time
from dataclasses import dataclass

from lsp_core import wire
from services.prior.service import PriorService, ServiceLimits, reply_bytes

log = logging.getLogger("lsp.prior.pool")


def default_samplers() -> int:
    """The cores this process may run on (``os.sched_getaffinity``), at least 1: ``--samplers``' default."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:          # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class SamplerSpec:
    """What a sampler process loads and how it samples (the ``lsp serve prior`` flags it needs)."""

    run_dir: str
    prior_name: str = "prior"
    precision: str = "fp32"
    compile: bool = False
    device: str = "cpu"
    sampler: str = "fast"
    threads: int = 1
    seed: int = 0
    chunk_work: int = ServiceLimits.chunk_work
    deadline_s: float = ServiceLimits.deadline_s


def _sampler_seed(seed: int, index: int, generation: int) -> int:
    """A distinct unseeded stream per sampler and per restart (a restarted sampler does not repeat draws)."""
    import numpy as np

    return int(np.random.SeedSequence([seed, index, generation]).generate_state(1, np.uint64)[0] % (2**62))


def sampler_main(conn, spec: SamplerSpec, index: int, generation: int) -> None:
    """A sampler process: load the models, say ``("ready", pid)``, then answer batches until the pipe closes.

    A batch is a list of ``(key, payload bytes, arrival time)``; the answer a list of ``(outcome, reply bytes)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the queryable process decides when samplers stop
    try:
        import torch

        from lsp_core.highlevel.pretrained import load_models
        from lsp_core.models.prior_sampler import configure_prior
        from services.prior.service import PriorEngine, return_large_buffers_to_the_os

        return_large_buffers_to_the_os()
        torch.set_num_threads(max(1, spec.threads))
        vae, prior = load_models(spec.run_dir, spec.prior_name)
        configure_prior(prior, spec.precision, spec.compile, spec.device, spec.sampler)
        engine = PriorEngine(vae, prior, _sampler_seed(spec.seed, index, generation), spec.chunk_work)
    except Exception as exc:  # noqa: BLE001 -- reported to the queryable process in one line
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    from services.prior.service import serve_payloads

    conn.send(("ready", os.getpid()))
    while True:
        try:
            batch = conn.recv()
        except (EOFError, OSError):
            return
        if batch is None:
            return
        conn.send(serve_payloads(engine, batch, spec.deadline_s))


class SamplerLost(RuntimeError):
    """The sampler process died or hung while it held a batch."""


class _Sampler:
    """One sampler process and its end of the pipe; ``start`` waits for its ``ready``."""

    def __init__(self, spec: SamplerSpec, index: int, start_timeout_s: float) -> None:
        self.spec, self.index, self.start_timeout_s = spec, index, start_timeout_s
        self.generation = 0
        self.proc = self.conn = None

    def start(self) -> None:
        ctx = multiprocessing.get_context("spawn")     # no fork of a process that runs Zenoh's threads
        mine, theirs = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=sampler_main, args=(theirs, self.spec, self.index, self.generation),
                           name=f"prior-sampler-{self.index}", daemon=True)
        proc.start()
        theirs.close()                                 # its death closes the pipe: recv raises EOFError
        self.generation += 1
        try:
            if not mine.poll(self.start_timeout_s):
                raise SamplerLost(f"sampler {self.index} not ready within {self.start_timeout_s:g}s")
            kind, detail = mine.recv()
        except (EOFError, OSError):
            proc.join(5)
            kind, detail = "failed", f"exited with code {proc.exitcode}"
        except SamplerLost:
            proc.kill()
            proc.join()
            mine.close()
            raise
        if kind != "ready":
            proc.join(5)
            mine.close()
            raise SamplerLost(f"sampler {self.index} did not start: {detail}")
        self.proc, self.conn = proc, mine

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def ask(self, batch: list, give_up_at: float, stop: threading.Event) -> list:
        """Send ``batch``, wait for its answers; SamplerLost when the process dies or ``give_up_at`` passes."""
        try:
            self.conn.send(batch)
            while not self.conn.poll(0.2):
                if not self.proc.is_alive():
                    raise SamplerLost(f"sampler {self.index} (pid {self.pid}) died (exit code {self.proc.exitcode})")
                if time.monotonic() > give_up_at:
                    raise SamplerLost(f"sampler {self.index} (pid {self.pid}) gave no answer past its deadline: killed")
                if stop.is_set():
                    raise SamplerLost("the service is stopping")
            return self.conn.recv()
        except (EOFError, OSError) as exc:
            raise SamplerLost(f"sampler {self.index} (pid {self.pid}) died: {type(exc).__name__}") from None

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc is None:
            return
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()
        self.proc = self.conn = None

    def kill(self) -> None:
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join()
            self.conn.close()
            self.proc = self.conn = None


class _Lanes:
    """The pool's channel: light queries first, and at most ``heavy_slots`` heavy ones being answered at once
    (so with N >= 2 samplers one is always free for light queries while heavy ones run)."""

    def __init__(self, heavy_slots: int) -> None:
        self.cond = threading.Condition()
        self.light: collections.deque = collections.deque()
        self.heavy: collections.deque = collections.deque()
        self.heavy_slots, self.heavy_running = heavy_slots, 0

    def put(self, item: tuple, front: bool = False) -> None:
        with self.cond:
            lane = self.heavy if item[7] else self.light
            lane.appendleft(item) if front else lane.append(item)
            self.cond.notify_all()

    def take(self, most: int, timeout_s: float) -> tuple[list, bool]:
        """(up to ``most`` light queries, False), else (one heavy query, True) while a heavy slot is free, else
        ([], False) after ``timeout_s``. A heavy take holds its slot until :meth:`heavy_done`."""
        end = time.monotonic() + timeout_s
        with self.cond:
            while True:
                if self.light:
                    return [self.light.popleft() for _ in range(min(most, len(self.light)))], False
                if self.heavy and self.heavy_running < self.heavy_slots:
                    self.heavy_running += 1
                    return [self.heavy.popleft()], True
                left = end - time.monotonic()
                if left <= 0:
                    return [], False
                self.cond.wait(left)

    def heavy_done(self) -> None:
        with self.cond:
            self.heavy_running -= 1
            self.cond.notify_all()

    def waiting(self) -> int:
        with self.cond:
            return len(self.light) + len(self.heavy)


class PriorPool(PriorService):
    """:class:`PriorService`'s queue and admission, with N sampler processes instead of in-process workers.

    ``start()`` spawns the samplers and waits until each is ready (a checkpoint that does not load is one
    ``RuntimeError`` naming it), then ``attach(declare, session)`` declares the queryables as before."""

    COUNTS = PriorService.COUNTS + ("prior/sampler_restarts", "prior/sampler_retried", "prior/sampler_refused",
                                    "prior/samplers_alive", "prior/dropped_expired", "prior/heavy")

    def __init__(self, spec: SamplerSpec, samplers: int, max_batch_queries: int = 64,
                 limits: ServiceLimits | None = None, start_timeout_s: float = 180.0, hang_grace_s: float = 60.0,
                 restart_backoff_s: float = 1.0) -> None:
        limits = limits or ServiceLimits()
        if samplers < 1:
            raise ValueError(f"PriorPool needs samplers >= 1, got {samplers}")
        spec = SamplerSpec(**{**spec.__dict__, "chunk_work": limits.chunk_work, "deadline_s": limits.deadline_s})
        super().__init__(None, workers=0, max_batch_queries=max_batch_queries, limits=limits)
        self.spec, self.hang_grace_s, self.restart_backoff_s = spec, hang_grace_s, restart_backoff_s
        self.samplers = [_Sampler(spec, i, start_timeout_s) for i in range(samplers)]
        self.lanes = _Lanes(heavy_slots=max(1, samplers - 1))
        self.threads = [threading.Thread(target=self._feed, args=(s,), name=f"prior-feeder-{s.index}", daemon=True)
                        for s in self.samplers]

    def start(self) -> None:
        """Spawn every sampler at once and wait for them (RuntimeError naming the first that did not start)."""
        errors: list[str] = []

        def one(sampler):
            try:
                sampler.start()
            except SamplerLost as exc:
                errors.append(str(exc))

        starters = [threading.Thread(target=one, args=(s,)) for s in self.samplers]
        for t in starters:
            t.start()
        for t in starters:
            t.join()
        if errors:
            for s in self.samplers:
                s.stop()
            raise RuntimeError(errors[0])
        self._count(samplers_alive=len(self.samplers))

    def pids(self) -> list[int | None]:
        return [s.pid for s in self.samplers]

    def close(self) -> None:
        """Stop the feeders and samplers; what still waits (or was in a sampler's hands) gets a ``stopping`` reply."""
        super().close()
        for s in self.samplers:
            s.stop()
        left = []
        for lane in (self.lanes.light, self.lanes.heavy):
            while lane:
                left.append(lane.popleft())
        for _, key, query, *_ in left:
            self._reply(query, key, reply_bytes(False, field="stopping", error="the prior service is stopping"))
        self._release(left)
        self._count(queries=len(left), errors=len(left))

    def _restart(self, sampler: _Sampler) -> None:
        """Start ``sampler`` again, backing off (doubling to 30 s) while it fails; returns when it runs or on stop."""
        wait = self.restart_backoff_s
        while not self.stop.is_set():
            try:
                sampler.start()
                self._count(sampler_restarts=1, samplers_alive=1)
                log.warning("sampler %d restarted (pid %d)", sampler.index, sampler.pid)
                return
            except SamplerLost as exc:
                log.error("%s; retrying in %.0f s", exc, wait)
                self.stop.wait(wait)
                wait = min(30.0, 2 * wait)

    def _admit(self, item: tuple) -> None:
        """Onto a lane: ``(arrival, key, query, size, tries, payload bytes, answer-by time, heavy?)``; the work and
        the client's ``timeout_s`` are read from the payload's header (:func:`lsp_core.wire.peek_prior_query`)."""
        arrived, key, query, size = item
        payload = b"" if query.payload is None else query.payload.to_bytes()
        work, timeout_s = wire.peek_prior_query(payload)
        until = arrived + min(self.limits.deadline_s, timeout_s or self.limits.deadline_s)
        self.lanes.put((arrived, key, query, size, 0, payload, until, work > self.limits.heavy_work))

    def _expire(self, items: list, why: str) -> list:
        """Reply ``deadline`` to the items past their answer-by time (not computed); -> the others."""
        now = time.monotonic()
        late = [item for item in items if now > item[6]]
        if not late:
            return items
        for arrived, key, query, *_ in late:
            self._reply(query, key, reply_bytes(False, field="deadline", error=why))
        self._release(late)
        self._count(queries=len(late), deadline=len(late), dropped_expired=len(late))
        return [item for item in items if now <= item[6]]

    def _lost(self, items: list) -> None:
        """The queries a dead sampler held: each back on a lane once, else an error reply (never dropped).
        A query put back keeps its place in the queue budget until it is answered."""
        items = self._expire(items, "its sampler died and the deadline passed before another could answer")
        refused = [item for item in items if item[4]]
        for arrived, key, query, *_ in refused:
            self._reply(query, key, reply_bytes(False, field="sampler", error="the sampler answering this query "
                                                "died, twice (a query that kills samplers is not tried again)"))
        for item in items:
            if not item[4]:
                self.lanes.put((*item[:4], 1, *item[5:]), front=True)
        self._release(refused)
        self._count(queries=len(refused), errors=len(refused), sampler_retried=len(items) - len(refused),
                    sampler_refused=len(refused))

    def _feed(self, sampler: _Sampler) -> None:
        while not self.stop.is_set():
            if not sampler.alive():
                if sampler.proc is not None:                 # it died while idle
                    log.warning("sampler %d (pid %d) died while idle (exit code %s)", sampler.index, sampler.pid,
                                sampler.proc.exitcode)
                    sampler.kill()
                    self._count(samplers_alive=-1)
                self._restart(sampler)
                continue
            items, heavy = self.lanes.take(self.max_batch, 0.2)
            try:
                self._count(heavy=int(heavy))
                items = self._expire(items, "its client stopped waiting (timeout_s) or the deadline passed before a "
                                            "sampler was free: not computed")
                if items:
                    self._ship(sampler, items)
            finally:
                if heavy:
                    self.lanes.heavy_done()
            del items  # a zenoh query is finalised when its last reference goes

    def _ship(self, sampler: _Sampler, items: list) -> None:
        """``items`` answered by ``sampler``, or, when it dies with them, handed to :meth:`_lost`."""
        try:
            batch = [(key, payload, arrived) for arrived, key, _, _, _, payload, _, _ in items]
            outcomes = sampler.ask(batch, max(item[6] for item in items) + self.hang_grace_s, self.stop)
        except SamplerLost as exc:
            if not self.stop.is_set():
                log.warning("%s with %d queries in hand", exc, len(items))
            sampler.kill()
            self._count(samplers_alive=-1)
            self._lost(items)
            return
        except Exception:  # noqa: BLE001 -- a feeder never dies: its queries get error replies
            log.exception("prior feeder: failure outside any query")
            self._count(worker_errors=1)
            outcomes = [("error", reply_bytes(False, field="service", error="internal error"))] * len(items)
        try:
            self._finish(items, outcomes)
        finally:
            self._release(items)
