"""Wire messages: versioned msgpack maps, defined here and nowhere else.

Every message has ``schema`` (name/version), ``sender`` (role: ``"0"``, ``"1"``, ``"2"``,
``"field"``, ``"launcher"``, ...), ``seq`` (the sender's sequence number on that key) and
``stamp`` (simulated seconds of the run); most also carry ``wall`` (the sender's Unix time, s)
so that delivery latency can be measured on one machine. Decoding validates types, shapes and
finiteness and raises :class:`MessageError`; receivers count and drop bad messages.

The dataclasses are the one spelling of each message's fields: :func:`encode` writes their
fields, the JSON Schemas of a trace's schema records (:func:`common.io.trace.format.json_schema`)
and the report rows' cell kinds are derived from them, and a test holds the decoders to them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import dataclass, field
from typing import NamedTuple

import msgpack

from common import roster

STATE = "triseek.state/1"
FIELD_QUERY = "triseek.field_query/1"
FIELD_SAMPLE = "triseek.field_sample/1"
FIELD_ERROR = "triseek.field_error/1"
CONTROL = "triseek.control/1"
DIAG = "triseek.diag/1"
LOG = "triseek.log/1"
REPORT = "triseek.report/1"
TICK = "triseek.tick/1"
DONE = "triseek.done/1"
NETEM = "triseek.netem/1"

SCHEMAS = (STATE, FIELD_QUERY, FIELD_SAMPLE, FIELD_ERROR, CONTROL, DIAG, LOG, REPORT, TICK, DONE, NETEM)

#: The fields every message starts with on the wire (after ``schema``).
HEAD = ("sender", "seq", "stamp")
#: What a :class:`Control` may command.
CONTROL_COMMANDS = ("start", "stop")
#: The largest state a receiver decodes (bytes): a :class:`State` is some 150 bytes, so a larger
#: payload on a state key is no state; it is dropped and counted unread (and kept cut to this).
STATE_MAX_BYTES = 4096


def _json(schema: dict, **kw):
    """A dataclass field whose JSON Schema is ``schema``, where its type does not say enough."""
    return field(metadata={"json": schema}, **kw)


def _unsent_when_none():
    """An optional field added after messages without it were recorded: ``None`` is not sent,
    so a message without it encodes byte for byte as it did before the field existed."""
    return field(default=None, metadata={"unsent_when_none": True})


class MessageError(ValueError):
    """A payload that is not a valid triseek message; the text says what was wrong."""


@dataclass(frozen=True)
class State:
    """Agent ``sender``'s state at step ``step``: position ``(x, y)`` m and the measurement taken
    there; ``gradient`` is the sender's estimate g (eq. g) when it has one (leader mode);
    ``velocity`` the velocity it moved with to get there (m/s, ``None`` before its first move),
    from which a receiver predicts where it is now (``[network] compensation = "predict"``);
    ``leader_stamp`` (followers, ``[network] compensation = "throttle"`` only; ``None`` otherwise
    and before their first move, and then not sent) the stamp of the leader state their last move
    was based on -- every later move of theirs is based on one at least as new
    (:mod:`common.law`, the throttle)."""

    sender: str
    seq: int
    step: int
    stamp: float
    position: tuple[float, float]
    measurement: float
    gradient: tuple[float, float] | None = None
    wall: float = 0.0
    velocity: tuple[float, float] | None = None
    leader_stamp: float | None = _unsent_when_none()


@dataclass(frozen=True)
class FieldQuery:
    """A request for f at ``position``; ``seq`` counts the sender's queries from 1."""

    sender: str
    seq: int
    stamp: float
    position: tuple[float, float]
    wall: float = 0.0


@dataclass(frozen=True)
class FieldSample:
    """The field service's answer; ``seq`` counts its replies to that requester from 1."""

    sender: str
    seq: int
    stamp: float
    position: tuple[float, float]
    value: float
    wall: float = 0.0


@dataclass(frozen=True)
class Control:
    """Launcher commands: ``start`` with the common start time (Unix s), or ``stop``."""

    sender: str
    seq: int
    stamp: float
    command: str = _json({"enum": list(CONTROL_COMMANDS)})
    start_wall: float = 0.0


@dataclass(frozen=True)
class Diag:
    """An agent's end-of-run (or periodic) report; ``stats`` is a flat map of numbers/strings."""

    sender: str
    seq: int
    stamp: float
    stats: dict


@dataclass(frozen=True)
class Log:
    sender: str
    seq: int
    stamp: float
    level: str
    text: str


class ReceivedRow(NamedTuple):
    """A message taken off a link: who sent it, its ``seq``, the sender's publish time and the
    receiver's receive time (simulated seconds). On the wire: an array of four cells."""

    sender: str
    seq: int
    sent_s: float
    recv_s: float


class StepRow(NamedTuple):
    """What an agent did at one step. On the wire: an array of eight cells.

    ``x, y``: its position at the step (m); ``gx, gy``: the gradient estimate it used (``None``
    when it had none); ``age_s``: the age of the oldest neighbour data it used (simulated s,
    ``None`` without data); ``published``: 1 if its step state was published (0 after a failed
    field query); ``queries``: field queries issued so far."""

    step: int
    x: float
    y: float
    gx: float | None
    gy: float | None
    age_s: float | None
    published: int
    queries: int


@dataclass(frozen=True)
class Report:
    """What a process received and what it did, in batches (agents every few steps, the field
    service every few queries, and once more at the end).

    ``received``: a :class:`ReceivedRow` per message taken off a link; ``steps`` (agents): a
    :class:`StepRow` per step."""

    sender: str
    seq: int
    stamp: float
    received: list[ReceivedRow]
    steps: list[StepRow]


@dataclass(frozen=True)
class Tick:
    """The lockstep coordinator's word: run superstep ``seq`` at simulated time ``stamp``.

    ``sent``: per agent, how many states it has published up to the end of the last superstep
    (a receiver takes exactly those before it runs: termination detection by counts, no
    timeouts); ``crashed``: agents crashed at this instant; ``paused``: ``[role, until]`` of
    agents paused from this instant; ``final``: the run is over (take what was sent, report, exit);
    ``early``: ``None``, or per agent the count to take after a first run at this instant -- the
    states published ahead for it (:class:`Done` ``ahead``), taken where the superstep they
    stand for would have ended, then the agents run again: one superstep for two;
    ``free_until``: ``None``, or (with ``early``) a time (``inf``: none) before which the agents
    go on through the following instants on their own, each one superstep like this one, taking
    one state per live peer per instant, and answer once (:class:`Done` ``free``)."""

    sender: str
    seq: int
    stamp: float
    sent: dict
    crashed: list
    paused: list[list]
    final: bool = False
    early: dict | None = None
    free_until: float | None = None


@dataclass(frozen=True)
class Done:
    """A process's answer to tick ``seq``: it ran as far as it could at ``stamp``. ``sent``: its
    states published so far; ``wake``: the earliest simulated time it has anything to do
    (``None``: never); ``finished``: its steps are done; ``ahead``: ``None``, or ``[t, n]``: the
    last ``n`` of ``sent`` are its publication for time ``t``, made ahead of it
    (:mod:`agents.drive.lockstep`) and not to be taken before ``t``; ``free``: how many instants after
    the tick's it went through on its own (:class:`Tick` ``free_until``), ``stamp`` the last."""

    sender: str
    seq: int
    stamp: float
    sent: int
    wake: float | None
    finished: bool
    ahead: list | None = _json({"anyOf": [{"type": "array", "minItems": 2, "maxItems": 2}, {"type": "null"}]},
                               default=None)
    free: int = 0


@dataclass(frozen=True)
class Netem:
    """The packet-level link emulator's counters (:mod:`deploy.netem.emulator`), relayed by the
    launcher about once a second; ``stats["links"]`` maps ``"src->dst"`` to that directed
    link's packets, bytes, delivered, lost, partitioned, queue drops, duplicated, queued now and
    emulated delay p50/p99/max (ms), and on a radio link the ``radio_*`` counters
    (:meth:`deploy.netem.emulator.LinkState.stats`); ``stats["pcap"]`` the capture's packets,
    bytes and snap length; ``stats["final"]`` marks the last."""

    sender: str
    seq: int
    stamp: float
    stats: dict = _json({"type": "object", "properties": {"links": {"type": "object"}}})


#: The schema name of each message class.
SCHEMA_OF = {State: STATE, FieldQuery: FIELD_QUERY, FieldSample: FIELD_SAMPLE, Control: CONTROL,
             Diag: DIAG, Log: LOG, Report: REPORT, Tick: TICK, Done: DONE, Netem: NETEM}


# -- encoding -------------------------------------------------------------------------------------


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def encode(msg) -> bytes:
    """msgpack bytes of any message dataclass above: its fields plus ``schema``."""
    schema = SCHEMA_OF.get(type(msg))
    if schema is None:
        raise TypeError(f"not a triseek message: {type(msg).__name__}")
    # a shallow map (dataclasses.asdict deep-copies every row of a report); tuples pack as arrays
    d = {"schema": schema, **{name: getattr(msg, name) for name in _field_names(type(msg))}}
    for name in _unsent_names(type(msg)):
        if d[name] is None:
            del d[name]
    return _pack(d)


@functools.cache
def _field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


@functools.cache
def _unsent_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("unsent_when_none"))


def peek(payload: bytes) -> tuple[str, int, float]:
    """``(sender, seq, wall)`` of a wire message, without validating the rest (the receiver does
    that); ``("", 0, 0.0)`` for garbage, which the network layer passes on faultless to be
    counted and dropped by the receiver."""
    try:
        d = msgpack.unpackb(payload)
        sender, seq, wall = d.get("sender"), d.get("seq"), d.get("wall", 0.0)
        if (type(sender) is str and type(seq) is int and seq >= 0 and type(wall) in _REAL
                and math.isfinite(wall)):
            return sender, seq, float(wall)
    except Exception:  # not msgpack, not a map: the receiver will count and drop it
        pass
    return "", 0, 0.0


def encode_field_error(seq: int, stamp: float, error: str) -> bytes:
    return _pack({"schema": FIELD_ERROR, "sender": roster.FIELD, "seq": seq, "stamp": stamp, "error": error})


# -- decoding -------------------------------------------------------------------------------------


#: ``(payload, message)`` of the last decode: the in-process bus hands one bytes object to
#: every receiver. Rebound as one tuple, so threads never see a payload with another's message.
_last: tuple = (None, None)


def decode(payload: bytes):
    """Decode and validate any triseek message; raises :class:`MessageError`."""
    global _last
    last = _last
    if payload is last[0]:  # the same (immutable) bytes object as the last call: same message
        return last[1]
    msg = _decode(payload)
    _last = (payload, msg)
    return msg


def _decode(payload: bytes):
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types
        raise MessageError(f"not msgpack: {type(err).__name__}: {err}") from None
    if not isinstance(d, dict):
        raise MessageError(f"expected a map, got {type(d).__name__}")
    schema = d.get("schema")
    if schema not in SCHEMAS:
        raise MessageError(f"unknown schema {schema!r}")
    fast = _FAST.get(schema)
    if fast is not None:  # the hot messages, well formed: checked inline
        msg = fast(d)
        if msg is not None:
            return msg
    sender = _str(d, "sender")
    seq = _int(d, "seq")
    stamp = _num(d, "stamp")
    if schema == STATE:
        grad, vel, lead = d.get("gradient"), d.get("velocity"), d.get("leader_stamp")
        return State(sender, seq, _int(d, "step"), stamp, _vec(d, "position"), _num(d, "measurement"),
                     None if grad is None else _vec(d, "gradient"), _num(d, "wall"),
                     None if vel is None else _vec(d, "velocity"), None if lead is None else _num(d, "leader_stamp"))
    if schema == FIELD_QUERY:
        return FieldQuery(sender, seq, stamp, _vec(d, "position"), _num(d, "wall", 0.0))
    if schema == FIELD_SAMPLE:
        return FieldSample(sender, seq, stamp, _vec(d, "position"), _num(d, "value"), _num(d, "wall", 0.0))
    if schema == FIELD_ERROR:
        raise MessageError(f"field service error: {_str(d, 'error')}")
    if schema == CONTROL:
        cmd = _str(d, "command")
        if cmd not in CONTROL_COMMANDS:
            raise MessageError(f"unknown control command {cmd!r}")
        return Control(sender, seq, stamp, cmd, _num(d, "start_wall"))
    if schema == DIAG:
        stats = d.get("stats")
        if not isinstance(stats, dict):
            raise MessageError("stats: expected a map")
        return Diag(sender, seq, stamp, stats)
    if schema == NETEM:
        stats = d.get("stats")
        links = stats.get("links") if isinstance(stats, dict) else None
        if not (isinstance(links, dict) and all(type(k) is str and isinstance(v, dict) for k, v in links.items())):
            raise MessageError("stats: expected a map with links: a map of link -> counters")
        return Netem(sender, seq, stamp, stats)
    if schema == REPORT:
        steps = _rows(d, "steps", _STEP_ROW)
        if any((row[3] is None) != (row[4] is None) for row in steps):
            raise MessageError("steps: gx and gy must both be numbers or both null")
        return Report(sender, seq, stamp, list(map(_MAKE_RECEIVED, _rows(d, "received", _RECEIVED_ROW))),
                      list(map(_MAKE_STEP, steps)))
    if schema == TICK:
        sent, crashed, paused, final = d.get("sent"), d.get("crashed"), d.get("paused"), d.get("final")
        if not (isinstance(sent, dict) and all(type(k) is str and type(v) is int and v >= 0 for k, v in sent.items())):
            raise MessageError("sent: expected a map of role -> count")
        if not (isinstance(crashed, list) and all(type(r) is str for r in crashed)):
            raise MessageError("crashed: expected a list of roles")
        if not (isinstance(paused, list) and all(type(p) is list and len(p) == 2 and type(p[0]) is str and _ok(p[1])
                                                 for p in paused)):
            raise MessageError("paused: expected [role, until] pairs")
        if type(final) is not bool:
            raise MessageError("final: expected true or false")
        early = d.get("early")
        if not (early is None or (isinstance(early, dict)
                                  and all(type(k) is str and type(v) is int and v >= 0 for k, v in early.items()))):
            raise MessageError("early: expected null or a map of role -> count")
        free_until = d.get("free_until")
        if not (free_until is None or (early is not None and type(free_until) in _REAL
                                       and free_until > stamp)):  # inf: no end but the steps'
            raise MessageError("free_until: expected null, or with early a time after the stamp")
        return Tick(sender, seq, stamp, sent, crashed, paused, final, early,
                    None if free_until is None else float(free_until))
    if schema == DONE:
        wake, finished, ahead = d.get("wake"), d.get("finished"), d.get("ahead")
        if type(finished) is not bool:
            raise MessageError("finished: expected true or false")
        sent = _int(d, "sent")
        if not (ahead is None or (type(ahead) is list and len(ahead) == 2 and _ok(ahead[0]) and type(ahead[1]) is int
                                  and 0 <= ahead[1] <= sent)):
            raise MessageError("ahead: expected null or [time, count] with 0 <= count <= sent")
        free = d.get("free", 0)
        if not (type(free) is int and free >= 0):
            raise MessageError("free: expected a count of instants >= 0")
        return Done(sender, seq, stamp, sent, None if wake is None else _num(d, "wake"), finished, ahead, free)
    return Log(sender, seq, stamp, _str(d, "level"), _str(d, "text"))


#: The types of a JSON number on the wire (``bool`` is neither).
_REAL = (float, int)


def _ok(v) -> bool:
    return type(v) in _REAL and math.isfinite(v)


def _ok_vec(v) -> bool:
    return type(v) is list and len(v) == 2 and _ok(v[0]) and _ok(v[1])


def _head_ok(d) -> bool:
    seq = d.get("seq")
    return type(d.get("sender")) is str and type(seq) is int and seq >= 0 and _ok(d.get("stamp"))


_new = object.__new__


def _made(cls, fields: dict):
    """A ``cls`` holding ``fields`` (every field of it), made without the frozen ``__init__``'s
    ``object.__setattr__`` per field, which is most of a decode: the decoders below run for every
    message every receiver takes. Equal to ``cls(**fields)`` (tests/test_messages.py)."""
    obj = _new(cls)
    obj.__dict__.update(fields)
    return obj


def _fast_state(d):
    """A well-formed state, checked inline; ``None`` for anything else (the general decoder then
    decides, and says what is wrong). The numbers are checked finite through their sum: a sum that
    is not finite (a NaN or an infinity among them, or finite numbers that overflow together)
    goes to the general decoder."""
    try:
        sender, seq, step, stamp, (x, y), m, w = (d["sender"], d["seq"], d["step"], d["stamp"], d["position"],
                                                  d["measurement"], d["wall"])
        g, v, lead = d.get("gradient"), d.get("velocity"), d.get("leader_stamp")
        if not (type(sender) is str and type(seq) is int and type(step) is int and seq >= 0 and step >= 0
                and type(d["position"]) is list and type(x) in _REAL and type(y) in _REAL and type(m) in _REAL
                and type(stamp) in _REAL and type(w) in _REAL):
            return None
        total = x + y + m + stamp + w
        pairs = []
        for p in (g, v):  # the optional vectors
            if p is not None:
                if not (type(p) is list and len(p) == 2 and type(p[0]) in _REAL and type(p[1]) in _REAL):
                    return None
                total += p[0] + p[1]
                p = (float(p[0]), float(p[1]))
            pairs.append(p)
        g, v = pairs
        if lead is not None:
            if type(lead) not in _REAL:
                return None
            total += lead
            lead = float(lead)
        if not math.isfinite(total):
            return None
    except (KeyError, TypeError, ValueError, OverflowError):
        return None
    return _made(State, {"sender": sender, "seq": seq, "step": step, "stamp": float(stamp),
                         "position": (float(x), float(y)), "measurement": float(m), "gradient": g, "wall": float(w),
                         "velocity": v, "leader_stamp": lead})


def _fast_query(d):
    p, w = d.get("position"), d.get("wall", 0.0)
    if _head_ok(d) and _ok_vec(p) and _ok(w):
        return _made(FieldQuery, {"sender": d["sender"], "seq": d["seq"], "stamp": float(d["stamp"]),
                                  "position": (float(p[0]), float(p[1])), "wall": float(w)})
    return None


def _fast_sample(d):
    p, v, w = d.get("position"), d.get("value"), d.get("wall", 0.0)
    if _head_ok(d) and _ok_vec(p) and _ok(v) and _ok(w):
        return _made(FieldSample, {"sender": d["sender"], "seq": d["seq"], "stamp": float(d["stamp"]),
                                   "position": (float(p[0]), float(p[1])), "value": float(v), "wall": float(w)})
    return None


_FAST = {STATE: _fast_state, FIELD_QUERY: _fast_query, FIELD_SAMPLE: _fast_sample}
_MISSING = object()
#: The cell kinds of the report rows, in order (``float | None``: nullable).
_RECEIVED_ROW = tuple(typing.get_type_hints(ReceivedRow).values())
_STEP_ROW = tuple(typing.get_type_hints(StepRow).values())
#: A row of cells checked by :func:`_rows` as the named tuple (its length checked there too).
_MAKE_RECEIVED = functools.partial(tuple.__new__, ReceivedRow)
_MAKE_STEP = functools.partial(tuple.__new__, StepRow)


_NUMBER_TYPES = frozenset(_REAL)
_NULLABLE_TYPES = _NUMBER_TYPES | {type(None)}


def _finite(cells) -> bool:
    """Whether every cell (each a float or an int) is finite: through their sum, and cell by cell
    only where the sum is not (a NaN or an infinity, or finite cells that overflow together)."""
    try:
        if math.isfinite(sum(cells)):
            return True
    except OverflowError:  # an int too large for a float
        pass
    return all(math.isfinite(c) for c in cells)


def _rows(d, key, kinds) -> list:
    """A list of fixed-length rows whose cells have the given kinds (``float | None``: nullable).

    Checked column by column, on the set of a column's cell types (reports carry thousands of
    cells per second)."""
    rows = d.get(key)
    if not isinstance(rows, list):
        raise MessageError(f"{key}: expected a list of rows, got {type(rows).__name__}")
    n = len(kinds)
    if not rows:
        return rows
    if set(map(type, rows)) != {list} or set(map(len, rows)) != {n}:
        raise MessageError(f"{key}: expected rows of {n} cells")
    for col, kind in zip(zip(*rows), kinds):
        types = set(map(type, col))
        if kind is str:
            ok = types == {str}
        elif kind is int:
            ok = types == {int} and min(col) >= 0
        elif kind is float:
            ok = types <= _NUMBER_TYPES and _finite(col)
        else:  # nullable
            ok = types <= _NULLABLE_TYPES and _finite([c for c in col if c is not None] if type(None) in types else col)
        if not ok:
            raise MessageError(f"{key}: a cell is not {getattr(kind, '__name__', str(kind))}")
    return rows


def _str(d, key) -> str:
    v = d.get(key)
    if not isinstance(v, str):
        raise MessageError(f"{key}: expected a string, got {v!r}")
    return v


def _int(d, key) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise MessageError(f"{key}: expected an integer >= 0, got {v!r}")
    return v


def _num(d, key, default=_MISSING) -> float:
    v = d.get(key)
    if v is None and default is not _MISSING:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MessageError(f"{key}: expected a finite number, got {v!r}")
    return float(v)


def _vec(d, key) -> tuple[float, float]:
    v = d.get(key)
    if not (isinstance(v, list) and len(v) == 2):
        raise MessageError(f"{key}: expected [x, y], got {v!r}")
    out = []
    for e in v:
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
            raise MessageError(f"{key}: expected two finite numbers, got {v!r}")
        out.append(float(e))
    return out[0], out[1]
