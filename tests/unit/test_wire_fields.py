"""Wire validation field by field (DESIGN.md "Wire format"): every float array of an ``unroll`` and a ``transitions``
message is refused when it holds NaN or inf, and every cross-field shape (T, B, K of an unroll; N, O, A of a
transitions batch) is refused when one field disagrees, each error naming the field. The float fields are read
from the schema itself, so a float field added later is covered without editing this file."""
from __future__ import annotations

import numpy as np
import pytest

from lsp_core import wire
from lsp_core.wire import WireError, decode, encode

T, B, DP, DV, A, K = 4, 3, 5, 7, 2, 2          # unroll: steps, envs, policy obs, value extra, action, reward terms
N, O, C = 4, 3, 2                               # transitions: count, obs size, context latents


def _unroll() -> dict:
    rng = np.random.default_rng(0)
    return dict(actor_id=1, policy_version=9, seq=2,
                obs_policy=rng.standard_normal((T + 1, B, DP), dtype=np.float32),
                obs_value_extra=rng.standard_normal((T + 1, B, DV), dtype=np.float32),
                actions=rng.standard_normal((T, B, A), dtype=np.float32),
                rewards=rng.random((T, B, K), dtype=np.float32),
                terminated=np.zeros((T, B), bool), truncated=np.eye(T, B, dtype=bool),
                reward_names=["a", "b"], episode_lengths=[3], episode_returns=[1.5],
                # the true final observation of each truncated step (t, b) (V-MPO's time-limit bootstrap)
                final_index=np.argwhere(np.eye(T, B, dtype=bool)).astype(np.int32),
                final_obs_policy=rng.standard_normal((min(T, B), DP), dtype=np.float32),
                final_obs_value_extra=rng.standard_normal((min(T, B), DV), dtype=np.float32))


def _transitions() -> dict:
    rng = np.random.default_rng(1)
    return dict(actor_id=1, policy_version=0, seq=0, obs=rng.standard_normal((N, O), dtype=np.float32),
                actions=rng.uniform(-1, 1, (N, A)).astype(np.float32), rewards=rng.random(N, dtype=np.float32),
                next_obs=rng.standard_normal((N, O), dtype=np.float32), terminated=np.zeros(N, bool),
                episode_lengths=[5], episode_returns=[2.0], step_index=np.array([0, 1, 0, 1], np.int32),
                discount=np.array([0.99 ** 2, 0.99, 0.99 ** 2, 0.99], np.float32),
                context=rng.uniform(-1, 1, (N, C, A)).astype(np.float32), context_len=np.array([2, 1, 0, 2], np.int32))


MAKERS = {"unroll": _unroll, "transitions": _transitions}


def _float_arrays(kind: str) -> list[str]:
    """The float array fields of a kind, required and optional, as the schema declares them."""
    specs = {**wire.FIELDS[kind], **wire.OPTIONAL.get(kind, {})}
    return sorted(name for name, spec in specs.items()
                  if isinstance(spec, wire.Array) and any(d.startswith("float") for d in spec.dtypes))


FLOAT_FIELDS = [(kind, name) for kind in MAKERS for name in _float_arrays(kind)]


def test_the_schema_declares_the_float_fields_this_file_expects():
    """Guards the parametrisation below: removing a float field from the schema must be a visible change."""
    assert set(_float_arrays("unroll")) >= {"obs_policy", "obs_value_extra", "actions", "rewards"}
    assert set(_float_arrays("transitions")) >= {"obs", "next_obs", "actions", "rewards", "discount", "context"}


@pytest.mark.parametrize("kind, name", FLOAT_FIELDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_float_field_is_refused_by_name(kind, name, bad):
    fields = MAKERS[kind]()
    value = fields[name].copy()
    value.reshape(-1)[-1] = bad                  # the last element: a check of only the first rows misses it
    fields[name] = value
    with pytest.raises(WireError) as err:
        decode(encode(kind, **fields), expect=kind)
    assert err.value.field == name, err.value


@pytest.mark.parametrize("kind", list(MAKERS))
def test_valid_messages_decode(kind):
    fields = MAKERS[kind]()
    out = decode(encode(kind, **fields), expect=kind)
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            assert np.array_equal(out[name], value)


def _zeros(shape, dtype=np.float32):
    return np.zeros(shape, dtype)


# (field, a value whose shape disagrees with the reference fields obs_policy / obs in one axis)
UNROLL_SHAPES = [
    ("obs_value_extra", _zeros((T, B, DV))),          # T, not T + 1
    ("obs_value_extra", _zeros((T + 1, B + 1, DV))),  # B
    ("actions", _zeros((T + 1, B, A))),               # T + 1 actions
    ("actions", _zeros((T, B - 1, A))),
    ("rewards", _zeros((T - 1, B, K))),
    ("rewards", _zeros((T, B + 1, K))),
    ("terminated", _zeros((T + 1, B), bool)),
    ("terminated", _zeros((T, B + 1), bool)),
    ("truncated", _zeros((T - 1, B), bool)),
    ("truncated", _zeros((T, B - 1), bool)),
    ("reward_names", ["a"]),                          # K = 2 reward columns
    ("reward_names", ["a", "b", "c"]),
    ("episode_returns", [1.0, 2.0]),                  # one episode length
    ("final_index", np.zeros((min(T, B), 3), np.int32)),   # (t, b) pairs
    ("final_index", np.array([[0, 0], [0, 0], [2, 2]], np.int32)),  # names (0, 0) twice, misses (1, 1)
    ("final_obs_policy", _zeros((min(T, B) + 1, DP))),  # one row per truncated step
    ("final_obs_policy", _zeros((min(T, B), DP + 1))),
    ("final_obs_value_extra", _zeros((min(T, B), DV - 1))),
]
TRANSITION_SHAPES = [
    ("next_obs", _zeros((N + 1, O))),
    ("next_obs", _zeros((N, O + 1))),
    ("actions", _zeros((N - 1, A))),
    ("rewards", _zeros(N + 1)),
    ("terminated", _zeros(N - 1, bool)),
    ("step_index", _zeros(N + 1, np.int32)),
    ("discount", np.full(N - 1, 0.9, np.float32)),
    ("context", _zeros((N + 1, C, A))),
    ("context", _zeros((N, C, A + 1))),
    ("context_len", np.ones(N + 1, np.int32)),
    ("episode_returns", []),                          # one episode length
]


@pytest.mark.parametrize("kind, name, value", [("unroll", n, v) for n, v in UNROLL_SHAPES]
                         + [("transitions", n, v) for n, v in TRANSITION_SHAPES])
def test_cross_field_shape_mismatch_is_refused_by_name(kind, name, value):
    fields = {**MAKERS[kind](), name: value}
    with pytest.raises(WireError) as err:
        decode(encode(kind, **fields), expect=kind)
    assert err.value.field == name, err.value


def test_every_cross_field_array_is_covered():
    """Each array that must agree with the reference field's leading axes has a mismatch case above."""
    covered = {("unroll", n) for n, _ in UNROLL_SHAPES} | {("transitions", n) for n, _ in TRANSITION_SHAPES}
    for kind, reference in (("unroll", "obs_policy"), ("transitions", "obs")):
        arrays = {name for name, spec in {**wire.FIELDS[kind], **wire.OPTIONAL.get(kind, {})}.items()
                  if isinstance(spec, wire.Array) and name != reference}
        assert {(kind, name) for name in arrays} <= covered, sorted(arrays - {n for k, n in covered if k == kind})
