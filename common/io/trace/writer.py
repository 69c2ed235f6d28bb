"""The trace writer: what the recorder and the in-process world record a run with."""

from __future__ import annotations

import json
from pathlib import Path

from common import messages, views
from common.io.clock import WallClock
from common.io.trace.format import (INVALID_SUFFIX, MESSAGE_ENCODING, NS_MAX, TraceError, host_lateness, json_schema,
                                    ns, run_metadata, sealed, version)

#: Views built at the finish are written in batches of this many messages, each ending a chunk:
#: the trace grows while they are built (the launcher waits on that), and a kill loses one batch.
VIEW_BATCH = 4096
#: The mcap writer's chunk size (bytes), as every trace is written (see :class:`TraceWriter`;
#: ``triseek bench trace`` times the writer's floor with it and :data:`DATA_CRCS`).
CHUNK_BYTES = 1 << 18
#: Whether the writer puts a CRC on the data section (see :class:`TraceWriter`).
DATA_CRCS = True


class TraceWriter:
    """Writes a run's trace: ``mcap.writer.Writer`` with schemas and channels registered on
    first use, the raw messages, the Foxglove views made from them, and the metadata.

    ``add(key, payload, log_s)`` takes a wire message received at simulated time ``log_s``;
    ``add_wire`` one received at a Unix time (the recorder's case: converted with the start
    time of the run's ``start`` control message). ``flush()`` ends the current chunk, so a crash
    loses only what came after it.

    Parameters
    ----------
    path : Path
        The trace file to create; never one that exists.
    run_id : str
        The run's id, in the metadata.
    scenario : Scenario
        The run's scenario; its resolved TOML goes into the metadata and the attachment.
    time_scale : float, optional
        Simulated seconds per wall second (default: the scenario's).
    engine : str
        ``zenoh`` or ``inproc``, in the metadata (``inproc`` runs on the ``virtual`` clock).
    with_views : bool
        Write the Foxglove views too.
    flush_every_sim_s : float, optional
        End a chunk every this many simulated seconds (in-process runs, which have no wall second).
    bound : dict, optional
        Theorem 1's bound (:func:`common.theory.bound_of`), when known up front: then even a torn
        trace has it.
    stamp_time : bool
        Log each message at the latest simulated stamp seen so far (the lockstep clock, which has
        no wall time to read).
    views_at_finish : bool
        Build the views only in :meth:`finish`, from the same messages in the same order, read
        back from the trace's raw channels (never held in memory: a long run's would not fit).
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
        # Uncompressed: compressing a chunk holds the GIL, which stalls the recorder's Zenoh
        # callbacks and, through back-pressure, the agents' publishers (docs/benchmarks.md);
        # `triseek trace recover --compress` compresses afterwards.
        # The data section's CRC (in DataEnd) covers what chunk CRCs do not: the header, the
        # metadata records and the chunks' own headers.
        # Small chunks: a crash or a full disk loses at most the open chunk, which must stay small
        # even in a run fast enough to fill one before the recorder's first flush()
        # (docs/robustness.md).
        self.writer = Writer(self.file, compression=CompressionType.NONE, chunk_size=CHUNK_BYTES, enable_data_crcs=DATA_CRCS)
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
        # agents); the views are built from the same messages, in the same order, at finish,
        # read back from the file (its chunks hold them in the order they were added)
        self.views_later = with_views and views_at_finish
        self.views_owed = 0  # messages whose views the finish builds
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
        """One message received on ``key``.

        Parameters
        ----------
        key : str
            The Zenoh key it came on (its raw channel's topic).
        payload : bytes
            The wire payload, kept as it is (a malformed one on a channel of its own).
        log_s : float or None
            Its receive time in simulated seconds; ``None``: from the run's clock (``recv_wall``).
        recv_wall : float, optional
            Its receive time, Unix seconds.
        source : str, optional
            The Zenoh session that published it (the id in its timestamp), kept as the
            channel's ``zenoh_source``.
        """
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
        log_ns = ns(log_s)
        seq = getattr(msg, "seq", 0) if msg is not None else 0
        self.writer.add_message(self._channel(channel_key, schema, source=source), log_time=log_ns, data=payload,
                                publish_time=ns(stamp), sequence=int(seq) & 0xFFFFFFFF)
        self.written += 1
        if msg is not None and self.views is not None:
            if self.views_later:
                self.views_owed += 1
            else:
                self._view(key, msg, log_ns)
        if self._next_flush_s is not None and log_s >= self._next_flush_s:
            self.flush()
            self._next_flush_s = log_s + self.flush_every_sim_s

    def _views_from_file(self, progress) -> None:
        """The views of the messages written so far, read back from the file in the order they were
        written; a flush after every :data:`VIEW_BATCH` of them, then ``progress(done, total)``."""
        from mcap.records import Channel, Message
        from mcap.stream_reader import StreamReader

        self.views_later = False
        self.flush()  # every raw message on disk; the views go after them
        total, left, done = self.views_owed, self.written, 0
        kind: dict[int, str] = {}  # channel id -> "raw", "invalid" or "view"
        topic: dict[int, str] = {}
        if not left:
            return
        with self.path.open("rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    kind[record.id] = ("view" if record.message_encoding != MESSAGE_ENCODING else
                                       "invalid" if record.topic.endswith(INVALID_SUFFIX) else "raw")
                    topic[record.id] = record.topic
                elif isinstance(record, Message) and kind[record.channel_id] != "view":
                    if kind[record.channel_id] == "raw":
                        done += 1
                        # it decoded when it was added: the same bytes decode the same way
                        self._view(topic[record.channel_id], messages.decode(record.data), record.log_time)
                        if done % VIEW_BATCH == 0 or done == total:
                            self.flush()
                            if progress is not None:
                                progress(done, total)
                    left -= 1
                    if not left:  # what follows is the views being written now
                        return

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
        log_ns = min(max(0, log_ns), NS_MAX)
        self.writer.add_message(self._channel(topic, schema, "json"), log_time=log_ns, data=views.encode(msg),
                                publish_time=log_ns)
        self.view_messages += 1

    def flush(self) -> None:
        self.writer.flush()  # ends the open chunk (mcap's Writer)
        self.file.flush()

    def finish(self, bound: dict | None = None, progress=None) -> None:
        """End the file: the views still to build (``views_at_finish``; ``progress(done, total)``
        after each batch of them), summary, index, and metadata ``triseek.end``; ``bound``
        (Theorem 1's, from :func:`common.theory.bound_of`), when the writer was not given it up
        front, is cached there for review. The writer never computes it: without one, review does."""
        if self.views_later:
            self._views_from_file(progress)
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
