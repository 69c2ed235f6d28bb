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
message counts and the wall start time. ``triseek trace recover`` adds ``triseek.recovered``.

Integrity: MCAP gives chunks and attachments a CRC, the summary section one in the footer, and
the data section as a whole one in DataEnd (the writer enables it); metadata records have none,
so triseek seals each of its own with a ``checksum`` key (:func:`metadata_checksum`). The
reader (:func:`read_trace`) checks all of them and uses nothing that fails: see
:class:`Integrity` for what it reports and :class:`_Scan` for how it reads.
"""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import zlib
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

from common import keys, messages, roster, views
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
                     "gradient": {"anyOf": [_VEC, {"type": "null"}]}, "wall": _NUM,
                     "velocity": {"anyOf": [_VEC, {"type": "null"}]}},
    messages.CONTROL: {**_COMMON, "command": {"enum": ["start", "stop"]}, "start_wall": _NUM},
    messages.DIAG: {**_COMMON, "stats": {"type": "object"}},
    messages.LOG: {**_COMMON, "level": _STR, "text": _STR},
    messages.FIELD_QUERY: {**_COMMON, "position": _VEC, "wall": _NUM},
    messages.FIELD_SAMPLE: {**_COMMON, "position": _VEC, "value": _NUM, "wall": _NUM},
    messages.REPORT: {**_COMMON, "received": _ROWS, "steps": _ROWS},
    # the lockstep clock's protocol is never on a recorded key; kept if it is put on one
    messages.TICK: {**_COMMON, "sent": {"type": "object"}, "crashed": {"type": "array"}, "paused": _ROWS,
                    "final": {"type": "boolean"}, "early": {"anyOf": [{"type": "object"}, {"type": "null"}]},
                    "free_until": {"anyOf": [_NUM, {"type": "null"}]}},
    messages.DONE: {**_COMMON, "sent": _INT, "wake": {"anyOf": [_NUM, {"type": "null"}]},
                    "finished": {"type": "boolean"}, "ahead": {"anyOf": [{"type": "array", "minItems": 2, "maxItems": 2}, {"type": "null"}]},
                    "free": _INT},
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
        # the data section's CRC (in DataEnd) covers what chunk CRCs do not: the header, the
        # metadata records and the chunks' own headers
        # Chunks of 256 KiB: a crash or a full disk loses at most the open chunk (the recorder
        # also ends one every wall second: flush()). With 1 MiB, a lockstep run fast enough to
        # write one before its first second was up (here, 3098 messages in 0.8 s) left nothing
        # readable on a 1 MiB disk.
        self.writer = Writer(self.file, compression=CompressionType.NONE, chunk_size=1 << 18, enable_data_crcs=True)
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
        self.writer.add_metadata("triseek", sealed("triseek", meta))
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
        self.writer.add_metadata("triseek.end", sealed("triseek.end", end))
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


class TraceError(ValueError):
    """A file that is not a readable triseek trace; the text says why."""


# -- integrity: what of the file could be checked, and what was found -----------------------------


@dataclass
class BadChunk:
    """A chunk whose messages were not read: its CRC fails, it does not decompress or parse, or
    it is missing where the summary's index puts it. Its time range and channels are from the
    summary's chunk index when that verifies, else from the chunk's own (unchecked) header."""

    offset: int
    reason: str
    start_ns: int | None = None
    end_ns: int | None = None
    channels: list[str] = field(default_factory=list)
    messages: int | None = None  # as its message index counts them (unknown: None)

    def as_dict(self) -> dict:
        return {"offset": self.offset, "reason": self.reason,
                "start_s": None if self.start_ns is None else self.start_ns / 1e9,
                "end_s": None if self.end_ns is None else self.end_ns / 1e9,
                "channels": sorted(self.channels), "messages": self.messages}

    def describe(self) -> str:
        span = "" if self.start_ns is None else f"{self.start_ns / 1e9:.6g}-{self.end_ns / 1e9:.6g} s, "
        what = f"{len(self.channels)} channels" + (f", {self.messages} messages" if self.messages is not None else "")
        return f"chunk at byte {self.offset} ({span}{what}): {self.reason}"


@dataclass
class Integrity:
    """How a trace file checked out.

    ``status``: ``intact`` (every check passed), ``truncated`` (the file ends early -- a recorder
    killed -- and everything before the cut checks) or ``damaged`` (a CRC or checksum fails,
    records do not parse, bytes are missing or extra, a value is not what triseek writes).
    ``complete``: every message and metadata record the writer wrote was read and verified, so a
    review from it is the review of the run (a damaged index or a missing summary leave it
    complete; a bad chunk does not). ``unverified``: parts with no checksum to check (traces
    written before triseek sealed its metadata)."""

    status: str = "intact"
    complete: bool = True
    problems: list[str] = field(default_factory=list)
    bad_chunks: list[BadChunk] = field(default_factory=list)
    unverified: list[str] = field(default_factory=list)
    chunks: int = 0  # chunks read and verified

    def damaged(self, text: str, lost: bool = True) -> None:
        """Record damage; ``lost``: some of the run's data was not read because of it."""
        self.status = "damaged"
        if lost:
            self.complete = False
        if text not in self.problems:
            self.problems.append(text)

    def cut(self, text: str, lost: bool = True) -> None:
        """The file ends early (``lost``: inside its data section)."""
        if self.status == "intact":
            self.status = "truncated"
        if lost:
            self.complete = False
        self.problems.append(text)

    def bad(self, chunk: BadChunk) -> None:
        self.status = "damaged"
        self.complete = False
        self.bad_chunks.append(chunk)

    def unchecked(self, text: str) -> None:
        if text not in self.unverified:
            self.unverified.append(text)

    def headline(self) -> str:
        """One line: what is wrong, and whether the review is of all the run's data."""
        if self.status == "intact":
            return "intact" + (f" (unverified: {len(self.unverified)} parts without a checksum)" if self.unverified
                               else "")
        parts = []
        if self.bad_chunks:
            chans = {c for b in self.bad_chunks for c in b.channels}
            spans = [(b.start_ns, b.end_ns) for b in self.bad_chunks if b.start_ns is not None]
            when = (f" covering {min(a for a, _ in spans) / 1e9:.6g}-{max(b for _, b in spans) / 1e9:.6g} s"
                    if spans else "")
            parts.append(f"{len(self.bad_chunks)} bad chunk{'s' * (len(self.bad_chunks) > 1)}{when} on "
                         f"{len(chans)} channels, not read")
        other = self.problems
        parts += other[:2]
        if len(other) > 2:
            parts.append(f"{len(other) - 2} more problems")
        tail = ("the review is of all the run's data" if self.complete
                else "the review is of what is intact only")
        return f"{self.status}: " + "; ".join(parts) + f" ({tail})"

    def as_dict(self) -> dict:
        return {"status": self.status, "complete": self.complete, "headline": self.headline(),
                "problems": list(self.problems),
                "bad_chunks": [b.as_dict() for b in self.bad_chunks], "unverified": list(self.unverified),
                "chunks_verified": self.chunks}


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
    truncated: bool = False  # the file ends early (a recorder killed), read up to its last complete record
    integrity: Integrity = field(default_factory=Integrity)
    #: messages that decode but sit on another's key (``(topic, schema name) -> count``): not used
    misplaced: dict = field(default_factory=lambda: defaultdict(int))
    #: per agent, states that differ from the one already held for their step (the first is kept)
    conflicts: dict = field(default_factory=lambda: defaultdict(int))
    #: ``triseek.recovered``: what ``triseek trace recover`` read and dropped, if it made this file
    recovered: dict | None = None
    #: the scenario attached as ``scenario.toml`` (its CRC checked), if readable
    attached_scenario: str | None = None
    #: metadata keys read from records with no checksum (an older triseek's): nothing vouches for them
    unverified_metadata: set = field(default_factory=set)


# -- the low-level reader ---------------------------------------------------------------------------

MAGIC = b"\x89MCAP0\r\n"
(_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _CHUNK_INDEX, _ATTACHMENT,
 _ATTACHMENT_INDEX, _STATISTICS, _METADATA, _METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END) = range(1, 16)
_FOOTER_SIZE = 9 + 20
#: No chunk a triseek writer makes comes near this (1 MiB chunks); a header claiming more is damage.
_MAX_CHUNK = 1 << 30
#: Metadata records triseek writes (each sealed with a ``checksum``).
_OUR_METADATA = ("triseek", "triseek.end", "triseek.recovered")
CHECKSUM_KEY = "checksum"


def metadata_checksum(name: str, values: dict) -> str:
    """The ``checksum`` value sealing a triseek metadata record: CRC-32 of the canonical JSON
    ``[name, [[key, value], ...]]`` (keys sorted, the checksum itself left out)."""
    body = json.dumps([name, sorted((k, v) for k, v in values.items() if k != CHECKSUM_KEY)],
                      ensure_ascii=False, separators=(",", ":"))
    return f"crc32:{zlib.crc32(body.encode()):08x}"


def sealed(name: str, values: dict) -> dict:
    """``values`` with the checksum a reader verifies (MCAP has no CRC on metadata records)."""
    return {**values, CHECKSUM_KEY: metadata_checksum(name, values)}


class _Malformed(Exception):
    """A record whose bytes do not parse."""


class _Cursor:
    """Bounded little-endian reads in ``buf[pos:end]``; :class:`_Malformed` past the end."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def _need(self, n: int) -> int:
        at = self.pos
        if n < 0 or at + n > self.end:
            raise _Malformed(f"a field runs past its record (byte {at})")
        self.pos = at + n
        return at

    def u8(self) -> int:
        return self.buf[self._need(1)]

    def u16(self) -> int:
        return struct.unpack_from("<H", self.buf, self._need(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.buf, self._need(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.buf, self._need(8))[0]

    def take(self, n: int):
        at = self._need(n)
        return self.buf[at:at + n]

    def string(self) -> str:
        try:
            return bytes(self.take(self.u32())).decode("utf-8")
        except UnicodeDecodeError:
            raise _Malformed("a string that is not UTF-8") from None

    def str_map(self) -> dict:
        return self._map(self.string, self.string)

    def u16_u64_map(self) -> dict:
        return self._map(self.u16, self.u64)

    def _map(self, key, value) -> dict:
        """An MCAP map: its byte length, then ``key()``/``value()`` pairs filling it exactly."""
        n = self.u32()
        end = self.pos + n  # from after the length
        if end > self.end:
            raise _Malformed("a map runs past its record")
        out = {}
        while self.pos < end:
            k = key()
            out[k] = value()
        if self.pos != end:
            raise _Malformed("a map's length does not match its entries")
        return out

    def done(self) -> None:
        if self.pos != self.end:
            raise _Malformed(f"{self.end - self.pos} bytes left over in its record")


@dataclass
class _Index:
    """A summary section that verified against the footer's CRC."""

    summary_start: int
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    chunks: dict = field(default_factory=dict)  # offset -> (start_ns, end_ns, length, channel ids)
    metadata: dict = field(default_factory=dict)  # offset -> name
    attachments: dict = field(default_factory=dict)  # offset -> name
    message_count: int | None = None
    channel_counts: dict = field(default_factory=dict)


class _Scan:
    """One pass over the bytes of an MCAP file that trusts nothing it cannot check.

    The data section is read record by record from the start (the summary only names and
    cross-checks; it is never the way in): every chunk's CRC is checked before any of its
    records is used, attachments' CRCs, triseek's metadata checksums and the data section's CRC
    too. A record that does not parse is skipped to the next record the verified summary
    locates, or failing that to the next chunk, attachment or sealed metadata record whose own
    check passes. What could not be read or checked is recorded in :attr:`integrity`.

    :meth:`records` yields ``("schema", Schema, None)``, ``("channel", Channel, Schema | None)``,
    ``("message", topic, Message)``, ``("metadata", Metadata, verified)`` (``verified``: ``True``
    sealed and checked, ``None`` no checksum, ``False`` failed) and ``("attachment", Attachment,
    None)`` (CRC checked) -- never a record of a chunk that did not verify.
    """

    def __init__(self, buf):
        self.buf, self.n = buf, len(buf)
        self.integrity = Integrity()
        self.profile: str | None = None
        self.library: str | None = None
        self.schemas: dict = {}
        self.channels: dict = {}
        self.index: _Index | None = None
        self.chunks_read: dict = {}  # offset -> messages
        self.metadata_read: dict = {}  # offset -> (name, verified)
        self.attachments_read: set = set()
        self.messages = 0
        self.channel_counts: dict = defaultdict(int)
        self.orphans: dict = defaultdict(int)  # channel id -> messages whose channel is unknown
        self.data_end: int | None = None  # offset just past DataEnd
        self._bad_at: dict = {}  # chunk offset -> BadChunk
        self._last_chunk: BadChunk | None = None  # the chunk just read, if bad (its message indexes follow it)
        self._data_crc_failed = False

    # -- entry -----------------------------------------------------------------------------
    def is_mcap(self) -> bool:
        head = bytes(self.buf[:8])
        if head == MAGIC:
            return True
        # one damaged opening magic in front of a header record and a closing magic: still ours to read
        if self.n > 17 and self.buf[8] == _HEADER and bytes(self.buf[-8:]) == MAGIC:
            self.integrity.damaged("the file's opening magic is damaged", lost=False)
            return True
        return False

    def records(self):
        from mcap.records import Attachment, Metadata

        self.index = self._footer_index()
        limit = self.index.summary_start if self.index is not None else self.n
        pos = 8
        while pos < limit:
            if pos + 9 > limit:
                pos = self._short(pos, limit)
                if pos is None:
                    break
                continue
            op = self.buf[pos]
            length = struct.unpack_from("<Q", self.buf, pos + 1)[0]
            end = pos + 9 + length
            if end > limit:
                pos = self._short(pos, limit)
                if pos is None:
                    break
                continue
            try:
                if op == _CHUNK:
                    yield from self._chunk(pos, end)
                elif op == _MESSAGE_INDEX:
                    self._message_index(pos, end)
                elif op == _METADATA:
                    meta = self._metadata(pos, end)
                    if meta is not None:
                        name, values, verified = meta
                        yield "metadata", Metadata(name=name, metadata=values), verified
                elif op == _ATTACHMENT:
                    att = self._attachment(pos, end)
                    if att is not None:
                        yield "attachment", Attachment(*att), None
                elif op == _HEADER and pos == 8:
                    c = _Cursor(self.buf, pos + 9, end)
                    self.profile, self.library = c.string(), c.string()
                elif op == _DATA_END:
                    self._data_end(pos, end)
                    break
                else:
                    raise _Malformed(f"a record a triseek trace never has here (opcode 0x{op:02x})")
            except _Malformed as err:
                pos = self._resync(pos, f"record at byte {pos}: {err}")
                if pos is None:
                    break
                continue
            pos = end
        if self.data_end is None and self.integrity.status == "intact":
            self.integrity.cut("the file ends inside its data section (a recorder killed?): read up to its last "
                               "complete record")
        self._tail()
        self._cross_check()

    def _short(self, pos: int, limit: int) -> int | None:
        """A record that runs past the data section: the end of a torn file, or damage."""
        if self.index is None:
            self.integrity.cut(f"the file ends inside a record at byte {pos} (a recorder killed?): read up to "
                               "its last complete record")
            return None
        return self._resync(pos, f"a record at byte {pos} runs past the data section")

    # -- the data section's records ----------------------------------------------------------
    def _chunk(self, pos: int, end: int):
        c = _Cursor(self.buf, pos + 9, end)
        start_ns, end_ns, size, crc = c.u64(), c.u64(), c.u64(), c.u32()
        compression = c.string()
        records = c.take(c.u64())
        c.done()
        reason = None
        data = None
        if self.index is not None and pos not in self.index.chunks:
            reason = "a chunk the summary's index does not list (not read)"
        elif compression == "":
            data = records if size == len(records) else None
            reason = None if data is not None else "its size does not match its header"
        elif size > _MAX_CHUNK:
            reason = f"its header claims {size} bytes uncompressed"
        else:
            try:
                data = _decompress(compression, records, size)
            except Exception as err:  # each codec raises its own kinds  # noqa: BLE001
                reason = f"does not decompress ({compression}: {type(err).__name__})"
        if data is not None:
            if crc == 0:
                reason = "it carries no CRC (a triseek writer always writes one)"
            elif zlib.crc32(data) != crc:
                reason = "CRC mismatch"
        parsed = None
        if reason is None:
            try:
                parsed = self._chunk_records(data)
            except _Malformed as err:
                reason = f"its records do not parse ({err})"
        if reason is not None:
            self._last_chunk = self._bad(pos, reason, start_ns, end_ns)
            return
        self._last_chunk = None
        self.integrity.chunks += 1
        self.chunks_read[pos] = sum(1 for r in parsed if r[0] == "message")
        yield from self._emit(parsed)

    def _chunk_records(self, data) -> list:
        from mcap.records import Channel, Message, Schema

        out, pos, n = [], 0, len(data)
        schemas, channels = dict(self.schemas), dict(self.channels)
        while pos < n:
            if pos + 9 > n:
                raise _Malformed("a record header runs past the chunk")
            op = data[pos]
            end = pos + 9 + struct.unpack_from("<Q", data, pos + 1)[0]
            if end > n:
                raise _Malformed("a record runs past the chunk")
            c = _Cursor(data, pos + 9, end)
            if op == _MESSAGE:
                cid, seq, log_ns, pub_ns = c.u16(), c.u32(), c.u64(), c.u64()
                out.append(("message", cid, Message(channel_id=cid, log_time=log_ns, data=bytes(data[c.pos:end]),
                                                    publish_time=pub_ns, sequence=seq)))
            elif op == _SCHEMA:
                sid = c.u16()
                name, encoding = c.string(), c.string()
                schema = Schema(id=sid, name=name, encoding=encoding, data=bytes(c.take(c.u32())))
                c.done()
                out.append(("schema", sid, schema))
                schemas[sid] = schema
            elif op == _CHANNEL:
                cid, sid = c.u16(), c.u16()
                topic, encoding = c.string(), c.string()
                channel = Channel(id=cid, topic=topic, message_encoding=encoding, metadata=c.str_map(), schema_id=sid)
                c.done()
                out.append(("channel", cid, channel))
                channels[cid] = channel
            else:
                raise _Malformed(f"a record a chunk never holds (opcode 0x{op:02x})")
            pos = end
        return out

    def _emit(self, parsed: list):
        for kind, key, rec in parsed:
            if kind == "message":
                channel = self.channels.get(key)
                if channel is None and self.index is not None and key in self.index.channels:
                    # defined in a chunk that did not verify: the verified summary repeats it
                    channel = self.channels[key] = self.index.channels[key]
                    if channel.schema_id and channel.schema_id not in self.schemas \
                            and channel.schema_id in self.index.schemas:
                        self.schemas[channel.schema_id] = self.index.schemas[channel.schema_id]
                        yield "schema", self.schemas[channel.schema_id], None
                    yield "channel", channel, self.schemas.get(channel.schema_id)
                if channel is None:
                    self.orphans[key] += 1
                    continue
                self.messages += 1
                self.channel_counts[key] += 1
                yield "message", channel.topic, rec
            elif kind == "schema":
                old = self.schemas.get(key)
                if old is None:
                    self.schemas[key] = rec
                    yield "schema", rec, None
                elif (old.name, old.encoding, old.data) != (rec.name, rec.encoding, rec.data):
                    self.integrity.damaged(f"schema {key} is defined twice, differently", lost=False)
            else:
                old = self.channels.get(key)
                if old is None:
                    self.channels[key] = rec
                    yield "channel", rec, self.schemas.get(rec.schema_id)
                elif old != rec:
                    self.integrity.damaged(f"channel {key} is defined twice, differently", lost=False)

    def _bad(self, pos: int, reason: str, start_ns=None, end_ns=None) -> BadChunk:
        bad = self._bad_at.get(pos)
        if bad is None:
            bad = BadChunk(pos, reason, start_ns, end_ns)
            self._bad_at[pos] = bad
            self.integrity.bad(bad)
        return bad

    def _message_index(self, pos: int, end: int) -> None:
        """A chunk's message index: names the channels of a bad chunk; nothing else uses it."""
        c = _Cursor(self.buf, pos + 9, end)
        cid = c.u16()
        size = c.u32()
        if size % 16:
            raise _Malformed("a message index whose entries are not 16 bytes each")
        c.take(size)
        c.done()  # (a chunk whose opcode was damaged into this one's does not parse as one)
        entries = size // 16
        bad = self._last_chunk
        if bad is not None:
            bad.channels.append(self._topic(cid))
            bad.messages = (bad.messages or 0) + entries

    def _metadata(self, pos: int, end: int):
        c = _Cursor(self.buf, pos + 9, end)
        name = c.string()
        values = c.str_map()
        c.done()
        check = values.get(CHECKSUM_KEY)
        if check is None:
            verified = None
            if name in _OUR_METADATA:
                self.integrity.unchecked(f"metadata record {name!r}: no checksum (written by an older triseek)")
        else:
            verified = check == metadata_checksum(name, values)
            if not verified:
                self.integrity.damaged(f"metadata record {name!r} at byte {pos} fails its checksum: not used")
        self.metadata_read[pos] = (name, verified)
        return name, {k: v for k, v in values.items() if k != CHECKSUM_KEY}, verified

    def _attachment(self, pos: int, end: int):
        c = _Cursor(self.buf, pos + 9, end)
        log_ns, create_ns = c.u64(), c.u64()
        name, media = c.string(), c.string()
        data = bytes(c.take(c.u64()))
        crc_at = c.pos
        crc = c.u32()
        c.done()
        self.attachments_read.add(pos)
        if crc == 0:
            self.integrity.unchecked(f"attachment {name!r}: no CRC")
        elif zlib.crc32(self.buf[pos + 9:crc_at]) != crc:
            self.integrity.damaged(f"attachment {name!r} at byte {pos} fails its CRC: not used", lost=False)
            return None
        return create_ns, log_ns, name, media, data

    def _data_end(self, pos: int, end: int) -> None:
        crc = _Cursor(self.buf, pos + 9, end).u32()
        self.data_end = end
        if crc == 0:
            self.integrity.unchecked("the data section as a whole: no CRC (written by an older triseek)")
        elif zlib.crc32(self.buf[:pos]) != crc:
            self._data_crc_failed = True

    # -- after the data section ---------------------------------------------------------------
    def _footer_index(self) -> _Index | None:
        """The summary section, if the file ends in a footer whose CRC it matches."""
        if self.n < 8 + _FOOTER_SIZE + 8 or bytes(self.buf[-8:]) != MAGIC:
            return None
        return self._summary_at(self.n - 8 - _FOOTER_SIZE)

    def _summary_at(self, footer: int) -> _Index | None:
        from mcap.records import Channel, Schema

        if self.buf[footer] != _FOOTER or struct.unpack_from("<Q", self.buf, footer + 1)[0] != 20:
            return None
        start, _offsets, crc = struct.unpack_from("<QQI", self.buf, footer + 9)
        if not 8 < start <= footer:
            self.integrity.damaged("the footer points outside the file: the summary is not used", lost=False)
            return None
        if crc == 0:
            self.integrity.unchecked("the summary section: no CRC")
            return None
        if zlib.crc32(self.buf[start:footer + 9 + 16]) != crc:
            self.integrity.damaged("the summary section fails its CRC: not used (the data section was read record "
                                   "by record)", lost=False)
            return None
        index = _Index(start)
        pos = start
        try:
            while pos < footer:
                c = _Cursor(self.buf, pos + 9, pos + 9 + struct.unpack_from("<Q", self.buf, pos + 1)[0])
                if c.end > footer:
                    raise _Malformed("a record runs into the footer")
                op = self.buf[pos]
                if op == _CHANNEL:
                    cid, sid = c.u16(), c.u16()
                    topic, encoding = c.string(), c.string()
                    index.channels[cid] = Channel(id=cid, topic=topic, message_encoding=encoding,
                                                  metadata=c.str_map(), schema_id=sid)
                elif op == _SCHEMA:
                    sid = c.u16()
                    name, encoding = c.string(), c.string()
                    index.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(c.take(c.u32())))
                elif op == _CHUNK_INDEX:
                    start_ns, end_ns, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
                    index.chunks[offset] = (start_ns, end_ns, length, sorted(c.u16_u64_map()))
                elif op == _METADATA_INDEX:
                    offset, _length = c.u64(), c.u64()
                    index.metadata[offset] = c.string()
                elif op == _ATTACHMENT_INDEX:
                    offset, _length, _log, _create, _size = c.u64(), c.u64(), c.u64(), c.u64(), c.u64()
                    index.attachments[offset] = c.string()
                elif op == _STATISTICS:
                    index.message_count = c.u64()
                    c.u16(), c.u32(), c.u32(), c.u32(), c.u32(), c.u64(), c.u64()
                    index.channel_counts = c.u16_u64_map()
                pos = c.end
        except (_Malformed, struct.error) as err:
            self.integrity.damaged(f"the summary section does not parse ({err}): not used", lost=False)
            return None
        return index

    def _tail(self) -> None:
        """Between the data section's end and the file's: the summary, the footer, the magic."""
        if self.data_end is None:
            return
        if self.index is not None:
            if self.data_end != self.index.summary_start:
                self.integrity.damaged(f"{self.index.summary_start - self.data_end} bytes between the data section "
                                       "and the summary", lost=False)
            return
        pos = self.data_end  # no summary verified from the end: walk the summary to the footer
        while True:
            if pos == self.n or pos + 9 > self.n or (self.buf[pos] != _FOOTER and
                                                      pos + 9 + struct.unpack_from("<Q", self.buf, pos + 1)[0] > self.n):
                where = "after its data section" if pos == self.data_end else "inside its summary section"
                self.integrity.cut(f"the file ends {where}, without its summary index and footer (`triseek "
                                   "trace recover` rewrites them)", lost=False)
                return
            op, length = self.buf[pos], struct.unpack_from("<Q", self.buf, pos + 1)[0]
            if op == _FOOTER:
                after = pos + _FOOTER_SIZE
                rest = bytes(self.buf[after:after + 8])
                if length != 20:
                    self.integrity.damaged("the footer record is damaged", lost=False)
                    return
                if rest != MAGIC:
                    if len(rest) < 8 and MAGIC.startswith(rest):
                        self.integrity.cut("the file ends before its closing magic", lost=False)
                    else:
                        self.integrity.damaged("the footer is not followed by the closing magic", lost=False)
                    return
                index = self._summary_at(pos)
                if after + 8 < self.n:
                    self.integrity.damaged(f"{self.n - after - 8} bytes after the end of the MCAP file", lost=False)
                if index is not None:
                    self.index = index
                return
            if op not in (_SCHEMA, _CHANNEL, _CHUNK_INDEX, _ATTACHMENT_INDEX, _METADATA_INDEX, _STATISTICS,
                          _SUMMARY_OFFSET):
                self.integrity.damaged(f"the summary section does not parse from byte {pos}", lost=False)
                return
            pos += 9 + length

    def _cross_check(self) -> None:
        """What a verified summary says the file holds, against what was read."""
        integ, index = self.integrity, self.index
        if self._data_crc_failed:
            # every part with a check of its own passed? then the damage is in bytes no review reads
            # (the header's strings, message indexes, chunk headers' times)
            hidden = any(v is not True for _n, v in self.metadata_read.values())
            integ.damaged("the data section fails its CRC" + ("" if hidden else
                          ", though every chunk, attachment and metadata record passes its own check"), lost=hidden)
        if self.orphans:
            n = sum(self.orphans.values())
            integ.damaged(f"{n} messages on channels whose definition was not read ({len(self.orphans)} channels)")
        if index is None:
            return
        for offset, (start_ns, end_ns, _length, cids) in sorted(index.chunks.items()):
            if offset in self.chunks_read:
                continue
            bad = self._bad_at.get(offset)
            if bad is None:
                bad = self._bad(offset, "not found where the summary's index puts it (its record is damaged)")
            bad.start_ns, bad.end_ns = start_ns, end_ns  # the index's, verified, over the chunk's own header
            bad.channels = [self._topic(c) for c in cids]
        for offset, name in sorted(index.metadata.items()):
            got = self.metadata_read.get(offset)
            if got is None or got[0] != name:  # (one read that failed its checksum is said already)
                integ.damaged(f"metadata record {name!r} (at byte {offset}, per the summary) was not read")
        for offset, name in sorted(index.attachments.items()):
            if offset not in self.attachments_read:
                integ.damaged(f"attachment {name!r} (at byte {offset}, per the summary) was not read", lost=False)
        if not integ.bad_chunks and index.message_count is not None and index.message_count != self.messages:
            integ.damaged(f"the summary counts {index.message_count} messages, the data section holds {self.messages}")
        for cid, count in sorted(index.channel_counts.items()):
            if count != self.channel_counts.get(cid, 0) and not integ.bad_chunks:
                integ.damaged(f"channel {self._topic(cid)}: {count} messages per the summary, "
                              f"{self.channel_counts.get(cid, 0)} read")

    # -- resynchronising after a record that does not parse --------------------------------------
    def _resync(self, pos: int, why: str) -> int | None:
        """The next place to read from after damage at ``pos`` (``None``: nothing more)."""
        if self.index is not None:
            known = sorted(set(self.index.chunks) | set(self.index.metadata) | set(self.index.attachments))
            nxt = next((k for k in known if k > pos), None)
            end = self.index.summary_start
            if nxt is None:
                # after the last record the index knows of: the data section ends with DataEnd
                nxt = end - 13 if end - 13 > pos and self.buf[end - 13] == _DATA_END else None
        else:
            nxt, end = self._search(pos + 1), self.n
        stop = nxt if nxt is not None else end
        # with a verified index, what the skipped bytes held is known: the cross-check says if it was lost
        self.integrity.damaged(f"{why}; bytes {pos}..{stop} skipped", lost=self.index is None)
        return nxt

    def _search(self, start: int) -> int | None:
        """The first offset after ``start`` where a record with its own check that passes begins:
        a chunk (CRC), an attachment (CRC) or a sealed metadata record (checksum)."""
        for m in _CANDIDATE.finditer(self.buf, start):
            pos = m.start()
            if pos + 9 > self.n:
                return None
            end = pos + 9 + struct.unpack_from("<Q", self.buf, pos + 1)[0]
            if end > self.n:
                continue
            if self._verifies(self.buf[pos], pos, end):
                return pos
        return None

    def _verifies(self, op: int, pos: int, end: int) -> bool:
        c = _Cursor(self.buf, pos + 9, end)
        try:
            if op == _CHUNK:
                _s, _e, size, crc = c.u64(), c.u64(), c.u64(), c.u32()
                compression = c.string()
                records = c.take(c.u64())
                c.done()
                if crc == 0 or (compression == "" and size != len(records)) or size > _MAX_CHUNK:
                    return False
                return zlib.crc32(records if compression == "" else _decompress(compression, records, size)) == crc
            if op == _ATTACHMENT:
                c.u64(), c.u64(), c.string(), c.string()
                c.take(c.u64())
                crc_at = c.pos
                crc = c.u32()
                c.done()
                return crc != 0 and zlib.crc32(self.buf[pos + 9:crc_at]) == crc
            name = c.string()
            values = c.str_map()
            c.done()
            return values.get(CHECKSUM_KEY) == metadata_checksum(name, values)
        except Exception:  # a candidate that is not a record: any failure means no  # noqa: BLE001
            return False

    def _topic(self, cid: int) -> str:
        ch = self.channels.get(cid)
        if ch is not None:
            return ch.topic
        if self.index is not None and cid in self.index.channels:
            return self.index.channels[cid].topic
        return f"channel {cid} (its definition is in a damaged chunk)"


_CANDIDATE = re.compile(rb"[\x06\x09\x0c]")  # the opcodes of chunks, attachments and metadata records


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        out = lz4.frame.decompress(bytes(data))
    else:
        raise ValueError(f"unknown compression {compression!r}")
    if len(out) != size:
        raise ValueError(f"{len(out)} bytes, the header says {size}")
    return out


@contextmanager
def _mapped(path: Path):
    """The file's bytes, memory-mapped (a trace can be larger than is worth reading into memory)."""
    import mmap

    with path.open("rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            yield mm


# -- reading a trace ----------------------------------------------------------------------------


def read_trace(path: str | Path, decode_views: bool = False) -> TraceContents:
    """Read a trace and decode the triseek messages, checking every CRC and checksum on the way.

    Only records that verify are used: a chunk whose CRC fails is named in
    ``integrity.bad_chunks`` and not read, a metadata record whose checksum fails is not used,
    damage elsewhere (the summary, the footer, bytes that do not parse) is found and read
    around; a file cut short is read up to its last complete record (``truncated``). Raises
    :class:`TraceError` for a file that is not MCAP, is not a triseek trace (or another
    version's), or holds none of a run's messages.
    """
    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    out = TraceContents()
    try:
        with _mapped(path) as buf:
            scan = _Scan(buf)
            if not scan.is_mcap():
                raise TraceError(f"{path}: not a readable MCAP trace: not an MCAP file (bad magic)")
            records: dict = {}
            recoveries: list = []
            for kind, a, b in scan.records():
                if kind == "message":
                    _take(out, a, b)
                elif kind == "channel":
                    out.channels[a.topic] = (b.name if b is not None else "", a.message_encoding)
                    _source(out, a)
                elif kind == "metadata" and a.name == "triseek.recovered":
                    recoveries.append((a.metadata, b))  # one per recovery, the first the oldest
                elif kind == "metadata":
                    records.setdefault(a.name, (a.metadata, b))
                elif kind == "attachment" and a.name == "scenario.toml":
                    try:
                        out.attached_scenario = a.data.decode("utf-8")
                    except UnicodeDecodeError:
                        scan.integrity.damaged("the attached scenario.toml is not UTF-8", lost=False)
    except OSError as err:
        raise TraceError(f"{path}: cannot read: {err.strerror or err}") from None
    out.integrity = integ = scan.integrity
    out.truncated = integ.status == "truncated" and not integ.complete
    _metadata_of(out, records, scan, path)
    _recovered(out, recoveries)
    if not any(topic.startswith("triseek/") for topic in out.counts):
        if integ.status == "damaged":
            raise TraceError(f"{path}: damaged, and no message of the run is intact: {integ.headline()}")
        if integ.status == "truncated":
            raise TraceError(f"{path}: the file ends before any message of the run (a recorder killed at the start?)")
        raise TraceError(f"{path}: the trace holds no messages of the run (an empty trace)")
    return out


def _metadata_of(out: TraceContents, records: dict, scan: _Scan, path: Path) -> None:
    """``out.metadata`` from the records that verified; the file's format checked."""
    integ = out.integrity
    main, verified = records.get("triseek", ({}, None))
    fmt = main.get("format")
    if "triseek" in records and verified is not False:
        if fmt is None:
            raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record with a format)")
        if fmt != TRACE_FORMAT:
            raise TraceError(f"{path}: trace format {_short(fmt)}; this triseek reads {TRACE_FORMAT!r}")
    elif not (scan.library or "").startswith("triseek"):  # the record damaged or missing: whose file is it?
        if not (out.counts or records):
            raise TraceError(f"{path}: not a readable MCAP trace: no complete record")
        raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record with a format)")
    elif "triseek" not in records:
        integ.damaged("the 'triseek' metadata record is missing (the scenario is the attachment's)")
    attached = out.attached_scenario
    for name in ("triseek", "triseek.end"):
        values, ok = records.get(name, ({}, None))
        if ok is False:
            continue
        if name == "triseek" and attached is not None and values.get("scenario_toml", attached) != attached:
            # two scenarios: the attachment's CRC says it is as written, the record cannot say more
            integ.damaged("the 'triseek' metadata record's scenario differs from the attached scenario.toml, "
                          "whose CRC checks: the record is not used")
            continue
        out.metadata.update(values)
        if ok is None:
            out.unverified_metadata.update(values)
    out.metadata["format"] = TRACE_FORMAT
    if "scenario_toml" not in out.metadata and attached is not None:
        out.metadata["scenario_toml"] = attached


def _recovered(out: TraceContents, recoveries: list) -> None:
    """What the recoveries that made this file dropped is still missing: said, never forgotten."""
    integ = out.integrity
    for values, ok in recoveries:
        if ok is False:
            integ.damaged("a 'triseek.recovered' record fails its checksum: what recovery dropped is unknown")
            continue
        out.recovered = values
        if values.get("complete") != "true":
            text = f"recovered by `triseek trace recover` from a {values.get('status', 'damaged')} trace"
            try:
                text += ": " + json.loads(values.get("integrity_json", "{}"))["headline"]
            except (ValueError, KeyError, TypeError, RecursionError):
                pass
            if values.get("status") == "truncated":
                integ.cut(text)
            else:
                integ.damaged(text)


def _short(value, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _source(out: TraceContents, channel) -> None:
    src = (channel.metadata or {}).get("zenoh_source")
    if src:
        out.sources[channel.topic].add(src)


_PLACE = "x"  # a run id, only to spell the part of a key after it


def _expected_key(msg) -> str | None:
    """The key (after ``triseek/<run>/``) a message of its kind and sender is published on; ``None``:
    no key of a run carries it from that sender."""
    sender = msg.sender
    try:
        if isinstance(msg, messages.State):
            key = keys.state(_PLACE, sender) if roster.is_agent(sender) else None
        elif isinstance(msg, messages.Report):
            key = keys.report(_PLACE, sender) if sender in roster.LINK_ENDS else None
        elif isinstance(msg, messages.Diag):
            key = keys.diag(_PLACE, sender) if sender in (*roster.LINK_ENDS, roster.LAUNCHER) else None
        elif isinstance(msg, messages.Log):
            key = keys.log(_PLACE, sender)
        elif isinstance(msg, messages.Control):
            key = keys.control(_PLACE)
        elif isinstance(msg, messages.Netem):
            key = keys.netem(_PLACE)
        elif isinstance(msg, (messages.FieldQuery, messages.FieldSample)):
            key = keys.field_sample(_PLACE)
        elif isinstance(msg, messages.Tick):
            key = keys.clock_tick(_PLACE)
        else:
            key = keys.clock_done(_PLACE, sender)
    except ValueError:
        return None
    return None if key is None else key[len(keys.run_root(_PLACE)) + 1:]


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
    parts = topic.split("/", 2)
    if len(parts) < 3 or _expected_key(decoded) != parts[2]:
        out.misplaced[(topic, messages.SCHEMA_OF[type(decoded)])] += 1  # on another's key: not the run's data
        return
    if isinstance(decoded, messages.State):
        held = out.states[decoded.sender]
        old = held.get(decoded.step)
        if old is None or (old.gradient is None and decoded.gradient is not None
                           and (old.position, old.measurement) == (decoded.position, decoded.measurement)):
            held[decoded.step] = decoded
        elif (old.position, old.measurement) != (decoded.position, decoded.measurement) or (
                old.gradient is not None and decoded.gradient not in (None, old.gradient)):
            out.conflicts[decoded.sender] += 1  # never silently preferred to the first (as the agents do)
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


# -- recovering a torn or damaged trace -----------------------------------------------------------


def _check_triseek(path: Path, scan: _Scan, records: dict) -> None:
    """Raise :class:`TraceError` unless the scanned file is a triseek trace: no profile (triseek
    writes none) and triseek's metadata record of this format."""
    if scan.profile:
        raise TraceError(f"{path}: not a triseek trace (MCAP profile {_short(scan.profile)}): nothing written")
    values, verified = records.get("triseek", ({}, None))
    fmt = values.get("format")
    if fmt == TRACE_FORMAT and (verified is not False or (scan.library or "").startswith("triseek")):
        return  # (a record that fails its checksum in a file triseek wrote: ours, damaged)
    if verified is False:
        raise TraceError(f"{path}: its 'triseek' metadata record fails its checksum, so it cannot be told a "
                         "triseek trace: nothing written")
    if fmt is not None:
        raise TraceError(f"{path}: trace format {_short(fmt)}; this triseek recovers {TRACE_FORMAT!r}: nothing written")
    raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record): nothing written")


def recover(path: str | Path, out_path: str | Path | None = None, compress: bool = False,
            in_place: bool = False) -> dict:
    """Rewrite a torn or damaged triseek trace as a complete, indexed MCAP of every record that
    verifies: schemas, channels, the messages of every good chunk, the metadata records and the
    attachments. Into ``out_path``, or ``<name>.recovered.mcap`` beside it (never over an
    existing file); over the input (through a temporary file) only with ``in_place``. zstd
    chunks with ``compress``. Returns counts and the input's integrity.

    The new file carries a metadata record ``triseek.recovered``: the input's integrity and
    what was dropped, so that a review of it still says what is missing -- recovery makes a
    file readable, it never makes damage disappear. Another tool's MCAP is refused and nothing
    is written: a triseek trace has no profile and triseek's ``triseek`` metadata record."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    if out_path is not None and in_place:
        raise TraceError(f"{path}: give an output file or in place, not both")
    dest = path if in_place else Path(out_path) if out_path is not None else path.with_name(path.stem + ".recovered.mcap")
    if not in_place and dest.exists():
        same = dest.resolve() == path.resolve()
        raise TraceError(f"{dest}: {'that is the input (use --in-place)' if same else 'a file is already there'}: "
                         "nothing written")
    with _mapped(path) as buf:
        scan = _Scan(buf)  # first the whole file checked (in constant memory), then written
        if not scan.is_mcap():
            raise TraceError(f"{path}: not an MCAP file (bad magic)")
        records, messages_ok = {}, 0
        for kind, a, b in scan.records():
            if kind == "metadata":
                records.setdefault(a.name, (a.metadata, b))
            elif kind == "message" and a.startswith("triseek/"):
                messages_ok += 1
    _check_triseek(path, scan, records)
    integ = scan.integrity
    if not messages_ok:
        raise TraceError(f"{path}: nothing recoverable (no message of the run is intact): nothing written")
    if in_place and integ.status == "damaged" and not integ.complete:
        raise TraceError(f"{path}: {integ.headline()}: recovering it in place would drop that for good; "
                         "recover it into a new file (the default): nothing written")
    counts = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0}
    tmp = dest.with_name(dest.name + ".recovering")
    try:
        with _mapped(path) as buf, tmp.open("wb") as g:
            w = Writer(g, compression=CompressionType.ZSTD if compress else CompressionType.NONE, enable_data_crcs=True)
            w.start(profile="", library=f"triseek {version('triseek')} (recovered)")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for kind, a, b in _Scan(buf).records():
                if kind == "schema":
                    schema_ids[a.id] = w.register_schema(a.name, a.encoding, a.data)
                elif kind == "channel":
                    channel_ids[a.id] = w.register_channel(a.topic, a.message_encoding,
                                                           schema_ids.get(a.schema_id, 0), dict(a.metadata))
                    counts["channels"] += 1
                elif kind == "message":
                    w.add_message(channel_ids[b.channel_id], b.log_time, b.data, b.publish_time, b.sequence)
                    counts["messages"] += 1
                elif kind == "metadata" and b is not False:
                    values = dict(a.metadata)
                    w.add_metadata(a.name, sealed(a.name, values) if b else values)
                    counts["metadata"] += 1
                elif kind == "attachment":
                    w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
                    counts["attachments"] += 1
            w.add_metadata("triseek.recovered", sealed("triseek.recovered", {
                "from": str(path), "status": integ.status, "complete": json.dumps(integ.complete),
                "integrity_json": json.dumps(integ.as_dict())}))
            w.finish()
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    counts.update(path=str(dest), input_status=integ.status, input_complete=integ.complete,
                  dropped_chunks=len(integ.bad_chunks), problems=list(integ.problems))
    return counts
