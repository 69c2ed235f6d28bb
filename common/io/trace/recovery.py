"""``triseek trace recover``: a torn or damaged trace rewritten from every record that verifies."""

from __future__ import annotations

import json
import os
from pathlib import Path

from common.io.trace.format import TRACE_FORMAT, TraceError, sealed, short, version
from common.io.trace.records import mapped
from common.io.trace.scan import Scan


def _check_triseek(path: Path, scan: Scan, records: dict) -> None:
    """Raise :class:`TraceError` unless the scanned file is a triseek trace: no profile (triseek
    writes none) and triseek's metadata record of this format."""
    if scan.profile:
        raise TraceError(f"{path}: not a triseek trace (MCAP profile {short(scan.profile)}): nothing written")
    values, verified = records.get("triseek", ({}, None))
    fmt = values.get("format")
    if fmt == TRACE_FORMAT and (verified is not False or (scan.library or "").startswith("triseek")):
        return  # (a record that fails its checksum in a file triseek wrote: ours, damaged)
    if verified is False:
        raise TraceError(f"{path}: its 'triseek' metadata record fails its checksum, so it cannot be told a "
                         "triseek trace: nothing written")
    if fmt is not None:
        raise TraceError(f"{path}: trace format {short(fmt)}; this triseek recovers {TRACE_FORMAT!r}: nothing written")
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
    with mapped(path) as buf:
        scan = Scan(buf)  # first the whole file checked (in constant memory), then written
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
        with mapped(path) as buf, tmp.open("wb") as g:
            w = Writer(g, compression=CompressionType.ZSTD if compress else CompressionType.NONE, enable_data_crcs=True)
            w.start(profile="", library=f"triseek {version('triseek')} (recovered)")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for kind, a, b in Scan(buf).records():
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
