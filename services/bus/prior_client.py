"""Querying the prior service over Zenoh (``prior/sample``, ``prior/score``; DESIGN.md key table).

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

A reply is ``{"schema", "kind": "prior_reply", "ok": true, ...arrays}`` or ``{"ok": false, "field", "error"}``;
:func:`decode_query` raises :class:`~lsp_core.wire.WireError` naming the field. ``PriorClient`` raises
:class:`PriorQueryError` for an error reply and :class:`~lsp_core.highlevel.integrations.PriorUnavailable`
when no service answers in time, so actors can fall back to their policy.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import msgpack
import numpy as np

from lsp_core import wire
from lsp_core.highlevel.integrations import PriorUnavailable

MAX_QUERY_BYTES = 64 << 20


@dataclass(frozen=True)
class QueryLimits:
    """What the service refuses as absurd (issue 6: oversized queries get an error reply)."""

    latent_dim: int = 32
    max_batch: int = 4096
    max_sequences: int = 4096  # n
    max_horizon: int = 1024
    max_latents: int = 1 << 21  # B * n * horizon (a paper-sized plan query is 1 << 16): caps work per query
    max_context: int = 1024


def pack_array(array: np.ndarray) -> dict:
    return wire._pack_array(np.asarray(array))


def encode_msg(kind: str, **fields) -> bytes:
    out = {"schema": wire.SCHEMA_VERSION, "kind": kind}
    for key, value in fields.items():
        out[key] = pack_array(value) if isinstance(value, np.ndarray) else value
    return msgpack.packb(out, use_bin_type=True)


def _int(msg: dict, name: str, low: int, high: int) -> int:
    value = msg.get(name)
    if not isinstance(value, int) or isinstance(value, bool):
        raise wire.WireError(name, f"expected an integer, got {type(value).__name__}")
    if not low <= value <= high:
        raise wire.WireError(name, f"{value} is outside [{low}, {high}]")
    return value


def _float(msg: dict, name: str, default: float, high: float = 100.0) -> float:
    value = msg.get(name, default)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value) or not 0 <= value <= high:
        raise wire.WireError(name, f"expected a finite number in [0, {high}], got {value!r}")
    return float(value)


def _latents(msg: dict, name: str, ndim: int, limits: QueryLimits, allow_empty_time: bool = False) -> np.ndarray:
    if name not in msg:
        raise wire.WireError(name, "missing")
    arr = wire._unpack_array(name, msg[name], wire.Array(("float32",), ndim))
    if arr.shape[-1] != limits.latent_dim:
        raise wire.WireError(name, f"latent size {arr.shape[-1]}, the prior's latents have {limits.latent_dim}")
    if arr.shape[0] < 1 or arr.shape[0] > limits.max_batch:
        raise wire.WireError(name, f"batch {arr.shape[0]} is outside [1, {limits.max_batch}]")
    if ndim == 3 and (arr.shape[1] > limits.max_context or (arr.shape[1] == 0 and not allow_empty_time)):
        low = 0 if allow_empty_time else 1
        raise wire.WireError(name, f"time length {arr.shape[1]} is outside [{low}, {limits.max_context}]")
    if not np.isfinite(arr).all():
        raise wire.WireError(name, "contains NaN or infinite values")
    if np.abs(arr).max(initial=0.0) > 1.0:
        raise wire.WireError(name, "latents must lie in [-1, 1] (tanh-squashed)")
    return arr


def _context_len(msg: dict, shape: tuple) -> np.ndarray | None:
    """Optional ``context_len`` [B] ints in [0, c]: how many of each context row's last latents are real."""
    if "context_len" not in msg:
        return None
    lengths = wire._unpack_array("context_len", msg["context_len"], wire.Array(("int32", "int64"), 1))
    if lengths.shape != (shape[0],):
        raise wire.WireError("context_len", f"shape {lengths.shape}, expected ({shape[0]},) (one per context row)")
    if lengths.size and (lengths.min() < 0 or lengths.max() > shape[1]):
        raise wire.WireError("context_len", f"values must lie in [0, {shape[1]}] (the context's time length)")
    return lengths.astype(np.int64)


def decode_query(data: bytes, limits: QueryLimits) -> dict:
    """Validate a prior query; returns {op, ...typed fields}. Raises WireError naming the bad field."""
    if len(data) > MAX_QUERY_BYTES:
        raise wire.WireError("size", f"{len(data)} bytes exceeds the cap of {MAX_QUERY_BYTES}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_bin_len=MAX_QUERY_BYTES)
    except Exception as exc:
        raise wire.WireError("msgpack", f"not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise wire.WireError("msgpack", "top level is not a map")
    if msg.get("schema") != wire.SCHEMA_VERSION:
        raise wire.WireError("schema", f"schema version {msg.get('schema')!r}, this service speaks {wire.SCHEMA_VERSION}")
    if msg.get("kind") != "prior_query":
        raise wire.WireError("kind", f"got kind {msg.get('kind')!r}, expected 'prior_query'")
    op = msg.get("op")
    if op not in ("explore", "option", "plan", "score"):
        raise wire.WireError("op", f"unknown op {op!r}; expected explore, option, plan or score")
    out = {"op": op, "seed": _int(msg, "seed", 0, 2**62) if "seed" in msg else None}
    if op == "score":
        out["z"] = _latents(msg, "z", 3, limits)
        return out
    if op == "option":
        out["first"] = _latents(msg, "first", 2, limits)
        out["k"] = _int(msg, "k", 1, limits.max_horizon)
        return out
    out["context"] = _latents(msg, "context", 3, limits, allow_empty_time=True)
    out["context_len"] = _context_len(msg, out["context"].shape)
    out["n"] = _int(msg, "n", 1, limits.max_sequences)
    out["horizon"] = _int(msg, "horizon", 1, limits.max_horizon)
    out["temperature"] = _float(msg, "temperature", 1.0)
    out["mixture_temperature"] = _float(msg, "mixture_temperature", 1.0)
    total = out["context"].shape[0] * out["n"] * out["horizon"]
    if total > limits.max_latents:
        raise wire.WireError("n", f"B x n x horizon = {total} latents exceeds the cap of {limits.max_latents}")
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
    """

    def __init__(self, connect: str | list[str] = "tcp/127.0.0.1:7447", run: str = "default", timeout_s: float = 5.0,
                 session=None, open_timeout_s: float = 30.0, seed: int | None = None) -> None:
        import time

        import zenoh

        self.timeout_s = timeout_s
        self._own = session is None
        if session is None:
            zc = zenoh.Config()
            zc.insert_json5("mode", json.dumps("client"))
            zc.insert_json5("scouting/multicast/enabled", "false")
            zc.insert_json5("connect/endpoints", json.dumps([connect] if isinstance(connect, str) else list(connect)))
            zc.insert_json5("namespace", json.dumps(run))
            deadline = time.monotonic() + open_timeout_s
            while session is None:
                try:
                    session = zenoh.open(zc)
                except zenoh.ZError as exc:  # the router may not be up yet
                    if time.monotonic() > deadline:
                        raise PriorUnavailable(f"no Zenoh router at {connect} within {open_timeout_s}s: {exc}") from None
                    time.sleep(0.2)
        self.session = session
        self._seed = None if seed is None else int(seed) % (2**62)   # None: queries unseeded unless a call seeds one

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
        payload = encode_msg("prior_query", **fields)
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                return self._parse(reply.ok.payload.to_bytes())
        except PriorQueryError:
            raise
        except Exception as exc:  # a closed or broken session reads as "unavailable"
            raise PriorUnavailable(f"prior query on {key} failed: {type(exc).__name__}: {exc}") from None
        raise PriorUnavailable(f"no prior service answered on {key} within {self.timeout_s}s")

    @staticmethod
    def _parse(data: bytes) -> dict:
        msg = msgpack.unpackb(data, raw=False)
        if not msg.get("ok"):
            raise PriorQueryError(msg.get("field", "?"), msg.get("error", "unknown error"))
        return {k: wire._unpack_array(k, v, None).copy() if isinstance(v, dict) else v for k, v in msg.items()}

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
