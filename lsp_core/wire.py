"""The bus message schema (docs/DESIGN.md "Wire format").

Every message is a msgpack map ``{"schema": SCHEMA_VERSION, "kind": <kind>, ...fields}``.
numpy arrays travel as ``{"dtype", "shape", "data"}`` with raw little-endian bytes; there is
no pickle anywhere, weights included. :func:`decode` is the single entry point for bytes
coming off the bus: it checks the size cap, schema version, kind, keys, types, dtypes and
shapes, and raises :class:`WireError` naming the offending field.

Kinds:
- ``unroll``: one actor's unroll of T steps for B envs (V-MPO, paper App. C.3), carrying the
  policy version that produced it. Arrays: ``obs_policy`` [T+1, B, Dp], ``obs_value_extra``
  [T+1, B, De] (inputs only the value sees; its input is [obs_policy, obs_value_extra]),
  ``actions`` [T, B, A], ``rewards`` [T, B, K] (one column per reward term),
  ``terminated`` / ``truncated`` [T, B] bool; ``reward_names`` (K strings);
  ``episode_lengths`` / ``episode_returns`` (episodes that finished during the unroll).
  Optional, all three together: the true final observations of the truncated steps (V-MPO bootstraps a
  time limit from V(final obs), not from the next episode's first obs): ``final_index`` [M, 2] int32 (t, b)
  of every truncated step, ``final_obs_policy`` [M, Dp], ``final_obs_value_extra`` [M, De] float32.
- ``transitions``: N off-policy transitions of one actor (high-level SAC, paper App. C.4):
  ``obs`` / ``next_obs`` [N, O] (``next_obs`` is the observation at the episode end for envs that
  ended), ``actions`` [N, A], ``rewards`` [N], ``terminated`` [N] bool (no bootstrap), the policy
  version that acted, ``episode_lengths`` / ``episode_returns`` (episodes finished in the batch).
  Optional (same schema version: a message without them is the plain one-step kind above):
  ``step_index`` [N] int32 (i, the step inside the option, Sec. 3.3), ``discount`` [N] float32 in
  (0, 1] (gamma^(k-i); ``rewards`` is then the discounted sum to the option's end) and ``context``
  [N, c, A] float32 (the last c executed latents before ``obs``, for Regularize, Sec. 3.2) with
  ``context_len`` [N] int32 in [0, c] (how many of them are real: 0 right after a reset, when the
  prior sees only its start token; absent: all c).
- ``weights``: policy parameters (``params``: name -> array), ``version``, ``arch`` (a flat map
  of ints/floats/strings that rebuilds the network); optional ``schedule`` (a flat map: the learner's
  schedule state that actors follow, e.g. high-level SAC's ``samples``, ``gamma``, ``option_length``,
  ``prior_context``, ``samples_budget``; see services/learner/sac.py).
- ``metrics``: ``role`` (one of :data:`METRIC_ROLES`), ``id`` (a plain name, :data:`NAME_PATTERN`), ``values``: at
  most :data:`MAX_METRIC_VALUES` entries, keys plain metric names (:data:`METRIC_KEY_PATTERN`), values numbers
  only (no strings, no bools), finite, |x| <= 2**53; rates (``*_per_s``) in [0, :data:`METRIC_RATE_MAX`] (physical
  ceilings: ``env_steps_per_s`` 1e6, ``updates_per_s`` and ``unrolls_per_s`` 1e5, ``prior/queries_per_s`` 1e7,
  others 1e9), ``policy_version`` a count. A receiver takes role and id from the key (``metrics/<role>/<id>``) and
  refuses a message whose body names another.
- ``prior_query``: one query to the prior service, ``op`` plus the op's fields (:data:`PRIOR_OPS`), optional
  ``seed`` and ``timeout_s`` (how long the client waits: the service drops the query, uncomputed, past it).
  ``explore`` / ``plan``: ``context`` [B,c,D] (c may be 0), optional ``context_len`` [B] in [0, c],
  ``n``, ``horizon``, ``temperature``, ``mixture_temperature``; ``option``: ``first`` [B,D], ``k``; ``score``:
  ``z`` [B,T,D]. Latents lie in [-1, 1] (tanh-squashed). :class:`QueryLimits` bounds every size and the work
  of one query (see its docstring).
- ``prior_reply``: ``ok`` true with the op's arrays (``latents``, ``root_xy``, ``log_prob``), or ``ok`` false with
  ``field`` and ``error`` strings.

Value bounds (:data:`BOUNDS`, checked on decode; a learner re-checks with :func:`check_bounds`): beyond being
finite, every float field of an unroll or transitions batch has a magnitude cap, so that a well-formed message
cannot overflow float32 arithmetic in a learner (squares, sums over a batch, n-step returns):
observations (``obs_policy``, ``obs_value_extra``, ``obs``, ``next_obs``) |x| <= 1e5; V-MPO actions (Gaussian
samples before the env's clip) |a| <= 1e3; SAC actions and ``context`` (latents, tanh) |a| <= 1; rewards
|r| <= 1e5; ``episode_returns`` |R| <= 1e9 and ``episode_lengths`` in [0, 1e9]; ids, versions and ``seq`` in
[0, 2**53]. Prior replies: latents in [-1, 1], ``root_xy`` |x| <= 1e5, ``log_prob`` |l| <= 1e6.
Array sizes are computed with Python integers (no int64 wrap-around), and every failure while decoding,
whatever raised it, comes out as a :class:`WireError`.

Schema rule: a field is added without a version bump only as an *optional* field (:data:`OPTIONAL`)
that old decoders never see from old senders and new decoders validate when present; changing or
removing a field bumps :data:`SCHEMA_VERSION`.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_BYTES = {"unroll": 16 << 20, "transitions": 16 << 20, "weights": 512 << 20, "metrics": 64 << 10,
             "prior_query": 8 << 20, "prior_reply": 64 << 20}
MAX_NDIM = 8                      # no message needs more dimensions
MAX_INT = 2 ** 53                 # ids, versions, counters: exact in a float64 and far beyond any real run
OBS_BOUND, REWARD_BOUND, VMPO_ACTION_BOUND, LATENT_BOUND = 1e5, 1e5, 1e3, 1.0
RETURN_BOUND, LOG_PROB_BOUND = 1e9, 1e6
# |value| caps per float field (see the module docstring); a field absent from a kind is not checked there
BOUNDS: dict[str, dict[str, float]] = {
    "unroll": {"obs_policy": OBS_BOUND, "obs_value_extra": OBS_BOUND, "actions": VMPO_ACTION_BOUND,
               "rewards": REWARD_BOUND, "final_obs_policy": OBS_BOUND, "final_obs_value_extra": OBS_BOUND},
    "transitions": {"obs": OBS_BOUND, "next_obs": OBS_BOUND, "actions": LATENT_BOUND, "rewards": REWARD_BOUND,
                    "context": LATENT_BOUND},
    "prior_reply": {"latents": LATENT_BOUND, "root_xy": OBS_BOUND, "log_prob": LOG_PROB_BOUND},
}
_ALLOWED_DTYPES = {"float32", "float64", "int32", "int64", "uint8", "bool"}


class WireError(ValueError):
    """A message that is not a valid message of our schema; ``field`` names what was wrong."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"bad message field '{field}': {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class Array:
    """Field spec for a numpy array: allowed dtypes and number of dimensions (-1: checked by the caller)."""
    dtypes: tuple[str, ...]
    ndim: int


def _scalar(kind: type | tuple) -> Callable[[str, Any], Any]:
    def check(name: str, value: Any) -> Any:
        if isinstance(value, bool) and kind is not bool or not isinstance(value, kind):
            raise WireError(name, f"expected {getattr(kind, '__name__', kind)}, got {type(value).__name__}")
        return value
    return check


def _count(name: str, value: Any) -> int:
    """An id, version or sequence number: an integer in [0, MAX_INT]."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(name, f"expected int, got {type(value).__name__}")
    if not 0 <= value <= MAX_INT:
        raise WireError(name, f"{value} is outside [0, 2**53]")
    return value


def _flat_map(name: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise WireError(name, f"expected a map, got {type(value).__name__}")
    for key, item in value.items():
        if not isinstance(key, str):
            raise WireError(name, "map keys must be strings")
        if isinstance(item, bool) or not isinstance(item, (int, float, str)):
            raise WireError(f"{name}.{key}", f"expected a number or string, got {type(item).__name__}")
        if isinstance(item, float) and not math.isfinite(item):
            raise WireError(f"{name}.{key}", f"{item} is not finite")
    return value


def _str_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise WireError(name, "expected a list of strings")
    return value


def _int_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise WireError(name, "expected a list of integers")
    if not all(0 <= v <= RETURN_BOUND for v in value):
        raise WireError(name, f"entries must lie in [0, {RETURN_BOUND:g}]")
    return value


def _float_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise WireError(name, "expected a list of numbers")
    if not all(math.isfinite(v) and abs(v) <= RETURN_BOUND for v in value):
        raise WireError(name, f"entries must be finite with |x| <= {RETURN_BOUND:g}")
    return value


METRIC_ROLES = ("actor", "learner", "prior", "router", "status", "launcher")
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")          # ids: one plain key segment, <= 64 chars
METRIC_KEY_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./:-]{0,95}")   # e.g. loss/policy, prior/queries_per_s
MAX_METRIC_VALUES = 256
METRIC_RATE_MAX = {"env_steps_per_s": 1e6, "updates_per_s": 1e5, "unrolls_per_s": 1e5, "prior/queries_per_s": 1e7}
DEFAULT_RATE_MAX = 1e9


def _metric_role(name: str, value: Any) -> str:
    if value not in METRIC_ROLES:
        raise WireError(name, f"{str(value)[:32]!r} is not a role; expected one of {list(METRIC_ROLES)}")
    return value


def _plain_name(name: str, value: Any) -> str:
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        raise WireError(name, f"{str(value)[:32]!r} is not a plain name ({NAME_PATTERN.pattern})")
    return value


def _metric_values(name: str, value: Any) -> dict:
    """The ``values`` of a metrics message: bounded, numbers only, rates within their physical ceilings."""
    if not isinstance(value, dict):
        raise WireError(name, f"expected a map, got {type(value).__name__}")
    if len(value) > MAX_METRIC_VALUES:
        raise WireError(name, f"{len(value)} entries; at most {MAX_METRIC_VALUES}")
    for key, item in value.items():
        if not isinstance(key, str) or not METRIC_KEY_PATTERN.fullmatch(key):
            raise WireError(name, f"key {str(key)[:32]!r} is not a metric name ({METRIC_KEY_PATTERN.pattern})")
        field = f"{name}.{key}"
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise WireError(field, f"expected a number, got {type(item).__name__}")
        if not (math.isfinite(item) and abs(item) <= MAX_INT):
            raise WireError(field, f"{item:g} is not a finite number with |x| <= 2**53")
        if key.endswith("_per_s") and not 0 <= item <= METRIC_RATE_MAX.get(key, DEFAULT_RATE_MAX):
            raise WireError(field, f"{item:g} is outside [0, {METRIC_RATE_MAX.get(key, DEFAULT_RATE_MAX):g}]")
        if key == "policy_version":
            _count(field, item)
    return value


def sendable_metrics(values: dict) -> dict:
    """The entries of ``values`` that a metrics message may carry (:func:`_metric_values`): numbers (numpy scalars
    converted), finite, in bounds, under plain names; the rest (strings, lists, a NaN loss) are left out, so one
    odd value never costs the whole message."""
    out = {}
    for key, item in values.items():
        if isinstance(item, (np.integer, np.floating)):
            item = item.item()
        try:
            _metric_values("values", {key: item})
        except WireError:
            continue
        out[key] = item
        if len(out) == MAX_METRIC_VALUES:
            break
    return out


_F32 = Array(("float32",), 3)
_BOOL2 = Array(("bool",), 2)
_F32_2, _F32_1, _BOOL1 = Array(("float32",), 2), Array(("float32",), 1), Array(("bool",), 1)
FIELDS: dict[str, dict[str, Any]] = {
    "unroll": {"actor_id": _count, "policy_version": _count, "seq": _count,
               "obs_policy": _F32, "obs_value_extra": _F32, "actions": _F32, "rewards": _F32,
               "terminated": _BOOL2, "truncated": _BOOL2, "reward_names": _str_list,
               "episode_lengths": _int_list, "episode_returns": _float_list},
    "transitions": {"actor_id": _count, "policy_version": _count, "seq": _count,
                    "obs": _F32_2, "actions": _F32_2, "rewards": _F32_1, "next_obs": _F32_2, "terminated": _BOOL1,
                    "episode_lengths": _int_list, "episode_returns": _float_list},
    "weights": {"policy": _scalar(str), "version": _count, "arch": _flat_map, "params": dict},
    "metrics": {"role": _metric_role, "id": _plain_name, "values": _metric_values},
}
# Optional fields per kind (additive extensions, validated when present; see the schema rule above).
OPTIONAL: dict[str, dict[str, Any]] = {
    "unroll": {"final_index": Array(("int32",), 2), "final_obs_policy": _F32_2, "final_obs_value_extra": _F32_2},
    "transitions": {"step_index": Array(("int32",), 1), "discount": _F32_1, "context": _F32,
                    "context_len": Array(("int32",), 1)},
    # incarnation: one id per learner process; learner_id: the run's learner identity (runs/<name>/learner_id),
    # see services.bus.session.replaces; schedule: see the docstring
    "weights": {"incarnation": _scalar(str), "learner_id": _scalar(str), "schedule": _flat_map},
}


def _pack_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    if array.dtype.name not in _ALLOWED_DTYPES:
        raise WireError("array", f"dtype {array.dtype} is not allowed on the bus")
    if array.dtype.byteorder == ">":
        array = array.astype(array.dtype.newbyteorder("<"))
    return {"dtype": array.dtype.name, "shape": list(array.shape), "data": array.tobytes()}


def _unpack_array(name: str, value: Any, spec: Array | None) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise WireError(name, "expected an array map with keys dtype, shape, data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in _ALLOWED_DTYPES or (spec is not None and dtype not in spec.dtypes):
        allowed = spec.dtypes if spec is not None else sorted(_ALLOWED_DTYPES)
        raise WireError(name, f"dtype {dtype!r} not in {list(allowed)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise WireError(name, f"shape {shape!r} is not a list of non-negative integers")
    if len(shape) > MAX_NDIM:
        raise WireError(name, f"{len(shape)} dimensions; at most {MAX_NDIM} travel on the bus")
    if spec is not None and spec.ndim >= 0 and len(shape) != spec.ndim:
        raise WireError(name, f"expected {spec.ndim} dimensions, got shape {shape}")
    if not isinstance(data, bytes):
        raise WireError(name, "data is not raw bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize      # Python ints: [2**32, 2**32] does not wrap to 0
    if len(data) != expected:
        raise WireError(name, f"{len(data)} data bytes for shape {shape} {dtype} (expected {expected})")
    try:
        return np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)
    except (ValueError, TypeError, OverflowError) as exc:   # e.g. more dimensions than numpy allows
        raise WireError(name, f"cannot view {len(data)} bytes as shape {shape}: {exc}") from None


@dataclass(frozen=True)
class QueryLimits:
    """What the prior service refuses as absurd: sizes per field and the work of one query.

    The work of a query is the number of latents the prior runs over: B x n x (c + horizon) for explore and
    plan (the context is repeated for each of the n sequences), B x k for option, B x T for score; a
    paper-sized plan query (n 1024, horizon 64, App. "Planning") is 1024 x (c + 64), about 2**17 for c <= 64.
    """

    latent_dim: int = 32
    max_batch: int = 4096
    max_sequences: int = 4096  # n
    max_horizon: int = 1024    # horizon, k
    max_context: int = 1024    # c, T
    max_work: int = 1 << 18    # latents per query, every op (see above)


_LATENT2, _LATENT3 = Array(("float32",), 2), Array(("float32",), 3)
# op -> {field: required?}; the values are checked by _decode_prior_query
PRIOR_OPS: dict[str, dict[str, bool]] = {
    "explore": {"context": True, "n": True, "horizon": True, "temperature": False, "mixture_temperature": False,
                "context_len": False},
    "plan": {"context": True, "n": True, "horizon": True, "temperature": False, "mixture_temperature": False,
             "context_len": False},
    "option": {"first": True, "k": True},
    "score": {"z": True},
}
PRIOR_REPLY_ARRAYS = ("latents", "root_xy", "log_prob")
_REPLY_SPECS = {"latents": Array(("float32",), -1), "root_xy": Array(("float32",), 4), "log_prob": _F32_2}


def _encode_prior(kind: str, fields: dict) -> None:
    """Field-set checks of the prior kinds (the values are checked by the receiver's :func:`decode`)."""
    if kind == "prior_query":
        op = fields.get("op")
        if op not in PRIOR_OPS:
            raise WireError("op", f"unknown op {op!r}; expected one of {sorted(PRIOR_OPS)}")
        allowed = {**PRIOR_OPS[op], "op": True, "seed": False, "timeout_s": False}
    else:
        ok = fields.get("ok")
        allowed = ({"ok": True, **{k: False for k in PRIOR_REPLY_ARRAYS}} if ok is True
                   else {"ok": True, "field": True, "error": True})
    missing = sorted(k for k, required in allowed.items() if required and k not in fields)
    extra = sorted(set(fields) - set(allowed))
    if missing or extra:
        raise WireError((missing or extra)[0], "missing" if missing else "not part of this message kind")


def encode(kind: str, **fields: Any) -> bytes:
    """Pack a message of ``kind``; arrays (also inside ``params``) become dtype/shape/bytes maps."""
    if kind in ("prior_query", "prior_reply"):
        _encode_prior(kind, fields)
    elif kind not in FIELDS:
        raise WireError("kind", f"unknown kind {kind!r}")
    else:
        missing = set(FIELDS[kind]) - set(fields)
        extra = set(fields) - set(FIELDS[kind]) - set(OPTIONAL.get(kind, {}))
        if missing or extra:
            name = sorted(missing or extra)[0]
            raise WireError(name, "missing" if missing else "not part of this message kind")
    packed: dict[str, Any] = {"schema": SCHEMA_VERSION, "kind": kind}
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            value = _pack_array(value)
        elif name == "params":
            value = {key: _pack_array(np.asarray(arr)) for key, arr in value.items()}
        elif isinstance(value, (np.integer, np.floating)):
            value = value.item()
        packed[name] = value
    return msgpack.packb(packed, use_bin_type=True)


KINDS = (*FIELDS, "prior_query", "prior_reply")


def decode(data: bytes | bytearray | memoryview, expect: str | None = None, max_bytes: int | None = None,
           limits: QueryLimits | None = None) -> dict:
    """Validate and unpack one bus message; raises :class:`WireError` naming the bad field.

    ``expect`` is the kind the caller accepts; ``max_bytes`` overrides the kind's size cap; ``limits`` are the
    prior service's :class:`QueryLimits` for ``prior_query`` (default: ``QueryLimits()``).
    Arrays come back as read-only numpy views on the message bytes. Whatever goes wrong inside (a corrupt
    map, an absurd shape), the caller sees a :class:`WireError` and nothing else.
    """
    try:
        return _decode(data, expect, max_bytes, limits)
    except WireError:
        raise
    except Exception as exc:  # any other failure on hostile bytes is still a bad message, never a crash
        raise WireError("message", f"undecodable ({type(exc).__name__}: {exc})") from None


def _decode(data, expect: str | None, max_bytes: int | None, limits: QueryLimits | None) -> dict:
    size = len(data)
    cap = max_bytes if max_bytes is not None else (MAX_BYTES[expect] if expect in MAX_BYTES else max(MAX_BYTES.values()))
    if size > cap:
        raise WireError("size", f"{size} bytes exceeds the cap of {cap}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_bin_len=cap, max_str_len=1 << 20)
    except Exception as exc:  # msgpack raises several unrelated types for corrupt input
        raise WireError("msgpack", f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, dict):
        raise WireError("msgpack", "top level is not a map")
    if msg.get("schema") != SCHEMA_VERSION:
        raise WireError("schema", f"schema version {msg.get('schema')!r}, this build speaks {SCHEMA_VERSION}")
    kind = msg.get("kind")
    if kind not in KINDS or (expect is not None and kind != expect):
        raise WireError("kind", f"got kind {kind!r}, expected {expect or sorted(KINDS)!r}")
    if max_bytes is None and size > MAX_BYTES[kind]:
        raise WireError("size", f"{size} bytes exceeds the {kind} cap of {MAX_BYTES[kind]}")
    if kind == "prior_query":
        return _decode_prior_query(msg, limits or QueryLimits())
    if kind == "prior_reply":
        return _decode_prior_reply(msg)
    out = _decode_fields(kind, msg)
    if kind == "unroll":
        _check_unroll_shapes(out)
    elif kind == "transitions":
        _check_transition_shapes(out)
    check_bounds(out)
    return out


def check_bounds(msg: dict) -> None:
    """Raise :class:`WireError` when a float field of a decoded message exceeds its :data:`BOUNDS` (or is not
    finite). :func:`decode` calls it; a learner calls it again on what it trains on (defence in depth)."""
    for name, bound in BOUNDS.get(msg.get("kind"), {}).items():
        arr = msg.get(name)
        if arr is None or not isinstance(arr, np.ndarray) or arr.size == 0:
            continue
        if not np.isfinite(arr).all():
            raise WireError(name, "holds NaN or inf")
        peak = float(np.abs(arr).max())
        if peak > bound:
            raise WireError(name, f"|value| up to {peak:.3g} exceeds the bound {bound:g}")


def _decode_fields(kind: str, msg: dict) -> dict:
    spec, optional = FIELDS[kind], OPTIONAL.get(kind, {})
    keys = set(msg) - {"schema", "kind"}
    missing, unexpected = set(spec) - keys, keys - set(spec) - set(optional)
    if missing or unexpected:
        name = sorted(missing or unexpected)[0]
        raise WireError(name, "missing" if name in spec else "unexpected field")
    out: dict[str, Any] = {"kind": kind}
    for name, check in {**spec, **{k: v for k, v in optional.items() if k in keys}}.items():
        value = msg[name]
        if isinstance(check, Array):
            out[name] = _unpack_array(name, value, check)
        elif name == "params":
            if not isinstance(value, dict) or not value:
                raise WireError(name, "expected a non-empty map of arrays")
            out[name] = {key: _unpack_array(f"params.{key}", arr, None) for key, arr in value.items()}
        else:
            out[name] = check(name, value)
    return out


def _bounded_int(msg: dict, name: str, low: int, high: int) -> int:
    value = msg.get(name)
    if not isinstance(value, int) or isinstance(value, bool):
        raise WireError(name, f"expected an integer, got {type(value).__name__}")
    if not low <= value <= high:
        raise WireError(name, f"{value} is outside [{low}, {high}]")
    return value


def _bounded_float(msg: dict, name: str, default: float, high: float = 100.0) -> float:
    value = msg.get(name, default)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or not 0 <= value <= high:
        raise WireError(name, f"expected a finite number in [0, {high}], got {value!r}")
    return float(value)


def _latents(msg: dict, name: str, spec: Array, limits: QueryLimits, allow_empty_time: bool = False) -> np.ndarray:
    if name not in msg:
        raise WireError(name, "missing")
    arr = _unpack_array(name, msg[name], spec)
    if arr.shape[-1] != limits.latent_dim:
        raise WireError(name, f"latent size {arr.shape[-1]}, the prior's latents have {limits.latent_dim}")
    if arr.shape[0] < 1 or arr.shape[0] > limits.max_batch:
        raise WireError(name, f"batch {arr.shape[0]} is outside [1, {limits.max_batch}]")
    if spec.ndim == 3 and (arr.shape[1] > limits.max_context or (arr.shape[1] == 0 and not allow_empty_time)):
        low = 0 if allow_empty_time else 1
        raise WireError(name, f"time length {arr.shape[1]} is outside [{low}, {limits.max_context}]")
    if not np.isfinite(arr).all():
        raise WireError(name, "contains NaN or infinite values")
    if np.abs(arr).max(initial=0.0) > LATENT_BOUND:
        raise WireError(name, "latents must lie in [-1, 1] (tanh-squashed)")
    return arr


def _context_len(msg: dict, shape: tuple) -> np.ndarray | None:
    """Optional ``context_len`` [B] ints in [0, c]: how many of each context row's last latents are real."""
    if "context_len" not in msg:
        return None
    lengths = _unpack_array("context_len", msg["context_len"], Array(("int32", "int64"), 1))
    if lengths.shape != (shape[0],):
        raise WireError("context_len", f"shape {lengths.shape}, expected ({shape[0]},) (one per context row)")
    if lengths.size and (lengths.min() < 0 or lengths.max() > shape[1]):
        raise WireError("context_len", f"values must lie in [0, {shape[1]}] (the context's time length)")
    return lengths.astype(np.int64)


def _work_cap(name: str, work: int, limits: QueryLimits, what: str) -> None:
    if work > limits.max_work:
        raise WireError(name, f"{what} = {work} latents exceeds the per-query work cap of {limits.max_work}")


MAX_QUERY_TIMEOUT_S = 1e6


def query_timeout(msg: dict) -> float | None:
    """A query's optional ``timeout_s``: how long its client waits for the answer (past it nobody reads one)."""
    if "timeout_s" not in msg:
        return None
    value = msg["timeout_s"]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or \
            not 0 < value <= MAX_QUERY_TIMEOUT_S:
        raise WireError("timeout_s", f"expected a finite number in (0, {MAX_QUERY_TIMEOUT_S:g}], got {value!r}")
    return float(value)


def peek_prior_query(data: bytes) -> tuple[int, float | None]:
    """(work, timeout_s) of an encoded ``prior_query`` without building its arrays (the prior service's scheduling:
    work in latents as :class:`QueryLimits` counts it, from the declared shapes); (0, None) for anything that does
    not look like a query (its full :func:`decode` refuses it later, naming the field)."""
    try:
        msg = msgpack.unpackb(data, raw=False, max_array_len=64, max_map_len=64)

        def shape(name):
            dims = msg[name]["shape"]
            return [min(int(d), 1 << 40) for d in dims]

        op = msg["op"]
        if op == "score":
            b, t, _ = shape("z")
            work = b * t
        elif op == "option":
            work = shape("first")[0] * min(int(msg["k"]), 1 << 40)
        else:
            b, c, _ = shape("context")
            work = b * min(int(msg["n"]), 1 << 40) * (c + min(int(msg["horizon"]), 1 << 40))
        return max(0, work), query_timeout(msg)
    except Exception:  # noqa: BLE001 -- not a query: the decoder names what is wrong
        return 0, None


def _decode_prior_query(msg: dict, limits: QueryLimits) -> dict:
    """{op, seed, ...typed fields} of a ``prior_query``; every size and the work (QueryLimits) bounded."""
    op = msg.get("op")
    if op not in PRIOR_OPS:
        raise WireError("op", f"unknown op {op!r}; expected explore, option, plan or score")
    unexpected = sorted(set(msg) - {"schema", "kind", "op", "seed", "timeout_s"} - set(PRIOR_OPS[op]))
    if unexpected:
        raise WireError(unexpected[0], f"not a field of op {op!r}")
    out = {"kind": "prior_query", "op": op, "seed": _bounded_int(msg, "seed", 0, 2**62) if "seed" in msg else None,
           "timeout_s": query_timeout(msg)}
    if op == "score":
        out["z"] = _latents(msg, "z", _LATENT3, limits)
        _work_cap("z", out["z"].shape[0] * out["z"].shape[1], limits, "B x T")
        return out
    if op == "option":
        out["first"] = _latents(msg, "first", _LATENT2, limits)
        out["k"] = _bounded_int(msg, "k", 1, limits.max_horizon)
        _work_cap("k", out["first"].shape[0] * out["k"], limits, "B x k")
        return out
    out["context"] = _latents(msg, "context", _LATENT3, limits, allow_empty_time=True)
    out["context_len"] = _context_len(msg, out["context"].shape)
    out["n"] = _bounded_int(msg, "n", 1, limits.max_sequences)
    out["horizon"] = _bounded_int(msg, "horizon", 1, limits.max_horizon)
    out["temperature"] = _bounded_float(msg, "temperature", 1.0)
    out["mixture_temperature"] = _bounded_float(msg, "mixture_temperature", 1.0)
    batch, context = out["context"].shape[:2]
    _work_cap("n", batch * out["n"] * (context + out["horizon"]), limits, "B x n x (c + horizon)")
    return out


def _decode_prior_reply(msg: dict) -> dict:
    """``{"ok": True, arrays...}`` (float32, bounded by :data:`BOUNDS`) or ``{"ok": False, "field", "error"}``."""
    ok = msg.get("ok")
    if not isinstance(ok, bool):
        raise WireError("ok", f"expected a bool, got {type(ok).__name__}")
    keys = set(msg) - {"schema", "kind", "ok"}
    if not ok:
        if keys != {"field", "error"} or not all(isinstance(msg[k], str) for k in keys):
            raise WireError("error", "an error reply carries exactly the strings field and error")
        return {"kind": "prior_reply", "ok": False, "field": msg["field"][:200], "error": msg["error"][:2000]}
    unexpected = sorted(keys - set(PRIOR_REPLY_ARRAYS))
    if unexpected or not keys:
        raise WireError(unexpected[0] if unexpected else "ok", "unexpected field" if unexpected else "a reply without arrays")
    out: dict[str, Any] = {"kind": "prior_reply", "ok": True}
    for name in sorted(keys):
        out[name] = _unpack_array(name, msg[name], _REPLY_SPECS[name])
    if "latents" in out and out["latents"].ndim not in (3, 4):
        raise WireError("latents", f"expected [B,k,D] or [B,n,h,D], got shape {out['latents'].shape}")
    check_bounds(out)
    return out


def _check_unroll_shapes(msg: dict) -> None:
    """Cross-field shape checks of an unroll: T, B and K agree everywhere."""
    steps_plus_one, batch, _ = msg["obs_policy"].shape
    steps = steps_plus_one - 1
    if steps < 1 or batch < 1:
        raise WireError("obs_policy", f"shape {msg['obs_policy'].shape} holds no steps or no envs")
    expect = {"obs_value_extra": (steps + 1, batch), "actions": (steps, batch), "rewards": (steps, batch),
              "terminated": (steps, batch), "truncated": (steps, batch)}
    for name, lead in expect.items():
        if msg[name].shape[:2] != lead:
            raise WireError(name, f"shape {msg[name].shape} does not start with {lead} (from obs_policy)")
    if msg["rewards"].shape[2] != len(msg["reward_names"]):
        raise WireError("reward_names", f"{len(msg['reward_names'])} names for {msg['rewards'].shape[2]} reward columns")
    if len(msg["episode_lengths"]) != len(msg["episode_returns"]):
        raise WireError("episode_returns", "not as many entries as episode_lengths")
    _check_unroll_final_obs(msg)


def _check_unroll_final_obs(msg: dict) -> None:
    """The optional final observations of truncated steps: all three fields, one row per truncated step."""
    names = ("final_index", "final_obs_policy", "final_obs_value_extra")
    present = [n for n in names if n in msg]
    if not present:
        return
    if len(present) != len(names):
        raise WireError(sorted(set(names) - set(present))[0], "missing (the final-observation fields come together)")
    index = msg["final_index"]
    rows = index.shape[0]
    if index.shape != (rows, 2):
        raise WireError("final_index", f"shape {index.shape}, expected (M, 2) of (t, b)")
    for name, source in (("final_obs_policy", "obs_policy"), ("final_obs_value_extra", "obs_value_extra")):
        if msg[name].shape != (rows, msg[source].shape[2]):
            raise WireError(name, f"shape {msg[name].shape}, expected {(rows, msg[source].shape[2])} (from final_index, "
                                  f"{source})")
    steps, batch = msg["truncated"].shape
    if rows and ((index < 0).any() or (index[:, 0] >= steps).any() or (index[:, 1] >= batch).any()):
        raise WireError("final_index", f"holds (t, b) outside ({steps}, {batch})")
    marked = np.zeros((steps, batch), bool)
    marked[index[:, 0], index[:, 1]] = True
    if rows != int(marked.sum()) or (marked != msg["truncated"]).any():
        raise WireError("final_index", "must name every truncated step exactly once")


def _check_transition_shapes(msg: dict) -> None:
    """Cross-field checks of a transitions batch: N and O agree everywhere (values: :func:`check_bounds`)."""
    count, obs_dim = msg["obs"].shape
    if count < 1:
        raise WireError("obs", f"shape {msg['obs'].shape} holds no transitions")
    expect = {"next_obs": (count, obs_dim), "actions": (count,), "rewards": (count,), "terminated": (count,)}
    for name, lead in expect.items():
        if msg[name].shape[:len(lead)] != lead:
            raise WireError(name, f"shape {msg[name].shape} does not start with {lead} (from obs)")
    if len(msg["episode_lengths"]) != len(msg["episode_returns"]):
        raise WireError("episode_returns", "not as many entries as episode_lengths")
    _check_transition_extensions(msg, count)


def _check_transition_extensions(msg: dict, count: int) -> None:
    """The optional step-conditioned (Sec. 3.3) and context (Sec. 3.2) fields, when present."""
    if "step_index" in msg:
        if msg["step_index"].shape != (count,):
            raise WireError("step_index", f"shape {msg['step_index'].shape}, expected {(count,)} (from obs)")
        if (msg["step_index"] < 0).any():
            raise WireError("step_index", "holds negative step indices")
    if "discount" in msg:
        if msg["discount"].shape != (count,):
            raise WireError("discount", f"shape {msg['discount'].shape}, expected {(count,)} (from obs)")
        if not (np.isfinite(msg["discount"]).all() and (msg["discount"] > 0).all() and (msg["discount"] <= 1).all()):
            raise WireError("discount", "values must be finite and in (0, 1]")
    if "context" in msg:
        act = msg["actions"].shape[1:]
        if msg["context"].shape[0] != count or msg["context"].shape[2:] != act:
            raise WireError("context", f"shape {msg['context'].shape}, expected ({count}, c, {act[0] if act else '?'})")
    if "context_len" in msg:
        width = msg["context"].shape[1] if "context" in msg else None
        if width is None or msg["context_len"].shape != (count,):
            raise WireError("context_len", f"needs context and shape {(count,)}, got {msg['context_len'].shape}")
        if (msg["context_len"] < 0).any() or (msg["context_len"] > width).any():
            raise WireError("context_len", f"values must lie in [0, {width}] (the context's length)")
