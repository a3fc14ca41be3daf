"""The bus message schema (DESIGN.md "Wire format").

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
  [N, c, A] float32 (the last c executed latents before ``obs``, for Regularize, Sec. 3.2).
- ``weights``: policy parameters (``params``: name -> array), ``version``, ``arch`` (a flat map
  of ints/floats/strings that rebuilds the network).
- ``metrics``: ``role``, ``id``, ``values`` (flat map of numbers).

Schema rule: a field is added without a version bump only as an *optional* field (:data:`OPTIONAL`)
that old decoders never see from old senders and new decoders validate when present; changing or
removing a field bumps :data:`SCHEMA_VERSION`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_BYTES = {"unroll": 16 << 20, "transitions": 16 << 20, "weights": 512 << 20, "metrics": 1 << 20}
_ALLOWED_DTYPES = {"float32", "float64", "int32", "int64", "uint8", "bool"}


class WireError(ValueError):
    """A message that is not a valid message of our schema; ``field`` names what was wrong."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"bad message field '{field}': {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class Array:
    """Field spec for a numpy array: allowed dtypes and number of dimensions."""
    dtypes: tuple[str, ...]
    ndim: int


def _scalar(kind: type | tuple) -> Callable[[str, Any], Any]:
    def check(name: str, value: Any) -> Any:
        if isinstance(value, bool) and kind is not bool or not isinstance(value, kind):
            raise WireError(name, f"expected {getattr(kind, '__name__', kind)}, got {type(value).__name__}")
        return value
    return check


def _flat_map(name: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise WireError(name, f"expected a map, got {type(value).__name__}")
    for key, item in value.items():
        if not isinstance(key, str):
            raise WireError(name, "map keys must be strings")
        if isinstance(item, bool) or not isinstance(item, (int, float, str)):
            raise WireError(f"{name}.{key}", f"expected a number or string, got {type(item).__name__}")
    return value


def _str_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise WireError(name, "expected a list of strings")
    return value


def _int_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise WireError(name, "expected a list of integers")
    return value


def _float_list(name: str, value: Any) -> list:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise WireError(name, "expected a list of numbers")
    return value


_F32 = Array(("float32",), 3)
_BOOL2 = Array(("bool",), 2)
_F32_2, _F32_1, _BOOL1 = Array(("float32",), 2), Array(("float32",), 1), Array(("bool",), 1)
FIELDS: dict[str, dict[str, Any]] = {
    "unroll": {"actor_id": _scalar(int), "policy_version": _scalar(int), "seq": _scalar(int),
               "obs_policy": _F32, "obs_value_extra": _F32, "actions": _F32, "rewards": _F32,
               "terminated": _BOOL2, "truncated": _BOOL2, "reward_names": _str_list,
               "episode_lengths": _int_list, "episode_returns": _float_list},
    "transitions": {"actor_id": _scalar(int), "policy_version": _scalar(int), "seq": _scalar(int),
                    "obs": _F32_2, "actions": _F32_2, "rewards": _F32_1, "next_obs": _F32_2, "terminated": _BOOL1,
                    "episode_lengths": _int_list, "episode_returns": _float_list},
    "weights": {"policy": _scalar(str), "version": _scalar(int), "arch": _flat_map, "params": dict},
    "metrics": {"role": _scalar(str), "id": _scalar(str), "values": _flat_map},
}
# Optional fields per kind (additive extensions, validated when present; see the schema rule above).
OPTIONAL: dict[str, dict[str, Any]] = {
    "unroll": {"final_index": Array(("int32",), 2), "final_obs_policy": _F32_2, "final_obs_value_extra": _F32_2},
    "transitions": {"step_index": Array(("int32",), 1), "discount": _F32_1, "context": _F32},
    "weights": {"incarnation": _scalar(str)},   # one id per learner process: actors follow a restarted learner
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
    if spec is not None and len(shape) != spec.ndim:
        raise WireError(name, f"expected {spec.ndim} dimensions, got shape {shape}")
    if not isinstance(data, bytes):
        raise WireError(name, "data is not raw bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise WireError(name, f"{len(data)} data bytes for shape {shape} {dtype} (expected {expected})")
    return np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)


def encode(kind: str, **fields: Any) -> bytes:
    """Pack a message of ``kind``; arrays (also inside ``params``) become dtype/shape/bytes maps."""
    if kind not in FIELDS:
        raise WireError("kind", f"unknown kind {kind!r}")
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


def decode(data: bytes | bytearray | memoryview, expect: str | None = None, max_bytes: int | None = None) -> dict:
    """Validate and unpack one bus message; raises :class:`WireError` naming the bad field.

    ``expect`` is the kind the caller accepts; ``max_bytes`` overrides the kind's size cap.
    Arrays come back as read-only numpy views on the message bytes.
    """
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
    if kind not in FIELDS or (expect is not None and kind != expect):
        raise WireError("kind", f"got kind {kind!r}, expected {expect or sorted(FIELDS)!r}")
    if max_bytes is None and size > MAX_BYTES[kind]:
        raise WireError("size", f"{size} bytes exceeds the {kind} cap of {MAX_BYTES[kind]}")
    out = _decode_fields(kind, msg)
    if kind == "unroll":
        _check_unroll_shapes(out)
    elif kind == "transitions":
        _check_transition_shapes(out)
    return out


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
    for name in ("obs_policy", "obs_value_extra", "actions", "rewards"):
        if not np.isfinite(msg[name]).all():
            raise WireError(name, "holds NaN or inf")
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
        if not np.isfinite(msg[name]).all():
            raise WireError(name, "holds NaN or inf")
    steps, batch = msg["truncated"].shape
    if rows and ((index < 0).any() or (index[:, 0] >= steps).any() or (index[:, 1] >= batch).any()):
        raise WireError("final_index", f"holds (t, b) outside ({steps}, {batch})")
    marked = np.zeros((steps, batch), bool)
    marked[index[:, 0], index[:, 1]] = True
    if rows != int(marked.sum()) or (marked != msg["truncated"]).any():
        raise WireError("final_index", "must name every truncated step exactly once")


def _check_transition_shapes(msg: dict) -> None:
    """Cross-field checks of a transitions batch: N and O agree everywhere, values finite."""
    count, obs_dim = msg["obs"].shape
    if count < 1:
        raise WireError("obs", f"shape {msg['obs'].shape} holds no transitions")
    expect = {"next_obs": (count, obs_dim), "actions": (count,), "rewards": (count,), "terminated": (count,)}
    for name, lead in expect.items():
        if msg[name].shape[:len(lead)] != lead:
            raise WireError(name, f"shape {msg[name].shape} does not start with {lead} (from obs)")
    if len(msg["episode_lengths"]) != len(msg["episode_returns"]):
        raise WireError("episode_returns", "not as many entries as episode_lengths")
    for name in ("obs", "next_obs", "actions", "rewards"):
        if not np.isfinite(msg[name]).all():
            raise WireError(name, "holds NaN or inf")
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
        if not np.isfinite(msg["context"]).all():
            raise WireError("context", "holds NaN or inf")
