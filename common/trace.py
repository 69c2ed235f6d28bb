"""The MCAP trace format of a run: what the recorder writes and how it is read back.

Raw channels: one per Zenoh key (topic = the key), message encoding ``msgpack``, with a
``jsonschema`` schema record per message schema (``triseek.state/1``, ...) describing the map.
``log_time`` is the recorder's receive time and ``publish_time`` the sender's ``stamp``, both in
nanoseconds on the run's simulated timeline; ``sequence`` is the sender's ``seq``. A metadata
record ``triseek`` holds the run id, the resolved scenario (TOML), ``time_scale``, the seed,
triseek's and Zenoh's versions, the git revision where known, the host and the start time; the
scenario file is also attached as ``scenario.toml``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from common import messages

TRACE_FORMAT = "triseek.trace/1"
MESSAGE_ENCODING = "msgpack"

_NUM = {"type": "number"}
_STR = {"type": "string"}
_INT = {"type": "integer", "minimum": 0}
_VEC = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_COMMON = {"schema": _STR, "sender": _STR, "seq": _INT, "stamp": _NUM}

#: JSON Schemas (of the msgpack maps) for the schema records of the raw channels.
JSON_SCHEMAS = {
    messages.STATE: {**_COMMON, "step": _INT, "position": _VEC, "measurement": _NUM,
                     "gradient": {"anyOf": [_VEC, {"type": "null"}]}, "wall": _NUM},
    messages.CONTROL: {**_COMMON, "command": {"enum": ["start", "stop"]}, "start_wall": _NUM},
    messages.DIAG: {**_COMMON, "stats": {"type": "object"}},
    messages.LOG: {**_COMMON, "level": _STR, "text": _STR},
    messages.FIELD_QUERY: {**_COMMON, "position": _VEC},
    messages.FIELD_SAMPLE: {**_COMMON, "position": _VEC, "value": _NUM},
}


def json_schema(name: str) -> bytes:
    props = JSON_SCHEMAS[name]
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name,
                       "type": "object", "properties": props, "required": sorted(_COMMON)}).encode()


class TraceError(ValueError):
    """A file that is not a readable triseek trace; the text says why."""


@dataclass
class TraceContents:
    """Decoded contents of a trace, as the summary and the tests need them."""

    metadata: dict = field(default_factory=dict)
    states: dict = field(default_factory=lambda: defaultdict(dict))  # sender -> step -> State
    diags: dict = field(default_factory=dict)  # sender -> stats
    counts: dict = field(default_factory=lambda: defaultdict(int))  # topic -> messages
    invalid: int = 0
    truncated: bool = False  # an unfinished file, read up to its last complete record
    log_times: dict = field(default_factory=lambda: defaultdict(list))  # topic -> [ns]


def read_trace(path: str | Path) -> TraceContents:
    """Read a trace with the ``mcap`` package's reader and decode the triseek messages."""
    from mcap.exceptions import McapError

    path = Path(path)
    try:
        return _read(path, tolerant=False)
    except (McapError, OSError, EOFError, ValueError) as err:
        first = err
    # An unfinished trace (recorder killed, or still writing): stream it record by record and
    # keep everything up to the first torn record.
    try:
        out = _read(path, tolerant=True)
    except (McapError, OSError, EOFError, ValueError):
        out = None
    if out is None or not out.counts:
        raise TraceError(f"{path}: not a readable MCAP trace: {first}") from None
    out.truncated = True
    return out


def _read(path: Path, tolerant: bool) -> TraceContents:
    from mcap.reader import make_reader

    out = TraceContents()
    with path.open("rb") as f:
        if tolerant:
            _stream(f, out)
            return out
        reader = make_reader(f)
        for meta in reader.iter_metadata():
            if meta.name == "triseek":
                out.metadata = dict(meta.metadata)
        f.seek(0)
        for _schema, channel, msg in make_reader(f).iter_messages():
            _take(out, channel.topic, msg)
    return out


def _stream(f, out: TraceContents) -> None:
    """Record by record with the mcap stream reader, stopping quietly at the first torn record."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    try:
        for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in topics:
                _take(out, topics[record.channel_id], record)
            elif isinstance(record, Metadata) and record.name == "triseek":
                out.metadata = dict(record.metadata)
    except (McapError, EOFError, ValueError):
        pass


def _take(out: TraceContents, topic: str, msg) -> None:
    out.counts[topic] += 1
    out.log_times[topic].append(msg.log_time)
    try:
        decoded = messages.decode(msg.data)
    except messages.MessageError:
        out.invalid += 1
        return
    if isinstance(decoded, messages.State):
        out.states[decoded.sender][decoded.step] = decoded
    elif isinstance(decoded, messages.Diag):
        out.diags[decoded.sender] = decoded.stats
