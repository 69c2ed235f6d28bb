"""Wire messages: versioned msgpack maps, defined here and nowhere else.

Every message has ``schema`` (name/version), ``sender`` (role: ``"0"``, ``"1"``, ``"2"``,
``"field"``, ``"launcher"``, ...), ``seq`` (the sender's sequence number on that key) and
``stamp`` (simulated seconds of the run); most also carry ``wall`` (the sender's Unix time, s)
so that delivery latency can be measured on one machine. Decoding validates types, shapes and
finiteness and raises :class:`MessageError`; receivers count and drop bad messages.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import msgpack

STATE = "triseek.state/1"
FIELD_QUERY = "triseek.field_query/1"
FIELD_SAMPLE = "triseek.field_sample/1"
FIELD_ERROR = "triseek.field_error/1"
CONTROL = "triseek.control/1"
DIAG = "triseek.diag/1"
LOG = "triseek.log/1"

SCHEMAS = (STATE, FIELD_QUERY, FIELD_SAMPLE, FIELD_ERROR, CONTROL, DIAG, LOG)


class MessageError(ValueError):
    """A payload that is not a valid triseek message; the text says what was wrong."""


@dataclass(frozen=True)
class State:
    """Agent ``sender``'s state at step ``step``: position ``(x, y)`` m and the measurement taken
    there; ``gradient`` is the sender's estimate g (eq. g) when it has one (leader mode)."""

    sender: str
    seq: int
    step: int
    stamp: float
    position: tuple[float, float]
    measurement: float
    gradient: tuple[float, float] | None = None
    wall: float = 0.0


@dataclass(frozen=True)
class FieldQuery:
    sender: str
    seq: int
    stamp: float
    position: tuple[float, float]


@dataclass(frozen=True)
class FieldSample:
    sender: str
    seq: int
    stamp: float
    position: tuple[float, float]
    value: float


@dataclass(frozen=True)
class Control:
    """Launcher commands: ``start`` with the common start time (Unix s), or ``stop``."""

    sender: str
    seq: int
    stamp: float
    command: str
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


#: The schema name of each message class.
SCHEMA_OF = {State: STATE, FieldQuery: FIELD_QUERY, FieldSample: FIELD_SAMPLE, Control: CONTROL,
             Diag: DIAG, Log: LOG}


# -- encoding -------------------------------------------------------------------------------------


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def encode(msg) -> bytes:
    """msgpack bytes of any message dataclass above: its fields plus ``schema``."""
    schema = SCHEMA_OF.get(type(msg))
    if schema is None:
        raise TypeError(f"not a triseek message: {type(msg).__name__}")
    return _pack({"schema": schema, **dataclasses.asdict(msg)})  # tuples pack as arrays


def encode_field_error(seq: int, stamp: float, error: str) -> bytes:
    return _pack({"schema": FIELD_ERROR, "sender": "field", "seq": seq, "stamp": stamp, "error": error})


# -- decoding -------------------------------------------------------------------------------------


def decode(payload: bytes):
    """Decode and validate any triseek message; raises :class:`MessageError`."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types
        raise MessageError(f"not msgpack: {type(err).__name__}: {err}") from None
    if not isinstance(d, dict):
        raise MessageError(f"expected a map, got {type(d).__name__}")
    schema = d.get("schema")
    if schema not in SCHEMAS:
        raise MessageError(f"unknown schema {schema!r}")
    sender = _str(d, "sender")
    seq = _int(d, "seq")
    stamp = _num(d, "stamp")
    if schema == STATE:
        grad = d.get("gradient")
        return State(sender, seq, _int(d, "step"), stamp, _vec(d, "position"), _num(d, "measurement"),
                     None if grad is None else _vec(d, "gradient"), _num(d, "wall"))
    if schema == FIELD_QUERY:
        return FieldQuery(sender, seq, stamp, _vec(d, "position"))
    if schema == FIELD_SAMPLE:
        return FieldSample(sender, seq, stamp, _vec(d, "position"), _num(d, "value"))
    if schema == FIELD_ERROR:
        raise MessageError(f"field service error: {_str(d, 'error')}")
    if schema == CONTROL:
        cmd = _str(d, "command")
        if cmd not in ("start", "stop"):
            raise MessageError(f"unknown control command {cmd!r}")
        return Control(sender, seq, stamp, cmd, _num(d, "start_wall"))
    if schema == DIAG:
        stats = d.get("stats")
        if not isinstance(stats, dict):
            raise MessageError("stats: expected a map")
        return Diag(sender, seq, stamp, stats)
    return Log(sender, seq, stamp, _str(d, "level"), _str(d, "text"))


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


def _num(d, key) -> float:
    v = d.get(key)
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
