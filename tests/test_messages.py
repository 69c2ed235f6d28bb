"""Wire messages and keys: round trips, and every malformed payload named and rejected."""

import dataclasses
import hashlib
import itertools
import json
import math
import types
import typing

import msgpack
import pytest

from common import keys, messages
from common.io.trace import JSON_SCHEMAS, json_schema
from common.io.transport import key_matches


@pytest.mark.parametrize("msg", [
    messages.State("1", 7, 7, 0.7, (1.0, -2.5), 998.2, None, 1700000000.5),
    messages.State("0", 3, 3, 0.3, (1.0, 2.0), 3.0, (0.1, -0.2), 0.0),
    messages.State("2", 4, 4, 0.4, (1.0, 2.0), 3.0, None, 0.0, (-0.5, 1.25)),
    messages.FieldQuery("2", 1, 0.0, (3.0, 4.0)),
    messages.FieldSample("field", 9, 0.9, (3.0, 4.0), 12.5),
    messages.Control("launcher", 1, 0.0, "start", 1700000000.25),
    messages.Diag("0", 1, 50.0, {"steps": 500, "status": "ok"}),
    messages.Log("field", 4, 1.0, "info", "hello"),
    messages.Tick("launcher", 5, 0.4, {"0": 3, "1": 3, "2": 2}, [], [["2", 1.5]]),
    messages.Tick("launcher", 6, 0.5, {"0": 3, "1": 3, "2": 3}, [], [], False, {"0": 4, "1": 4, "2": 4}),
    messages.Done("1", 6, 0.5, 4, 0.6, False, [0.6, 1]),
    messages.Done("2", 7, 0.5, 4, None, True),
    messages.Tick("launcher", 7, 0.6, {"0": 4, "1": 4, "2": 4}, [], [], False, {"0": 5, "1": 5, "2": 5}, 12.0),
    messages.Tick("launcher", 8, 0.6, {"0": 4}, [], [], False, {"0": 5}, math.inf),  # free to the steps' end
    messages.Done("0", 8, 11.9, 123, 12.0, False, [12.0, 1], 113),
])
def test_round_trip(msg):
    assert messages.decode(messages.encode(msg)) == msg


def test_a_state_without_a_leader_stamp_encodes_as_before_the_field_existed():
    msg = messages.State("2", 4, 4, 0.4, (1.0, 2.0), 3.0, None, 0.5, (-0.5, 1.25))
    old = msgpack.packb({"schema": messages.STATE, "sender": "2", "seq": 4, "step": 4, "stamp": 0.4,
                         "position": [1.0, 2.0], "measurement": 3.0, "gradient": None, "wall": 0.5,
                         "velocity": [-0.5, 1.25]}, use_bin_type=True)
    assert messages.encode(msg) == old and messages.decode(old) == msg
    stamped = dataclasses.replace(msg, leader_stamp=0.3)
    assert messages.decode(messages.encode(stamped)) == stamped
    with pytest.raises(messages.MessageError, match="leader_stamp"):
        messages.decode(msgpack.packb({**msgpack.unpackb(old), "leader_stamp": math.nan}))


def _state(**over):
    d = {"schema": messages.STATE, "sender": "1", "seq": 1, "step": 1, "stamp": 0.1,
         "position": [0.0, 1.0], "measurement": 2.0, "gradient": None, "wall": 0.0}
    d.update(over)
    return msgpack.packb(d)


@pytest.mark.parametrize("payload,expected", [
    (b"\xc1", "not msgpack"),
    (msgpack.packb([1, 2]), "expected a map"),
    (msgpack.packb({"schema": "x/9"}), "unknown schema"),
    (_state(position=[0.0]), "position"),
    (_state(position=[0.0, math.nan]), "finite"),
    (_state(measurement=math.inf), "measurement"),
    (_state(velocity=[1.0, math.inf]), "velocity"),
    (_state(velocity="fast"), "velocity"),
    (_state(seq=-1), "seq"),
    (_state(step=True), "step"),
    (_state(sender=1), "sender"),
    (_state(gradient=[1.0, "x"]), "gradient"),
    (msgpack.packb({"schema": messages.CONTROL, "sender": "l", "seq": 1, "stamp": 0.0, "command": "explode",
                    "start_wall": 0.0}), "control command"),
    (messages.encode_field_error(1, 0.0, "bad query"), "field service error"),
    (msgpack.packb({"schema": messages.TICK, "sender": "l", "seq": 1, "stamp": 0.0, "sent": {}, "crashed": [],
                    "paused": [], "final": False, "early": {"0": -1}}), "early"),
    (msgpack.packb({"schema": messages.TICK, "sender": "l", "seq": 1, "stamp": 1.0, "sent": {}, "crashed": [],
                    "paused": [], "final": False, "early": {"0": 1}, "free_until": 0.5}), "free_until"),
    (msgpack.packb({"schema": messages.TICK, "sender": "l", "seq": 1, "stamp": 1.0, "sent": {}, "crashed": [],
                    "paused": [], "final": False, "early": None, "free_until": 5.0}), "free_until"),
    (msgpack.packb({"schema": messages.TICK, "sender": "l", "seq": 1, "stamp": 1.0, "sent": {}, "crashed": [],
                    "paused": [], "final": False, "early": {}, "free_until": math.nan}), "free_until"),
    (msgpack.packb({"schema": messages.DONE, "sender": "0", "seq": 1, "stamp": 0.0, "sent": 2, "wake": 0.1,
                    "finished": False, "ahead": None, "free": -2}), "free"),
    (msgpack.packb({"schema": messages.DONE, "sender": "0", "seq": 1, "stamp": 0.0, "sent": 2, "wake": 0.1,
                    "finished": False, "ahead": [0.1, 3]}), "ahead"),
    (msgpack.packb({"schema": messages.DONE, "sender": "0", "seq": 1, "stamp": 0.0, "sent": 2, "wake": 0.1,
                    "finished": False, "ahead": [math.inf, 1]}), "ahead"),
])
def test_malformed_payloads_are_rejected_with_a_reason(payload, expected):
    with pytest.raises(messages.MessageError, match=expected):
        messages.decode(payload)


def test_keys_are_built_in_one_place():
    assert keys.state("r1", 2) == "triseek/r1/agent/2/state"
    assert keys.field_sample("r1") == "triseek/r1/field/sample"
    assert keys.alive("r1", "recorder") == "triseek/r1/alive/recorder"
    assert key_matches(keys.everything("r1"), keys.state("r1", 0))
    assert key_matches(keys.all_states("r1"), keys.state("r1", 1))
    assert not key_matches(keys.all_states("r1"), keys.diag("r1", 1))
    assert not key_matches(keys.everything("r1"), keys.state("r2", 1))
    for bad in ("a/b", "x*", "", "r$1", ".", "..", "-run", ".hidden"):  # also a folder name, never an option
        with pytest.raises(ValueError, match="run id"):
            keys.state(bad, 0)


def test_reports_round_trip_and_bad_rows_are_rejected():
    rep = messages.Report("1", 3, 5.0, [messages.ReceivedRow("0", 7, 0.7, 0.71), messages.ReceivedRow("field", 8, 0.8, 0.8)],
                          [messages.StepRow(7, 1.0, 2.0, 0.1, -0.2, 0.0, 1, 8),
                           messages.StepRow(8, 1.0, 2.0, None, None, None, 0, 9)])
    back = messages.decode(messages.encode(rep))
    assert back == rep and back.steps[1].gx is None and back.received[0].sender == "0"  # typed rows
    for received, steps in (([["0", -1, 0.0, 0.0]], []), ([["0", 1, float("nan"), 0.0]], []),
                            ([[0, 1, 0.0, 0.0]], []), ([["0", 1, 0.0]], []), ([], [[1, None, 2.0, 0.1, 0.1, 0.0, 1, 1]]),
                            ([], [[1, 1.0, 2.0, 0.1, None, 0.0, 1, 1]]), ([], [[1, 1.0, 2.0, 0.1, 0.1, 0.0]]),
                            ("rows", [])):
        payload = msgpack.packb({"schema": messages.REPORT, "sender": "1", "seq": 1, "stamp": 0.0,
                                 "received": received, "steps": steps})
        with pytest.raises(messages.MessageError):
            messages.decode(payload)


# -- one spelling of each message's fields: the dataclasses -----------------------------------------

#: sha256 of the JSON Schema records of every message schema, in :data:`messages.SCHEMAS` order:
#: the schema records a trace carries (deriving them must not change a byte).
SCHEMA_RECORDS_SHA256 = "a3848fe98d9449428bfcddeee822beeec4fbfc28741f1254a3c9d1009edc452e"
#: ... and those every trace carried before the state's optional ``leader_stamp``: the same
#: records without that one property.
SCHEMA_RECORDS_BEFORE_LEADER_STAMP_SHA256 = "49b79c8afda66d4d615178d9e8b7e7edfdb61df733fb01a1cd32edb1ed4fd151"

#: Values the decoders' checks constrain beyond the field's type.
_CONSTRAINED = {(messages.Control, "command"): "stop",
                (messages.Netem, "stats"): {"links": {"0->1": {"lost": 1}}},
                (messages.Done, "ahead"): [0.25, 1]}  # [t, n] with n <= sent


def _full(cls, n=None):
    """A ``cls`` with every field set to a value of its type, each different and none its default."""
    n = itertools.count(1) if n is None else n
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)] if dataclasses.is_dataclass(cls) else list(cls._fields)
    return cls(**{name: _CONSTRAINED[(cls, name)] if (cls, name) in _CONSTRAINED else _value(hints[name], n)
                  for name in names})


def _value(kind, n):
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (types.UnionType, typing.Union):
        return _value(args[0], n)
    if kind is bool:
        return True
    if kind is str:
        return f"s{next(n)}"
    if kind is int:
        return next(n)
    if kind is float:
        return next(n) + 0.5  # increasing: a later field (free_until) is after the stamp
    if kind == tuple[float, float]:
        return (_value(float, n), _value(float, n))
    if kind is dict:
        return {_value(str, n): _value(int, n)}
    if kind is list:
        return [_value(str, n)]
    if origin is list and args[0] is list:  # [role, until] pairs
        return [[_value(str, n), _value(float, n)]]
    if origin is list:  # rows
        return [_full(args[0], n)]
    raise TypeError(f"no sample value for {kind!r}")


@pytest.mark.parametrize("cls", list(messages.SCHEMA_OF), ids=lambda c: c.__name__)
def test_both_decoders_take_every_field_of_the_dataclass(cls, monkeypatch):
    # a field added to a dataclass and not to a decoder (or put in another position) fails here
    msg = _full(cls)
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            assert getattr(msg, f.name) != f.default, f"{cls.__name__}.{f.name}: the sample must not be the default"
    schema = messages.SCHEMA_OF[cls]
    fast = messages._FAST.get(schema)
    if fast is not None:
        assert fast(msgpack.unpackb(messages.encode(msg))) == msg  # the fast path, not its fallback
    assert messages.decode(messages.encode(msg)) == msg
    monkeypatch.setattr(messages, "_FAST", {})
    assert messages.decode(messages.encode(msg)) == msg  # the slow decoder


@pytest.mark.parametrize("cls", list(messages.SCHEMA_OF), ids=lambda c: c.__name__)
def test_json_schemas_are_the_dataclass_fields_in_wire_order(cls):
    props = JSON_SCHEMAS[messages.SCHEMA_OF[cls]]
    names = [f.name for f in dataclasses.fields(cls)]
    assert list(props) == ["schema", *messages.HEAD, *(n for n in names if n not in messages.HEAD)]
    assert set(msgpack.unpackb(messages.encode(_full(cls)))) == set(props)


def test_the_schema_records_are_the_ones_traces_carry():
    records = [json_schema(name) for name in messages.SCHEMAS]
    assert hashlib.sha256(b"".join(records)).hexdigest() == SCHEMA_RECORDS_SHA256
    before = [json.loads(r) for r in records]
    del before[messages.SCHEMAS.index(messages.STATE)]["properties"]["leader_stamp"]
    assert hashlib.sha256(b"".join(json.dumps(r).encode() for r in before)).hexdigest() \
        == SCHEMA_RECORDS_BEFORE_LEADER_STAMP_SHA256
    head = json.loads(json_schema(messages.FIELD_ERROR))["properties"]
    assert list(head) == ["schema", *messages.HEAD]
    for record in records:
        assert list(json.loads(record)["properties"])[:len(head)] == list(head)


def test_every_message_schema_has_one_key_family_and_its_sender_names_the_key():
    carried = [s for p in keys.PUBLICATIONS for s in p.carries]
    assert sorted(carried) == sorted(messages.SCHEMAS)  # each schema on one family of keys
    assert keys.expected_key(messages.STATE, "1") == "agent/1/state"
    assert keys.expected_key(messages.DIAG, "field") == "field/diag"
    assert keys.expected_key(messages.FIELD_QUERY, "2") == keys.expected_key(messages.FIELD_SAMPLE, "field") \
        == "field/sample"
    assert keys.expected_key(messages.CONTROL, "launcher") == "control"
    assert keys.expected_key(messages.STATE, "field") is None and keys.expected_key(messages.LOG, "router") is None
    root = keys.run_root("r1") + "/"
    for key, (role, _how) in keys.publications("r1").items():
        for p in keys.PUBLICATIONS:
            if p.roles and key in {p.key("r1", r) for r in p.roles} and p.owner is None:
                assert all(keys.expected_key(s, role) == key[len(root):] for s in p.carries), key


_STATE_WIRE = {"schema": messages.STATE, "sender": "1", "seq": 7, "step": 7, "stamp": 0.7, "position": [1.5, -2.0],
               "measurement": 0.25, "gradient": [0.1, 0.2], "wall": 12.5, "velocity": [0.3, 0.4], "leader_stamp": 0.6}


@pytest.mark.parametrize("change", [
    {}, {"gradient": None, "velocity": None, "leader_stamp": None}, {"position": [1, 2]}, {"stamp": 1},
    {"position": [math.nan, 0.0]}, {"measurement": math.inf}, {"gradient": [-math.inf, 0.0]}, {"leader_stamp": math.nan},
    {"position": [1e308, 1e308]}, {"velocity": [1e308, 1e308]}, {"wall": 2 ** 64 - 1}, {"position": [2 ** 63, 0.0]},
    {"position": [True, 0.0]}, {"seq": True}, {"seq": -1}, {"step": 1.0}, {"position": [1.0, 2.0, 3.0]},
    {"position": {"x": 1.0, "y": 2.0}}, {"position": "ab"}, {"gradient": [1.0]}, {"velocity": {"a": 1, "b": 2}},
    {"sender": 1}, {"position": None}, {"wall": None}, {"leader_stamp": "0.6"},
], ids=repr)
def test_the_fast_state_decoder_decides_as_the_general_one(change, monkeypatch):
    """Whatever a state carries, the inline checks accept what the general decoder accepts, and
    make the same message of it; the rest they leave to it."""
    d = {**_STATE_WIRE, **change}
    payload = msgpack.packb({k: v for k, v in d.items() if not (v is None and k == "leader_stamp")}, use_bin_type=True)

    def outcome():
        messages._last = (None, None)  # no answer from the last decode's cache
        try:
            return repr(messages.decode(payload))  # repr: 1 == 1.0, but a float encodes apart from an int
        except messages.MessageError as err:
            return type(err)

    fast = outcome()
    monkeypatch.setattr(messages, "_FAST", {})
    assert outcome() == fast
