"""Reading a trace back: its messages decoded into :class:`TraceContents`, its metadata checked,
and every message held to the key its kind and sender are published on."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from common import keys, messages, roster
from common.io.trace.format import TRACE_FORMAT, TraceError, ns, short
from common.io.trace.integrity import Integrity
from common.io.trace.records import mapped
from common.io.trace.scan import Scan
from common.io.trace.tables import ReceivedTable, StateTable, StepTable


@dataclass
class TraceContents:
    """Decoded contents of a trace, as review, the summary and the tests need them.

    What grows with the run -- the states, the step rows, the receive-report rows -- is held in
    numpy columns (:mod:`common.io.trace.tables`), a few bytes a row; everything else is a few
    entries per process or per channel. :meth:`settle` folds what was taken into the columns."""

    metadata: dict = field(default_factory=dict)  # ``triseek`` and ``triseek.end`` merged
    states: dict = field(default_factory=lambda: defaultdict(StateTable))  # sender -> step -> State
    diags: dict = field(default_factory=dict)  # agent -> stats
    service_diags: dict = field(default_factory=dict)  # another process (the field service) -> stats
    netem: dict | None = None  # the link emulator's last counters (packet emulation)
    received: dict = field(default_factory=lambda: defaultdict(ReceivedTable))  # receiver -> [ReceivedRow]
    steps: dict = field(default_factory=lambda: defaultdict(StepTable))  # agent -> step -> StepRow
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

    def settle(self) -> TraceContents:
        """Fold the rows taken into the tables' columns, and the conflicts they hold into
        :attr:`conflicts`; returns ``self``."""
        for table in (*self.states.values(), *self.steps.values(), *self.received.values()):
            table.settle()
        for sender, table in self.states.items():
            if table.conflicts:
                self.conflicts[sender] = table.conflicts
        return self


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
        with mapped(path) as buf:
            scan = Scan(buf)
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
    return out.settle()


def _metadata_of(out: TraceContents, records: dict, scan: Scan, path: Path) -> None:
    """``out.metadata`` from the records that verified; the file's format checked."""
    integ = out.integrity
    main, verified = records.get("triseek", ({}, None))
    fmt = main.get("format")
    if "triseek" in records and verified is not False:
        if fmt is None:
            raise TraceError(f"{path}: not a triseek trace (no 'triseek' metadata record with a format)")
        if fmt != TRACE_FORMAT:
            raise TraceError(f"{path}: trace format {short(fmt)}; this triseek reads {TRACE_FORMAT!r}")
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


def _source(out: TraceContents, channel) -> None:
    src = (channel.metadata or {}).get("zenoh_source")
    if src:
        out.sources[channel.topic].add(src)


class Collector:
    """A run's record without a file: :class:`TraceContents` of messages as they are published
    (``add(key, payload, t)``, ``t`` in simulated seconds), decoded as :func:`read_trace` decodes
    a trace's -- what the in-process world hands to the judge."""

    def __init__(self, engine: str):
        self._contents = TraceContents(metadata={"engine": engine})

    @property
    def contents(self) -> TraceContents:
        """What was added so far, settled."""
        return self._contents.settle()

    def add(self, key: str, payload: bytes, t: float) -> None:
        _take(self._contents, key, _Message(ns(t), payload))


class _Message:
    __slots__ = ("log_time", "data")

    def __init__(self, log_time: int, data: bytes):
        self.log_time, self.data = log_time, data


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
    if len(parts) < 3 or keys.expected_key(messages.SCHEMA_OF[type(decoded)], decoded.sender) != parts[2]:
        out.misplaced[(topic, messages.SCHEMA_OF[type(decoded)])] += 1  # on another's key: not the run's data
        return
    if isinstance(decoded, messages.State):
        out.states[decoded.sender].add(decoded)  # the first for its step kept (:class:`StateTable`)
    elif isinstance(decoded, messages.Report):
        out.received[decoded.sender].extend(decoded.received)
        if decoded.steps:
            out.steps[decoded.sender].extend(decoded.steps)
    elif isinstance(decoded, messages.Diag):
        (out.diags if roster.is_agent(decoded.sender) else out.service_diags)[decoded.sender] = decoded.stats
    elif isinstance(decoded, messages.Netem):
        if out.netem is None or not out.netem.get("final"):
            out.netem = decoded.stats
    elif isinstance(decoded, messages.Log):
        out.logs.append((msg.log_time, decoded.sender, decoded.level, decoded.text))

