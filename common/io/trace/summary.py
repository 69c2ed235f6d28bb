"""An MCAP file's summary section, used only where the footer's CRC vouches for it: to name what
the data section should hold and to find the next record after damage, never as the way in."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

from common.io.trace.integrity import Integrity
from common.io.trace.records import (ATTACHMENT_INDEX, CHANNEL, CHUNK_INDEX, FOOTER, FOOTER_SIZE, MAGIC,
                                     METADATA_INDEX, SCHEMA, STATISTICS, Cursor, Malformed)


@dataclass
class Index:
    """A summary section that verified against the footer's CRC."""

    summary_start: int
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    chunks: dict = field(default_factory=dict)  # offset -> (start_ns, end_ns, length, channel ids)
    metadata: dict = field(default_factory=dict)  # offset -> name
    attachments: dict = field(default_factory=dict)  # offset -> name
    message_count: int | None = None
    channel_counts: dict = field(default_factory=dict)


def footer_index(buf, integrity: Integrity) -> Index | None:
    """The summary section, if the file ends in a footer whose CRC it matches."""
    n = len(buf)
    if n < 8 + FOOTER_SIZE + 8 or bytes(buf[-8:]) != MAGIC:
        return None
    return summary_at(buf, n - 8 - FOOTER_SIZE, integrity)


def summary_at(buf, footer: int, integrity: Integrity) -> Index | None:
    """The summary section the footer at byte ``footer`` points to, if its CRC matches; what is
    wrong with it goes into ``integrity`` (never as lost data: the data section is read anyway)."""
    if buf[footer] != FOOTER or struct.unpack_from("<Q", buf, footer + 1)[0] != 20:
        return None
    start, _offsets, crc = struct.unpack_from("<QQI", buf, footer + 9)
    if not 8 < start <= footer:
        integrity.damaged("the footer points outside the file: the summary is not used", lost=False)
        return None
    if crc == 0:
        integrity.unchecked("the summary section: no CRC")
        return None
    if zlib.crc32(buf[start:footer + 9 + 16]) != crc:
        integrity.damaged("the summary section fails its CRC: not used (the data section was read record "
                          "by record)", lost=False)
        return None
    index = Index(start)
    pos = start
    try:
        while pos < footer:
            c = Cursor(buf, pos + 9, pos + 9 + struct.unpack_from("<Q", buf, pos + 1)[0])
            if c.end > footer:
                raise Malformed("a record runs into the footer")
            op = buf[pos]
            if op == CHANNEL:
                channel = c.channel()
                index.channels[channel.id] = channel
            elif op == SCHEMA:
                schema = c.schema()
                index.schemas[schema.id] = schema
            elif op == CHUNK_INDEX:
                start_ns, end_ns, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
                index.chunks[offset] = (start_ns, end_ns, length, sorted(c.u16_u64_map()))
            elif op == METADATA_INDEX:
                offset, _length = c.u64(), c.u64()
                index.metadata[offset] = c.string()
            elif op == ATTACHMENT_INDEX:
                offset, _length, _log, _create, _size = c.u64(), c.u64(), c.u64(), c.u64(), c.u64()
                index.attachments[offset] = c.string()
            elif op == STATISTICS:
                index.message_count = c.u64()
                c.u16(), c.u32(), c.u32(), c.u32(), c.u32(), c.u64(), c.u64()
                index.channel_counts = c.u16_u64_map()
            pos = c.end
    except (Malformed, struct.error) as err:
        integrity.damaged(f"the summary section does not parse ({err}): not used", lost=False)
        return None
    return index
