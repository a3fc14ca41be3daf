"""Wire schema: round trips, and every kind of bad input raises WireError naming the field."""
import msgpack
import numpy as np
import pytest

from lsp_core import wire
from lsp_core.wire import WireError, decode, encode


def _unroll_fields(steps=4, batch=3, dp=5, dv=7, act=2, terms=2):
    rng = np.random.default_rng(0)
    return dict(actor_id=1, policy_version=9, seq=2,
                obs_policy=rng.standard_normal((steps + 1, batch, dp), dtype=np.float32),
                obs_value_extra=rng.standard_normal((steps + 1, batch, dv), dtype=np.float32),
                actions=rng.standard_normal((steps, batch, act), dtype=np.float32),
                rewards=rng.random((steps, batch, terms), dtype=np.float32),
                terminated=np.zeros((steps, batch), bool), truncated=np.eye(steps, batch, dtype=bool),
                reward_names=["a", "b"][:terms], episode_lengths=[3], episode_returns=[1.5])


def _raw(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def test_unroll_round_trip_is_exact():
    fields = _unroll_fields()
    out = decode(encode("unroll", **fields), expect="unroll")
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            assert out[name].dtype == value.dtype and np.array_equal(out[name], value)
        else:
            assert out[name] == value


def test_weights_round_trip_without_pickle():
    params = {"layer.weight": np.arange(6, dtype=np.float32).reshape(2, 3), "layer.bias": np.ones(2, np.float32)}
    data = encode("weights", policy="lowlevel", version=3, arch={"net": "x", "hidden": 4, "init_std": 0.3}, params=params)
    assert b"pickle" not in data and b"\x80\x04" not in data[:2]
    out = decode(data, expect="weights")
    assert out["version"] == 3 and out["arch"]["hidden"] == 4
    assert np.array_equal(out["params"]["layer.weight"], params["layer.weight"])


@pytest.mark.parametrize("mutate, field", [
    (lambda m: m.update(schema=2), "schema"),
    (lambda m: m.pop("actions"), "actions"),
    (lambda m: m.update(extra=1), "extra"),
    (lambda m: m.update(actor_id="one"), "actor_id"),
    (lambda m: m.update(actor_id=True), "actor_id"),
    (lambda m: m["actions"].update(dtype="float64"), "actions"),
    (lambda m: m["actions"].update(dtype="object"), "actions"),
    (lambda m: m["actions"].update(shape=[4, 3]), "actions"),
    (lambda m: m["actions"].update(data=b"123"), "actions"),
    (lambda m: m["rewards"].update(shape=[4, 2, 2], data=b"\0" * 64), "rewards"),
    (lambda m: m.update(reward_names=["a"]), "reward_names"),
    (lambda m: m.update(episode_returns=[]), "episode_returns"),
    (lambda m: m.update(kind="weights"), "kind"),
])
def test_decode_names_the_bad_field(mutate, field):
    msg = _raw(encode("unroll", **_unroll_fields()))
    mutate(msg)
    with pytest.raises(WireError) as err:
        decode(msgpack.packb(msg, use_bin_type=True), expect="unroll")
    assert err.value.field == field
    assert field in str(err.value)


def test_decode_rejects_nan_and_garbage_and_oversize():
    fields = _unroll_fields()
    fields["obs_policy"][0, 0, 0] = np.nan
    with pytest.raises(WireError, match="obs_policy"):
        decode(encode("unroll", **fields))
    with pytest.raises(WireError, match="msgpack"):
        decode(b"\xc1\xff not msgpack")
    with pytest.raises(WireError, match="msgpack"):
        decode(msgpack.packb([1, 2, 3]))
    data = encode("unroll", **_unroll_fields())
    with pytest.raises(WireError, match="size"):
        decode(data, max_bytes=len(data) - 1)
    with pytest.raises(WireError, match="size"):
        decode(b"\0" * (wire.MAX_BYTES["metrics"] + 1), expect="metrics")


def test_encode_rejects_missing_and_unknown_fields():
    fields = _unroll_fields()
    fields.pop("seq")
    with pytest.raises(WireError, match="seq"):
        encode("unroll", **fields)
    with pytest.raises(WireError, match="kind"):
        encode("nonsense", a=1)
    with pytest.raises(WireError, match="dtype"):
        encode("weights", policy="p", version=1, arch={}, params={"w": np.array(["x"], dtype=object)})


def test_metrics_values_must_be_flat_numbers():
    assert decode(encode("metrics", role="actor", id="0", values={"sps": 1.5, "n": 3}))["values"]["n"] == 3
    with pytest.raises(WireError, match="values.nested"):
        decode(encode("metrics", role="actor", id="0", values={"nested": {"a": 1}}))


def test_weights_of_a_d2rl_policy_survive_the_wire_exactly():
    import torch

    from lsp_core.models.d2rl import GaussianPolicy, policy_from_arch

    torch.manual_seed(0)
    policy = GaussianPolicy(7, 3, hidden=16, layers=4)
    data = encode("weights", policy="lowlevel", version=1, arch=policy.arch(),
                  params={k: v.detach().numpy() for k, v in policy.state_dict().items()})
    msg = decode(data, expect="weights")
    clone = policy_from_arch(msg["arch"])
    clone.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in msg["params"].items()})
    x = torch.randn(4, 7)
    assert all(torch.equal(a, b) for a, b in zip(policy(x), clone(x)))


def _transition_fields(n=4, obs_dim=3, act=2, c=2):
    rng = np.random.default_rng(1)
    return dict(actor_id=1, policy_version=0, seq=0, obs=rng.standard_normal((n, obs_dim), dtype=np.float32),
                actions=rng.uniform(-1, 1, (n, act)).astype(np.float32), rewards=np.ones(n, np.float32),
                next_obs=rng.standard_normal((n, obs_dim), dtype=np.float32), terminated=np.zeros(n, bool),
                episode_lengths=[], episode_returns=[], step_index=np.array([0, 1, 0, 1], np.int32)[:n],
                discount=np.array([0.99**2, 0.99, 0.99**2, 0.99], np.float32)[:n],
                context=rng.uniform(-1, 1, (n, c, act)).astype(np.float32))


def test_transitions_optional_fields_round_trip_and_old_messages_stay_valid():
    fields = _transition_fields()
    out = decode(encode("transitions", **fields), expect="transitions")
    for name in ("step_index", "discount", "context"):
        assert out[name].dtype == fields[name].dtype and np.array_equal(out[name], fields[name])
    plain = {k: v for k, v in fields.items() if k not in wire.OPTIONAL["transitions"]}
    old = decode(encode("transitions", **plain), expect="transitions")      # a sender without the extension
    assert not set(wire.OPTIONAL["transitions"]) & set(old)
    with pytest.raises(WireError, match="seq"):                              # required fields stay required
        encode("transitions", **{k: v for k, v in fields.items() if k != "seq"})


@pytest.mark.parametrize("name, value", [
    ("step_index", np.array([0, 1, 0], np.int32)),                    # not N entries
    ("step_index", np.array([0, 1, -1, 0], np.int32)),                # negative
    ("step_index", np.array([0, 1, 0, 1], np.float32)),               # wrong dtype
    ("discount", np.array([0.9, 0.9, np.nan, 0.9], np.float32)),
    ("discount", np.array([0.9, 0.9, 1.5, 0.9], np.float32)),        # not a discount
    ("discount", np.zeros(4, np.float32)),
    ("context", np.zeros((4, 2, 3), np.float32)),                     # latent size differs from actions
    ("context", np.zeros((3, 2, 2), np.float32)),
    ("context", np.full((4, 1, 2), np.inf, np.float32)),
    ("context", np.zeros((4, 2), np.float32)),                        # not [N, c, A]
])
def test_transitions_bad_optional_fields_are_named(name, value):
    with pytest.raises(WireError) as err:
        decode(encode("transitions", **{**_transition_fields(), name: value}), expect="transitions")
    assert err.value.field == name
    msg = _raw(encode("transitions", **_transition_fields()))
    msg["step_indx"] = msg.pop("step_index")                          # a misspelt optional field is unexpected
    with pytest.raises(WireError, match="step_indx"):
        decode(msgpack.packb(msg, use_bin_type=True), expect="transitions")


# --- hostile input: sizes in Python ints, one error type, value bounds, the prior kinds (DESIGN.md "Trust") ---

def _overflow(msg: dict, name: str) -> None:
    """Declare shape [2**32, 2**32, ...]: int64 arithmetic wraps its byte size to 0."""
    msg[name] = {"dtype": msg[name]["dtype"], "shape": [2**32, 2**32] + [1] * (len(msg[name]["shape"]) - 2), "data": b""}


@pytest.mark.parametrize("kind, fields, name", [
    ("unroll", _unroll_fields, "obs_policy"),
    ("transitions", lambda: _transition_fields(), "obs"),
    ("transitions", lambda: _transition_fields(), "context"),
])
def test_overflowing_shapes_are_wire_errors(kind, fields, name):
    msg = _raw(encode(kind, **fields()))
    _overflow(msg, name)
    with pytest.raises(WireError) as err:
        decode(msgpack.packb(msg, use_bin_type=True), expect=kind)
    assert err.value.field == name and "expected 0" not in str(err.value)


def test_overflowing_weights_and_prior_shapes_are_wire_errors():
    data = encode("weights", policy="p", version=1, arch={"hidden": 4}, params={"w": np.ones((2, 2), np.float32)})
    msg = _raw(data)
    msg["params"]["w"] = {"dtype": "float32", "shape": [2**32, 2**32], "data": b""}
    with pytest.raises(WireError, match="params.w"):
        decode(msgpack.packb(msg, use_bin_type=True), expect="weights")
    query = _raw(encode("prior_query", op="explore", context=np.zeros((1, 1, 32), np.float32), n=1, horizon=2))
    query["context"] = {"dtype": "float32", "shape": [2**32, 2**32, 0], "data": b""}
    with pytest.raises(WireError, match="context"):
        decode(msgpack.packb(query, use_bin_type=True), expect="prior_query")
    msg["params"]["w"] = {"dtype": "float32", "shape": [1] * 40, "data": b"\0" * 4}   # more than any message needs
    with pytest.raises(WireError, match="params.w"):
        decode(msgpack.packb(msg, use_bin_type=True), expect="weights")


def test_decode_raises_only_wire_errors_on_corrupted_bytes():
    rng = np.random.default_rng(0)
    datas = [encode("unroll", **_unroll_fields()), encode("transitions", **_transition_fields()),
             encode("prior_query", op="option", first=np.zeros((2, 32), np.float32), k=3),
             encode("prior_reply", ok=True, latents=np.zeros((1, 2, 32), np.float32))]
    refused = 0
    for data in datas:
        for _ in range(300):
            buf = bytearray(data)
            for pos in rng.integers(0, len(buf), size=rng.integers(1, 4)):
                buf[pos] = int(rng.integers(0, 256))
            try:
                decode(bytes(buf))
            except WireError:
                refused += 1
    assert refused > 300          # most flips break something; none raised anything but WireError


@pytest.mark.parametrize("name, value, ok", [
    ("obs_policy", 3e38, False), ("obs_policy", 2e5, False), ("obs_policy", 9e4, True),
    ("rewards", 3e38, False), ("rewards", -2e5, False), ("actions", 5e3, False), ("actions", 50.0, True),
    ("obs_value_extra", 3e38, False),
])
def test_unroll_values_are_bounded(name, value, ok):
    fields = _unroll_fields()
    fields[name] = fields[name].copy()
    fields[name][0, 0, 0] = value
    if ok:
        assert decode(encode("unroll", **fields))[name][0, 0, 0] == np.float32(value)
    else:
        with pytest.raises(WireError) as err:
            decode(encode("unroll", **fields))
        assert err.value.field == name and "bound" in err.value.reason


@pytest.mark.parametrize("name, value", [("obs", 3e38), ("next_obs", -3e38), ("actions", 1.5), ("rewards", 3e38),
                                         ("context", -1.01)])
def test_transition_values_are_bounded(name, value):
    fields = _transition_fields()
    fields[name] = fields[name].copy()
    fields[name].reshape(-1)[0] = value
    with pytest.raises(WireError) as err:
        decode(encode("transitions", **fields))
    assert err.value.field == name


@pytest.mark.parametrize("name, value", [("actor_id", -1), ("policy_version", 2**60), ("seq", -5),
                                         ("episode_returns", [3e38]), ("episode_lengths", [-1]),
                                         ("episode_returns", [float("nan")])])
def test_counters_and_episode_stats_are_bounded(name, value):
    fields = _unroll_fields()
    fields[name] = value
    if name == "episode_lengths":
        fields["episode_returns"] = [1.0]
    if name == "episode_returns":
        fields["episode_lengths"] = [1]
    with pytest.raises(WireError) as err:
        decode(encode("unroll", **fields))
    assert err.value.field == name


def test_metrics_and_arch_values_must_be_finite():
    with pytest.raises(WireError, match="values.sps"):
        decode(encode("metrics", role="actor", id="0", values={"sps": float("inf")}))
    with pytest.raises(WireError, match="arch.init_std"):
        decode(encode("weights", policy="p", version=1, arch={"init_std": float("nan")},
                      params={"w": np.ones(1, np.float32)}))


def test_prior_query_kinds_round_trip_and_are_validated():
    ctx = np.zeros((2, 3, 32), np.float32)
    out = decode(encode("prior_query", op="explore", context=ctx, n=4, horizon=5, seed=7), expect="prior_query")
    assert out["op"] == "explore" and out["n"] == 4 and out["seed"] == 7 and out["temperature"] == 1.0
    assert np.array_equal(out["context"], ctx)
    out = decode(encode("prior_query", op="score", z=np.zeros((2, 6, 32), np.float32)), expect="prior_query")
    assert out["z"].shape == (2, 6, 32)
    with pytest.raises(WireError, match="'op'"):
        encode("prior_query", op="steal", z=ctx)
    with pytest.raises(WireError, match="'horizon'"):
        encode("prior_query", op="explore", context=ctx, n=1)
    with pytest.raises(WireError, match="'z'"):
        encode("prior_query", op="option", first=ctx[:, 0], k=2, z=ctx)


@pytest.mark.parametrize("fields, name", [
    (dict(op="option", first=np.zeros((4096, 32), np.float32), k=1000), "k"),          # B x k over the work cap
    (dict(op="score", z=np.zeros((300, 1000, 32), np.float32)), "z"),                  # B x T over the cap
    (dict(op="explore", context=np.zeros((300, 1000, 32), np.float32), n=1, horizon=24), "n"),   # the context counts
    (dict(op="plan", context=np.zeros((1, 1, 32), np.float32), n=4096, horizon=1000), "n"),
    (dict(op="explore", context=np.full((1, 1, 32), 1.5, np.float32), n=1, horizon=2), "context"),
    (dict(op="explore", context=np.zeros((1, 1, 16), np.float32), n=1, horizon=2), "context"),
    (dict(op="explore", context=np.zeros((1, 1, 32), np.float32), n=1, horizon=2, temperature=float("inf")), "temperature"),
    (dict(op="option", first=np.zeros((1, 32), np.float32), k=0), "k"),
])
def test_prior_query_limits_cover_every_op(fields, name):
    limits = wire.QueryLimits(max_context=1024)
    with pytest.raises(WireError) as err:
        decode(encode("prior_query", **fields), expect="prior_query", limits=limits, max_bytes=1 << 30)
    assert err.value.field == name


def test_prior_reply_is_validated():
    z = np.zeros((1, 2, 3, 32), np.float32)
    assert decode(encode("prior_reply", ok=True, latents=z), expect="prior_reply")["latents"].shape == z.shape
    err = decode(encode("prior_reply", ok=False, field="n", error="too big"), expect="prior_reply")
    assert err == {"kind": "prior_reply", "ok": False, "field": "n", "error": "too big"}
    with pytest.raises(WireError, match="latents"):
        decode(encode("prior_reply", ok=True, latents=z + 2.0), expect="prior_reply")
    with pytest.raises(WireError, match="log_prob"):
        decode(encode("prior_reply", ok=True, log_prob=np.full((1, 2), np.nan, np.float32)), expect="prior_reply")
    raw = _raw(encode("prior_reply", ok=True, latents=z))
    raw["pickle"] = b"x"
    with pytest.raises(WireError, match="pickle"):
        decode(msgpack.packb(raw, use_bin_type=True), expect="prior_reply")
