"""Bus messages: every kind round-trips, and every kind of bad input is refused with a reason."""

import msgpack
import numpy as np
import pytest

from maopose.plumbing import schema
from maopose.plumbing.keys import Keys
from maopose.skeleton import J


def feature_message(**over):
    fields = dict(tick=3, capture_ns=123, camera=1, viewpoint=7, feature=np.ones((21, 14, 24), np.float16),
                  n_people=2, stage_s=0.001)
    fields.update(over)
    return fields


def test_round_trip_keeps_arrays_exactly():
    people = np.random.default_rng(0).normal(size=(4, J, 3))
    payload = schema.encode("pose2d", tick=1, capture_ns=5, camera=0, viewpoint=3, people=people,
                            ids=np.arange(4, dtype=np.int32), id_space=7, stage_s=0.002)
    m = schema.decode("pose2d", payload)
    assert np.array_equal(m["people"], people) and m["people"].dtype == np.float64
    assert m["id_space"] == 7 and list(m["ids"]) == [0, 1, 2, 3]


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "undecodable"),
    (msgpack.packb([1, 2, 3]), "expected a msgpack map"),
    (msgpack.packb({"v": 99, "kind": "feature"}), "schema version 99"),
    (msgpack.packb({"v": schema.SCHEMA_VERSION, "kind": "commit"}), "message kind 'commit'"),
])
def test_undecodable_or_foreign_messages_are_refused(payload, reason):
    with pytest.raises(schema.BadMessage, match=reason):
        schema.decode("feature", payload)


def _tamper(fields, name, value):
    message = msgpack.unpackb(schema.encode("feature", **fields))
    message[name] = value
    return msgpack.packb(message, use_bin_type=True)


def test_wrong_shape_dtype_nan_and_missing_fields_are_refused():
    good = feature_message()
    wrong_shape = schema._pack_value(np.ones((21, 14), np.float16))
    with pytest.raises(schema.BadMessage, match="3 dimensions"):
        schema.decode("feature", _tamper(good, "feature", wrong_shape))
    with pytest.raises(schema.BadMessage, match="dtype float32"):
        schema.decode("feature", _tamper(good, "feature", schema._pack_value(np.ones((21, 14, 24), np.float32))))
    nan = np.ones((21, 14, 24), np.float16)
    nan[0, 0, 0] = np.nan
    with pytest.raises(schema.BadMessage, match="non-finite"):
        schema.decode("feature", _tamper(good, "feature", schema._pack_value(nan)))
    with pytest.raises(schema.BadMessage, match="finite number"):
        schema.decode("feature", _tamper(good, "stage_s", float("nan")))
    message = msgpack.unpackb(schema.encode("feature", **good))
    del message["tick"]
    with pytest.raises(schema.BadMessage, match="missing field 'tick'"):
        schema.decode("feature", msgpack.packb(message))
    with pytest.raises(schema.BadMessage, match="unreadable array"):
        schema.decode("feature", _tamper(good, "feature", {"__nd__": True, "dtype": "<f2", "shape": [2, 2],
                                                           "data": b"123"}))


def test_named_dimensions_must_agree_and_senders_cannot_send_bad_messages():
    with pytest.raises(schema.BadMessage, match="disagrees"):
        schema.encode("truth", tick=0, capture_ns=0, joints_cm=np.zeros((3, J, 3)), valid=np.ones((4, J), bool),
                      stage_s=0.0)
    with pytest.raises(schema.BadMessage, match="non-finite"):
        schema.encode("feature", **feature_message(feature=np.full((21, 14, 24), np.inf, np.float16)))


def test_missing_joints_travel_as_zero_confidence():
    points = np.array([[1.0, 2.0, 0.9], [np.nan, np.nan, 0.0]])
    wire = schema.joints_to_wire(points)
    assert np.isfinite(wire).all()
    back = schema.joints_from_wire(wire)
    assert np.array_equal(back[0], points[0]) and np.isnan(back[1, :2]).all()


def test_keys_name_every_kind():
    k = Keys("lab")
    assert k.frame(3) == "lab/frame/3" and k.plan(2) == "lab/agent/2/plan"
    assert k.kind_of(k.world_state) == "world_state"
    assert [k.kind_of(x) for x in (k.frame(1), k.feature(0), k.pose2d(4), k.ready(1), k.plan(1), k.planned(0),
                                    k.commit, k.truth, k.pose3d, k.quality, k.eval, "lab/other")] == \
        ["frame", "feature", "pose2d", "ready", "plan_reply", "planned", "commit", "truth", "pose3d", "quality",
         "eval", None]


def test_thousands_of_generated_bad_messages_are_refused_and_counted_never_a_crash():
    """A bounded sample of `maopose bench fuzz` (which sends 10,000 a kind): every kind's decoder."""
    pytest.importorskip("hypothesis")
    from maopose.fuzz import fuzz

    for kind, r in fuzz(100).items():
        assert r["crashes"] == 0, (kind, r["first_crash"])
        assert r["sent"] >= 80 and r["counted"] + r["accepted"] == r["sent"], (kind, r)
        assert r["counted"] > 0.8 * r["sent"], (kind, r)  # bad, nearly all: a valid one is by chance


def test_a_pose2d_with_identities_out_of_range_is_refused():
    from maopose.fuzz import good_fields

    fields = good_fields("pose2d")
    schema.decode("pose2d", schema.encode("pose2d", **fields))
    with pytest.raises(schema.BadMessage, match="pose2d.ids: expected identities 0 to"):
        schema.encode("pose2d", **dict(fields, ids=np.array([0, 7], np.int32)))
    schema.encode("pose2d", **dict(fields, ids=np.array([-1, -1], np.int32), id_space=0))  # a CNN's: unknown
