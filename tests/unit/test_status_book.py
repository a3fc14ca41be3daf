"""``lsp status`` and the launcher believe only typed metrics (docs/DESIGN.md "Trust"): every message is decoded as
the ``metrics`` wire kind, role and id come from the key, refused messages are counted and shown, and nothing a
peer puts can make a snapshot, the table or the status line raise."""
import json

import msgpack
import pytest

from lsp_core import wire
from services.launch.status import MAX_SERVICES, StatusBook, status_line, status_table

ALIVE = ["run/alive/actor/0", "run/alive/actor/1", "run/alive/learner/0"]


def _metrics(role="actor", ident="0", **values):
    return wire.encode("metrics", role=role, id=ident, values=values)


def _raw(**msg):
    """A metrics message as a hostile peer packs it, past our encoder's checks."""
    return msgpack.packb({"schema": wire.SCHEMA_VERSION, "kind": "metrics", **msg}, use_bin_type=True)


def _shown(book):
    snap = book.snapshot(ALIVE)
    json.dumps(snap)                                   # --json
    return snap, status_table(snap), status_line(snap)


def test_a_string_where_a_rate_belongs_is_refused_and_counted_and_nothing_raises():
    book = StatusBook()
    assert book.take("run/metrics/actor/0", _metrics(env_steps_per_s=100.0, policy_version=3))
    assert not book.take("run/metrics/actor/1", _raw(role="actor", id="1", values={"env_steps_per_s": "fast"}))
    snap, table, _ = _shown(book)
    assert snap["refused_metrics"] == 1 and "env_steps_per_s" in snap["refused_metrics_reason"]
    assert snap["env_steps_per_s"] == 100.0 and "refused 1 metrics messages" in table


@pytest.mark.parametrize("values", [{"loss/policy": "x" * 100_000}, {"policy_version": -1}, {"policy_version": 1.5},
                                    {"updates_per_s": 1e12}, {"env_steps_per_s": -5.0}, {"ok": True},
                                    {"x" * 200: 1.0}, {"bad key": 1.0}, {"list": [1, 2]},
                                    {f"k{i}": 1.0 for i in range(wire.MAX_METRIC_VALUES + 1)}])
def test_values_outside_the_schema_are_refused(values):
    book = StatusBook()
    assert not book.take("run/metrics/actor/0", _raw(role="actor", id="0", values=values))
    assert book.refused == 1 and len(book.refused_reason) <= 160
    _shown(book)


def test_role_and_id_come_from_the_key_and_a_body_naming_another_service_is_refused():
    book = StatusBook()
    # a put on an actor's key that claims to be learner 0 (the old monitor believed the body)
    assert not book.take("run/metrics/actor/0", _metrics("learner", "0", policy_version=999, **{"loss/policy": -1.0}))
    assert not book.take("run/metrics/learner/0/extra", _metrics("learner", "0", policy_version=1))
    assert not book.take("run/metrics/actor/" + "9" * 100, _raw(role="actor", id="9" * 100, values={}))
    assert not book.take("run/metrics/admin/0", _raw(role="admin", id="0", values={}))
    snap, _, _ = _shown(book)
    assert book.refused == 4 and snap["policy_version"] is None and snap["losses"] == {}


def test_a_flood_of_claimed_actors_is_bounded_and_only_live_ones_are_added_up():
    book = StatusBook()
    for ident in range(MAX_SERVICES + 50):
        book.take(f"run/metrics/actor/{ident}", _metrics(ident=str(ident), env_steps_per_s=1e6))
    snap, _, _ = _shown(book)
    assert book.refused == 50 and len(book.metrics) == MAX_SERVICES
    assert snap["num_actors_alive"] == 2 and snap["env_steps_per_s"] == 2e6     # actors 0 and 1 have tokens up
    assert len(book.snapshot(["run/alive/actor/" + "x" * 500])["services"]) <= MAX_SERVICES


def test_undecodable_bytes_are_counted_too():
    book = StatusBook()
    for payload in (b"", b"\xff" * 64, msgpack.packb([1, 2]), _raw(role="actor", id="0", values=None)):
        assert not book.take("run/metrics/actor/0", payload)
    assert book.refused == 4
    _shown(book)


def test_the_learners_checkpoint_age_is_shown():
    book = StatusBook()
    book.take("run/metrics/learner/0", _metrics("learner", "0", policy_version=5, **{"learner/checkpoint_age_s": 42.0}))
    snap, table, line = _shown(book)
    assert snap["checkpoint_age_s"] == 42.0 and "checkpoint age s" in table and "checkpoint 42s ago" in line


def test_sendable_metrics_leaves_out_what_the_schema_refuses_instead_of_losing_the_message():
    import numpy as np

    values = wire.sendable_metrics({"loss/policy": float("nan"), "note": "text", "env_steps": np.int64(7),
                                    "rate_per_s": np.float32(2.5), "flag": True, "lens": [1, 2]})
    assert values == {"env_steps": 7, "rate_per_s": 2.5}
    assert wire.decode(_metrics(**values), expect="metrics")["values"] == values
