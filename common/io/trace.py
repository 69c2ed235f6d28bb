"""The MCAP trace format of a run: what the recorder writes and how it is read back.

Raw channels (the ground truth): one per Zenoh key (topic = the key), message encoding
``msgpack``, with a ``jsonschema`` schema record per message schema (``triseek.state/1``, ...)
describing the map. ``log_time`` is the receive time and ``publish_time`` the sender's
``stamp``, both in nanoseconds on the run's simulated timeline; ``sequence`` is the sender's
``seq``. View channels (``json``, Foxglove schemas): see :mod:`common.views`.

Metadata record ``triseek`` (written first, so a trace cut short still has it): ``format``, the
run id, the resolved scenario (TOML), ``time_scale``, the seed, triseek's and Zenoh's versions,
the git revision where known, the host, the ``engine`` (``zenoh`` or ``inproc``); the scenario
file is attached as ``scenario.toml``. Metadata ``triseek.end`` (written by a clean finish):
message counts and the wall start time.
"""

from __future__ import annotations

import json
import os
import socket
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

from mcap.exceptions import McapError

from common import messages, roster, views
from common.io.clock import WallClock

TRACE_FORMAT = "triseek.trace/1"
#: A run folder's trace.
TRACE_FILE = "trace.mcap"
MESSAGE_ENCODING = "msgpack"
#: Payloads that do not decode are kept on the channel ``<key>#invalid`` (no schema).
INVALID_SUFFIX = "#invalid"
_NS_MAX = 2**63 - 1


def _ns(seconds: float) -> int:
    """Nanoseconds for an MCAP time field (unsigned 64 bit): clamped, never an error."""
    if not seconds > 0:
        return 0
    return min(int(round(seconds * 1e9)), _NS_MAX) if seconds < 9.2e9 else _NS_MAX

_NUM = {"type": "number"}
_STR = {"type": "string"}
_INT = {"type": "integer", "minimum": 0}
_VEC = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_COMMON = {"schema": _STR, "sender": _STR, "seq": _INT, "stamp": _NUM}
_ROWS = {"type": "array", "items": {"type": "array"}}

#: JSON Schemas (of the msgpack maps) for the schema records of the raw channels.
JSON_SCHEMAS = {
    messages.STATE: {**_COMMON, "step": _INT, "position": _VEC, "measurement": _NUM,
                     "gradient": {"anyOf": [_VEC, {"type": "null"}]}, "wall": _NUM},
    messages.CONTROL: {**_COMMON, "command": {"enum": ["start", "stop"]}, "start_wall": _NUM},
    messages.DIAG: {**_COMMON, "stats": {"type": "object"}},
    messages.LOG: {**_COMMON, "level": _STR, "text": _STR},
    messages.FIELD_QUERY: {**_COMMON, "position": _VEC, "wall": _NUM},
    messages.FIELD_SAMPLE: {**_COMMON, "position": _VEC, "value": _NUM, "wall": _NUM},
    messages.REPORT: {**_COMMON, "received": _ROWS, "steps": _ROWS},
    # the lockstep clock's protocol is never on a recorded key; kept if it is put on one
    messages.TICK: {**_COMMON, "sent": {"type": "object"}, "crashed": {"type": "array"}, "paused": _ROWS,
                    "final": {"type": "boolean"}},
    messages.DONE: {**_COMMON, "sent": _INT, "wake": {"anyOf": [_NUM, {"type": "null"}]},
                    "finished": {"type": "boolean"}},
    messages.NETEM: {**_COMMON, "stats": {"type": "object", "properties": {"links": {"type": "object"}}}},
}


def json_schema(name: str) -> bytes:
    props = JSON_SCHEMAS.get(name, _COMMON)  # every schema has its entry (a test says so); never a crash
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name,
                       "type": "object", "properties": props, "required": sorted(_COMMON)}).encode()


def run_metadata(run_id: str, scenario_toml: str, time_scale: float, seed: int, engine: str) -> dict:
    """The ``triseek`` metadata record of a trace (all values strings, as MCAP wants)."""
    return {
        "format": TRACE_FORMAT,
        "run_id": run_id,
        "engine": engine,
        "time_scale": repr(float(time_scale)),
        "scenario_toml": scenario_toml,
        "seed": str(seed),
        "git_revision": _git_revision(),
        "triseek_version": version("triseek"),
        "zenoh_version": version("eclipse-zenoh"),
        "host": socket.gethostname(),
    }


class TraceWriter:
    """Writes a run's trace: ``mcap.writer.Writer`` with schemas and channels registered on
    first use, the raw messages, the Foxglove views made from them, and the metadata.

    ``add(key, payload, log_s)`` takes a wire message received at simulated time ``log_s``;
    ``add_wire`` one received at a Unix time (the recorder's case: converted with the start
    time of the run's ``start`` control message). ``flush()`` ends the current chunk, so a crash
    loses only what came after it.
    """

    def __init__(self, path: Path, run_id: str, scenario, time_scale: float | None = None,
                 engine: str = "zenoh", with_views: bool = True, flush_every_sim_s: float | None = None,
                 bound: dict | None = None, stamp_time: bool = False, views_at_finish: bool = False):
        from mcap.writer import CompressionType, Writer

        from common.scenario import to_toml

        self.path = Path(path)
        try:
            self.file = self.path.open("xb")  # never over another run's trace
        except FileExistsError:
            raise TraceError(f"{self.path}: a file is already there; a trace is never written over") from None
        # Uncompressed on purpose: zstd compression of a chunk holds the GIL, which stalls this
        # process's Zenoh callbacks, and with the low-latency transport that back-pressure
        # reached the agents' publishers (measured: 23 deadline misses in a 40 s run at
        # time_scale 2 with zstd, 0-6 without). `triseek trace recover --compress` compresses.
        self.writer = Writer(self.file, compression=CompressionType.NONE, chunk_size=1 << 20)
        self.writer.start(profile="", library=f"triseek {version('triseek')}")
        self.run_id, self.scenario = run_id, scenario
        self.time_scale = float(time_scale if time_scale is not None else scenario.run.time_scale)
        self.scenario_toml = to_toml(scenario.resolved())
        self.start_wall: float | None = None
        self._clock: WallClock | None = None  # the run's clock, once its start message is seen
        self._diags: dict[str, dict] = {}  # the agents' final reports, for the host's lateness
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.written = 0
        self.invalid = 0
        self.view_messages = 0
        self.stopped = False
        self.flush_every_sim_s = flush_every_sim_s  # in-process runs: flush on simulated time
        # on the lockstep clock there is no wall to read: a message is logged at the latest
        # simulated stamp seen so far (its own, or a later one's already received)
        self.stamp_time = stamp_time
        self._latest_stamp = 0.0
        self._next_flush_s = flush_every_sim_s
        meta = run_metadata(run_id, self.scenario_toml, self.time_scale, scenario.run.seed, engine)
        meta["clock"] = "virtual" if engine == "inproc" else scenario.run.clock
        self.bound = bound
        if bound is not None:  # known up front (the launcher computes it): even a torn trace has it
            meta["bound_json"] = json.dumps(bound)
        self.writer.add_metadata("triseek", meta)
        self.view_errors = 0
        self.writer.add_attachment(0, 0, "scenario.toml", "application/toml", self.scenario_toml.encode())
        self.views = views.ViewBuilder(scenario) if with_views else None
        # the recorder's case: during the run only the raw channels are written (the views cost
        # more CPU than the rest of recording, and the recorder must not compete with the
        # agents); the views are built from the same messages, in the same order, at finish
        self._views_later: list | None = [] if (with_views and views_at_finish) else None
        if self.views is not None:
            self._write_view(*self.views.field_grid())
            self._write_view(*self.views.fixtures())
        self.flush()

    def _channel(self, key: str, schema: str | None, encoding: str = MESSAGE_ENCODING, source: str | None = None) -> int:
        ch = self.channels.get((key, source))
        if ch is None:
            sid = 0
            if schema is not None:
                sid = self.schemas.get(schema)
                if sid is None:
                    if encoding == MESSAGE_ENCODING:
                        sid = self.writer.register_schema(schema, "jsonschema", json_schema(schema))
                    else:
                        sid = self.writer.register_schema(schema, "jsonschema", views.schema_bytes(schema))
                    self.schemas[schema] = sid
            meta = {"zenoh_key": key} if encoding == MESSAGE_ENCODING else {}
            if source:  # one channel per sending session: a trace shows who sent what
                meta["zenoh_source"] = source
            ch = self.writer.register_channel(key, encoding, sid, meta)
            self.channels[(key, source)] = ch
        return ch

    def sim_of_wall(self, wall: float) -> float:
        return 0.0 if self._clock is None else self._clock.sim_of_wall(wall)

    def add_wire(self, key: str, payload: bytes, recv_wall: float, source: str | None = None) -> None:
        self.add(key, payload, None, recv_wall, source)

    def add(self, key: str, payload: bytes, log_s: float | None, recv_wall: float | None = None,
            source: str | None = None) -> None:
        """One message received on ``key``; ``source``: the Zenoh session that published it (the
        id in its timestamp), kept as the channel's ``zenoh_source``."""
        channel_key = key
        try:
            msg = messages.decode(payload)
            schema = messages.SCHEMA_OF[type(msg)]
        except messages.MessageError:  # kept raw, on a channel of its own: what was on the wire
            msg, schema = None, None
            channel_key = key + INVALID_SUFFIX
            self.invalid += 1
        if isinstance(msg, messages.Diag):
            self._diags[msg.sender] = msg.stats
        if isinstance(msg, messages.Control):
            if msg.command == "start" and self.start_wall is None:
                self.start_wall = msg.start_wall
                self._clock = WallClock(msg.start_wall, self.time_scale)
            elif msg.command == "stop":
                self.stopped = True
        stamp = getattr(msg, "stamp", 0.0) if msg is not None else 0.0
        if self.stamp_time:
            self._latest_stamp = log_s = max(self._latest_stamp, stamp)
        elif log_s is None:
            log_s = self.sim_of_wall(recv_wall)
        log_ns = _ns(log_s)
        seq = getattr(msg, "seq", 0) if msg is not None else 0
        self.writer.add_message(self._channel(channel_key, schema, source=source), log_time=log_ns, data=payload,
                                publish_time=_ns(stamp), sequence=int(seq) & 0xFFFFFFFF)
        self.written += 1
        if msg is not None and self.views is not None:
            if self._views_later is not None:
                self._views_later.append((key, msg, log_ns))
            else:
                self._view(key, msg, log_ns)
        if self._next_flush_s is not None and log_s >= self._next_flush_s:
            self.flush()
            self._next_flush_s = log_s + self.flush_every_sim_s

    def _view(self, key: str, msg, log_ns: int) -> None:
        try:
            for view in self.views.on_message(key, msg, log_ns):
                self._write_view(*view)
        except (ValueError, TypeError, KeyError, IndexError, OverflowError) as err:
            # a valid message the views cannot draw (absurd values): counted, never fatal
            self.view_errors += 1
            if self.view_errors <= 5:
                self.view_error_text = f"{key}: {type(err).__name__}: {err}"

    def _write_view(self, topic: str, schema: str, log_ns: int, msg: dict) -> None:
        log_ns = min(max(0, log_ns), _NS_MAX)
        self.writer.add_message(self._channel(topic, schema, "json"), log_time=log_ns, data=views.encode(msg),
                                publish_time=log_ns)
        self.view_messages += 1

    def flush(self) -> None:
        self.writer.flush()  # ends the open chunk (mcap's Writer)
        self.file.flush()

    def finish(self, bound: dict | None = None) -> None:
        """End the file: summary, index, and metadata ``triseek.end``; ``bound`` (Theorem 1's, from
        :func:`common.theory.bound_of`), when the writer was not given it up front, is cached
        there for review. The writer never computes it: without one, review does."""
        if self._views_later:
            later, self._views_later = self._views_later, []
            for key, msg, log_ns in later:
                self._view(key, msg, log_ns)
        end = {"start_wall": repr(self.start_wall) if self.start_wall is not None else "",
               "messages": str(self.written), "invalid_messages": str(self.invalid),
               "view_messages": str(self.view_messages), "view_errors": str(self.view_errors)}
        if self.view_errors:
            end["view_error_first"] = self.view_error_text
        lateness = host_lateness(self._diags)
        if lateness:
            end["host_lateness_ms"] = json.dumps(lateness)
        if self.bound is None and bound is not None:
            end["bound_json"] = json.dumps(bound)
        self.writer.add_metadata("triseek.end", end)
        self.writer.finish()
        self.file.close()


def host_lateness(diags: dict) -> dict:
    """The agents' wake-up lateness on the wall clock (ms), from their final reports: the median
    of their p50s, the worst p99 and the max (``{}`` off the wall clock)."""
    keys = ("wake_lateness_p50_ms", "wake_lateness_p99_ms", "wake_lateness_max_ms")
    got = [d for d in diags.values() if all(isinstance(d.get(k), (int, float)) for k in keys)]
    if not got:
        return {}
    return {"p50": float(sorted(d["wake_lateness_p50_ms"] for d in got)[len(got) // 2]),
            "p99": max(d["wake_lateness_p99_ms"] for d in got), "max": max(d["wake_lateness_max_ms"] for d in got)}


def _git_revision() -> str:
    """The source tree's commit where triseek runs from a checkout, else ``unknown``."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=2)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


#: What the mcap readers raise on a damaged or foreign file (struct.error on short reads).
_READ_ERRORS = (McapError, OSError, EOFError, ValueError, AssertionError, KeyError, IndexError, struct.error)


class TraceError(ValueError):
    """A file that is not a readable triseek trace; the text says why."""


@dataclass
class TraceContents:
    """Decoded contents of a trace, as review, the summary and the tests need them."""

    metadata: dict = field(default_factory=dict)  # ``triseek`` and ``triseek.end`` merged
    states: dict = field(default_factory=lambda: defaultdict(dict))  # sender -> step -> State
    diags: dict = field(default_factory=dict)  # agent -> stats
    service_diags: dict = field(default_factory=dict)  # another process (the field service) -> stats
    netem: dict | None = None  # the link emulator's last counters (packet emulation)
    received: dict = field(default_factory=lambda: defaultdict(list))  # receiver -> [from, seq, sent_s, recv_s]
    steps: dict = field(default_factory=lambda: defaultdict(dict))  # agent -> step -> [k, x, y, gx, gy, age]
    logs: list = field(default_factory=list)  # (log_ns, sender, level, text)
    counts: dict = field(default_factory=lambda: defaultdict(int))  # topic -> messages
    time_range: dict = field(default_factory=dict)  # topic -> [first, last] log_time ns
    channels: dict = field(default_factory=dict)  # topic -> (schema name, message encoding)
    sources: dict = field(default_factory=lambda: defaultdict(set))  # topic -> Zenoh sessions that published on it
    invalid: int = 0
    truncated: bool = False  # an unfinished file, read up to its last complete record


def read_trace(path: str | Path, decode_views: bool = False) -> TraceContents:
    """Read a trace with the ``mcap`` package's reader and decode the triseek messages.

    A finished trace is read through its index; an unfinished one (recorder killed, or still
    writing) is streamed record by record up to its first torn record (``truncated``). Raises
    :class:`TraceError` for a file that is not MCAP, holds no messages, or is of another format.
    """
    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    try:
        out = _read(path, tolerant=False)
    except _READ_ERRORS as err:
        first = err
        try:
            out = _read(path, tolerant=True)
        except _READ_ERRORS:
            out = None
        if out is None or not (out.counts or out.metadata):
            raise TraceError(f"{path}: not a readable MCAP trace: {first}") from None
        out.truncated = True
    fmt = out.metadata.get("format")
    if fmt is None:
        raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record with a format)")
    if fmt != TRACE_FORMAT:
        raise TraceError(f"{path}: trace format {fmt!r}; this triseek reads {TRACE_FORMAT!r}")
    if not any(topic.startswith("triseek/") for topic in out.counts):
        raise TraceError(f"{path}: the trace holds no messages of the run (an empty trace)")
    return out


def _read(path: Path, tolerant: bool) -> TraceContents:
    from mcap.reader import make_reader

    out = TraceContents()
    with path.open("rb") as f:
        if tolerant:
            for kind, a, b in _records(f):
                if kind == "message":
                    _take(out, a, b)
                elif kind == "channel":
                    out.channels[a.topic] = (b.name if b is not None else "", a.message_encoding)
                    _source(out, a)
                elif kind == "metadata":
                    _meta(out, a)
            return out
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary section")
        for meta in reader.iter_metadata():
            _meta(out, meta)
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out.channels[ch.topic] = (schema.name if schema is not None else "", ch.message_encoding)
            _source(out, ch)
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            _take(out, channel.topic, msg)
    return out


def _source(out: TraceContents, channel) -> None:
    src = (channel.metadata or {}).get("zenoh_source")
    if src:
        out.sources[channel.topic].add(src)


def _meta(out: TraceContents, meta) -> None:
    if meta.name in ("triseek", "triseek.end"):
        out.metadata.update(meta.metadata)


def _check_triseek(path: Path) -> None:
    """Raise :class:`TraceError` unless ``path`` is an MCAP file with triseek's metadata record."""
    with path.open("rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise TraceError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        for kind, a, _b in _records(f):
            if kind == "metadata" and a.name == "triseek":
                fmt = dict(a.metadata).get("format")
                if fmt == TRACE_FORMAT:
                    return
                raise TraceError(f"{path}: trace format {fmt!r}; this triseek recovers {TRACE_FORMAT!r}: nothing written")
    raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record): nothing written")


def _records(f):
    """``(kind, ...)`` for every record of a possibly torn MCAP stream, stopping quietly at the
    first torn record: ``("schema", Schema, None)``, ``("channel", Channel, Schema|None)``,
    ``("message", topic, Message)``, ``("metadata", Metadata, None)``, ``("attachment", Attachment, None)``."""
    from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    topics: dict[int, str] = {}
    try:
        for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(record, DataEnd):
                return  # the summary section repeats schemas and channels: the data is complete
            if isinstance(record, Schema):
                if record.id not in schemas:
                    schemas[record.id] = record
                    yield "schema", record, None
            elif isinstance(record, Channel):
                if record.id not in topics:
                    topics[record.id] = record.topic
                    yield "channel", record, schemas.get(record.schema_id)
            elif isinstance(record, Message) and record.channel_id in topics:
                yield "message", topics[record.channel_id], record
            elif isinstance(record, Metadata):
                yield "metadata", record, None
            elif isinstance(record, Attachment):
                yield "attachment", record, None
    except _READ_ERRORS:
        return


def _take(out: TraceContents, topic: str, msg) -> None:
    out.counts[topic] += 1
    rng = out.time_range.get(topic)
    if rng is None:
        out.time_range[topic] = [msg.log_time, msg.log_time]
    else:
        rng[0] = min(rng[0], msg.log_time)
        rng[1] = max(rng[1], msg.log_time)
    if not topic.startswith("triseek/"):
        return  # a view channel (JSON): derived data, not decoded here
    try:
        decoded = messages.decode(msg.data)
    except messages.MessageError:
        out.invalid += 1
        return
    if isinstance(decoded, messages.State):
        held = out.states[decoded.sender]
        old = held.get(decoded.step)
        if old is None or (old.gradient is None and decoded.gradient is not None):
            held[decoded.step] = decoded
    elif isinstance(decoded, messages.Report):
        out.received[decoded.sender].extend(decoded.received)
        for row in decoded.steps:
            out.steps[decoded.sender][row.step] = row
    elif isinstance(decoded, messages.Diag):
        (out.diags if roster.is_agent(decoded.sender) else out.service_diags)[decoded.sender] = decoded.stats
    elif isinstance(decoded, messages.Netem):
        if out.netem is None or not out.netem.get("final"):
            out.netem = decoded.stats
    elif isinstance(decoded, messages.Log):
        out.logs.append((msg.log_time, decoded.sender, decoded.level, decoded.text))


def recover(path: str | Path, out_path: str | Path | None = None, compress: bool = False,
            in_place: bool = False) -> dict:
    """Rewrite a (possibly torn) triseek trace as a complete, indexed MCAP: every schema,
    channel, message, metadata record and attachment up to the first torn record. Into
    ``out_path``, or ``<name>.recovered.mcap`` beside it; over the input (through a temporary
    file) only with ``in_place``. zstd chunks with ``compress``. Returns counts.

    Another tool's MCAP is refused unread beyond its records (nothing is written): a file is a
    triseek trace when it has the ``triseek`` metadata record of this format."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    if out_path is not None and in_place:
        raise TraceError(f"{path}: give an output file or in place, not both")
    dest = path if in_place else Path(out_path) if out_path is not None else path.with_name(path.stem + ".recovered.mcap")
    _check_triseek(path)
    tmp = dest.with_name(dest.name + ".recovering")
    counts = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0}
    with path.open("rb") as f:
        head = f.read(8)
        if head != b"\x89MCAP0\r\n":
            raise TraceError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        with tmp.open("wb") as g:
            w = Writer(g, compression=CompressionType.ZSTD if compress else CompressionType.NONE)
            w.start(profile="", library=f"triseek {version('triseek')} (recovered)")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for kind, a, b in _records(f):
                if kind == "schema":
                    schema_ids[a.id] = w.register_schema(a.name, a.encoding, a.data)
                elif kind == "channel":
                    channel_ids[a.id] = w.register_channel(a.topic, a.message_encoding,
                                                           schema_ids.get(a.schema_id, 0), dict(a.metadata))
                    counts["channels"] += 1
                elif kind == "message":
                    w.add_message(channel_ids[b.channel_id], b.log_time, b.data, b.publish_time, b.sequence)
                    counts["messages"] += 1
                elif kind == "metadata":
                    w.add_metadata(a.name, dict(a.metadata))
                    counts["metadata"] += 1
                elif kind == "attachment":
                    w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
                    counts["attachments"] += 1
            if not counts["messages"] and not counts["metadata"]:
                g.close()
                tmp.unlink()
                raise TraceError(f"{path}: nothing recoverable (no complete record)")
            w.finish()
    os.replace(tmp, dest)
    counts["path"] = str(dest)
    return counts
