"""The MCAP trace of a run: what the recorder writes and how it is read back.

One module per concern, each importing only those before it:

- :mod:`~common.io.trace.format` -- what a trace holds: constants, the schema records, the
  metadata records and their checksums, :class:`TraceError`;
- :mod:`~common.io.trace.writer` -- :class:`TraceWriter`, used by the recorder and the
  in-process world;
- :mod:`~common.io.trace.integrity` -- :class:`Integrity`: what of a file could be checked, and
  what was found;
- :mod:`~common.io.trace.records`, :mod:`~common.io.trace.summary`, :mod:`~common.io.trace.scan`
  -- MCAP at the byte level: record bodies, the summary section, and the one pass over a file
  that checks every CRC and checksum before using what it covers;
- :mod:`~common.io.trace.tables` -- the rows that grow with a run (states, step rows, receive
  rows) as numpy columns, and as the mappings of decoded messages;
- :mod:`~common.io.trace.read` -- :func:`read_trace`, decoding into :class:`TraceContents`;
- :mod:`~common.io.trace.links` -- the per-link table, computed on those columns;
- :mod:`~common.io.trace.recovery` -- :func:`recover` (``triseek trace recover``).

Integrity: MCAP gives chunks and attachments a CRC, the summary section one in the footer, and
the data section as a whole one in DataEnd (the writer enables it); metadata records have none,
so triseek seals each of its own with a ``checksum`` key (:func:`metadata_checksum`). The
reader (:func:`read_trace`) checks all of them and uses nothing that fails: see
:class:`Integrity` for what it reports and :class:`~common.io.trace.scan.Scan` for how it reads.
"""

from common.io.trace.format import (CHECKSUM_KEY, INVALID_SUFFIX, JSON_SCHEMAS, MESSAGE_ENCODING, TRACE_FILE,
                                    TRACE_FORMAT, TraceError, host_lateness, json_schema, metadata_checksum,
                                    run_metadata, sealed, version)
from common.io.trace.integrity import BadChunk, Integrity
from common.io.trace.read import Collector, TraceContents, read_trace
from common.io.trace.records import MAGIC
from common.io.trace.recovery import recover
from common.io.trace.writer import TraceWriter

__all__ = [
    "CHECKSUM_KEY", "Collector", "INVALID_SUFFIX", "JSON_SCHEMAS", "MAGIC", "MESSAGE_ENCODING", "TRACE_FILE", "TRACE_FORMAT",
    "BadChunk", "Integrity", "TraceContents", "TraceError", "TraceWriter",
    "host_lateness", "json_schema", "metadata_checksum", "read_trace", "recover", "run_metadata", "sealed", "version",
]
