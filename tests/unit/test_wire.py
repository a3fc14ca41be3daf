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
