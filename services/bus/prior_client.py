"""Querying the prior service over Zenoh (``prior/sample``, ``prior/score``; docs/DESIGN.md key table).

Messages follow the bus wire format (msgpack maps with ``schema``; arrays as dtype/shape/bytes via
:mod:`lsp_core.wire`). A query is ``{"schema", "kind": "prior_query", "op", ...}`` with ``op``:

- ``explore``: ``context`` [B,c,D], ``n``, ``horizon``, ``temperature``, ``mixture_temperature`` and optional
  ``context_len`` [B] (real latents at the end of each row, 0: the start token only; absent: all c) ->
  ``latents`` [B,n,h,D] (Sec. 3.1; temperature 0 is the Options continuation, Sec. 3.3)
- ``option``: ``first`` [B,D], ``k`` -> ``latents`` [B,k,D], the first latent then k-1 deterministic ones (Sec. 3.3)
- ``plan``: ``context``, ``n``, ``horizon``, ``temperature``, ``mixture_temperature`` -> ``latents`` [B,n,h,D] and
  ``root_xy`` [B,n,h,2], the VAE-decoded root paths in the character's frame (App. "Planning")
- ``score`` (key ``prior/score``): ``z`` [B,T,D] -> ``log_prob`` [B,T]

Every query may carry ``seed``: the service then answers it on its own with a generator seeded by it, so
the latents are those :class:`~lsp_core.highlevel.integrations.LocalPrior` gives for the same query and seed
(both call :func:`~lsp_core.highlevel.integrations.sample_ragged`).

A reply is ``{"schema", "kind": "prior_reply", "ok": true, ...arrays}`` or ``{"ok": false, "field", "error"}``.
Both are the wire kinds ``prior_query`` / ``prior_reply`` of :mod:`lsp_core.wire`, encoded and validated there
on both sides. ``PriorClient`` checks each reply (wire bounds, shapes against its query) and raises
:class:`PriorQueryError` for an error reply or a malformed one and :class:`~lsp_core.interfaces.PriorUnavailable`
(also importable from :mod:`lsp_core.highlevel.integrations`) when no router or service answers in time, naming the
endpoint and the namespace, so actors can fall back to their policy.

At the client's end this module needs only numpy, msgpack and eclipse-zenoh (it imports :mod:`lsp_core.wire` and
:mod:`lsp_core.interfaces`, never torch; ``tests/unit/test_prior_client_deps.py`` checks it).
"""
from __future__ import annotations

import json

import numpy as np

from lsp_core import wire
from lsp_core.interfaces import PriorUnavailable    # not lsp_core.highlevel: this module imports without torch

def _reply_shapes(query: dict) -> dict[str, tuple]:
    """The arrays (name -> shape) a valid reply to ``query`` (the fields :meth:`PriorClient._ask` sent) holds."""
    op = query["op"]
    if op == "score":
        return {"log_prob": query["z"].shape[:2]}
    if op == "option":
        b, d = query["first"].shape
        return {"latents": (b, query["k"], d)}
    b, _, d = query["context"].shape
    out = {"latents": (b, query["n"], query["horizon"], d)}
    if op == "plan":
        out["root_xy"] = (b, query["n"], query["horizon"], 2)
    return out


class PriorQueryError(ValueError):
    """The service refused a query; ``field`` names what was wrong."""

    def __init__(self, field: str, error: str) -> None:
        super().__init__(f"prior service refused the query: field '{field}': {error}")
        self.field = field


class PriorClient:
    """``PriorClient(connect=ENDPOINT, run=NAME)``: explore / option / plan / score -> numpy arrays.

    A query carries a seed when the call passes one or the client was made with ``seed`` (then each query
    takes the next of seed + 1, seed + 2, ...): the service answers it alone, reproducibly. Unseeded queries
    share the service's batches (throughput) and its random stream.

    Also a prior source for :mod:`lsp_core.highlevel.integrations` (``sample(context, horizon, ...)``).
    ``zenoh_config`` is a Zenoh json5 file (TLS, user/password: deploy/README.md) applied before the endpoints.
    """

    def __init__(self, connect: str | list[str] = "tcp/127.0.0.1:7447", run: str = "default", timeout_s: float = 5.0,
                 session=None, open_timeout_s: float | None = None, seed: int | None = None,
                 zenoh_config: str | None = None) -> None:
        """``timeout_s`` bounds each query and, unless ``open_timeout_s`` is given, the wait for a router."""
        import time

        import zenoh

        self.timeout_s = timeout_s
        self.run = run
        self.connect = [connect] if isinstance(connect, str) else list(connect)
        open_timeout_s = timeout_s if open_timeout_s is None else open_timeout_s
        self._own = session is None
        if session is None:
            zc = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()   # TLS, identity
            zc.insert_json5("mode", json.dumps("client"))
            zc.insert_json5("scouting/multicast/enabled", "false")
            zc.insert_json5("connect/endpoints", json.dumps(self.connect))
            zc.insert_json5("namespace", json.dumps(run))
            deadline = time.monotonic() + open_timeout_s
            while session is None:
                try:
                    session = zenoh.open(zc)
                except zenoh.ZError:  # the router may not be up yet
                    if time.monotonic() >= deadline:
                        raise PriorUnavailable(f"no router at {self._where()} after {open_timeout_s:g}s (is `lsp up` "
                                               "or `lsp router` running there? check --connect)") from None
                    time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        self.session = session
        self._seed = None if seed is None else int(seed) % (2**62)   # None: queries unseeded unless a call seeds one

    def _where(self) -> str:
        return ", ".join(self.connect)

    def close(self) -> None:
        if self._own and self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> "PriorClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ask(self, key: str, **fields) -> dict:
        if self._seed is not None and "seed" not in fields:     # a seeded client: seed, seed + 1, ... per query
            self._seed = (self._seed + 1) % (2**62)
            fields["seed"] = int(self._seed)
        fields.setdefault("timeout_s", min(float(self.timeout_s), wire.MAX_QUERY_TIMEOUT_S))  # past it: not computed
        payload = wire.encode("prior_query", **fields)
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                return self._parse(reply.ok.payload.to_bytes(), fields)
        except PriorQueryError:
            raise
        except Exception as exc:  # a closed or broken session reads as "unavailable"
            raise PriorUnavailable(f"prior query on {key} (namespace {self.run!r}, router {self._where()}) failed: "
                                   f"{type(exc).__name__}: {exc}") from None
        raise PriorUnavailable(f"no prior service answered on {key} in namespace {self.run!r} at {self._where()} within "
                               f"{self.timeout_s:g}s (is `lsp serve prior --namespace {self.run}` running there?)")

    @staticmethod
    def _parse(data: bytes, query: dict) -> dict:
        try:
            msg = wire.decode(data, expect="prior_reply")
        except wire.WireError as exc:            # a buggy or forged reply is refused, never handed on
            raise PriorQueryError(f"reply.{exc.field}", exc.reason) from None
        if not msg["ok"]:
            raise PriorQueryError(msg["field"], msg["error"])
        for name, shape in _reply_shapes(query).items():
            if name not in msg or msg[name].shape != shape:
                got = msg[name].shape if name in msg else "nothing"
                raise PriorQueryError(f"reply.{name}", f"shape {got}, the query asks for {shape}")
        return {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in msg.items()}

    def explore(self, context, n: int = 1, horizon: int = 5, temperature: float = 1.0, mixture_temperature: float = 1.0,
                lengths=None, seed: int | None = None) -> np.ndarray:
        """Sequences continuing each context: [B,c,D] (``lengths`` [B]: real latents per row) -> [B,n,horizon,D]."""
        fields = {"context": np.asarray(context, np.float32), "n": int(n), "horizon": int(horizon),
                  "temperature": float(temperature), "mixture_temperature": float(mixture_temperature)}
        if lengths is not None:
            fields["context_len"] = np.asarray(lengths, np.int64)
        if seed is not None:
            fields["seed"] = int(seed)
        return self._ask("prior/sample", op="explore", **fields)["latents"]

    def option(self, first, k: int = 2) -> np.ndarray:
        """The first latents [B,D] continued deterministically: -> [B,k,D]."""
        return self._ask("prior/sample", op="option", first=np.asarray(first, np.float32), k=int(k))["latents"]

    def plan(self, context, n: int = 1024, horizon: int = 64, temperature: float = 3.0,
             mixture_temperature: float = 9.0) -> tuple[np.ndarray, np.ndarray]:
        """Candidate sequences and their decoded root paths: -> ([B,n,h,D], [B,n,h,2])."""
        reply = self._ask("prior/sample", op="plan", context=np.asarray(context, np.float32), n=int(n), horizon=int(horizon),
                          temperature=float(temperature), mixture_temperature=float(mixture_temperature))
        return reply["latents"], reply["root_xy"]

    def score(self, z) -> np.ndarray:
        """log pi_0(z_t | z_<t) of sequences [B,T,D] -> [B,T]."""
        return self._ask("prior/score", op="score", z=np.asarray(z, np.float32))["log_prob"]

    def sample(self, context, horizon: int, temperature: float = 1.0, mixture_temperature: float = 1.0,
               lengths=None, seed: int | None = None) -> np.ndarray:
        """Prior-source interface (:class:`lsp_core.interfaces.PriorSource`): the whole context [B,c,D] with its
        ``lengths``, both temperatures and the seed (see the class docstring) -> [B,horizon,D]."""
        return self.explore(context, 1, horizon, temperature, mixture_temperature, lengths, seed)[:, 0]
