"""MCAP's records at the byte level, as the scanner reads them: bounded reads that fail as
:class:`Malformed` instead of running past a record, one parser per record body, and the
search for the next record whose own check passes."""

from __future__ import annotations

import os
import re
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path

from common.io.trace.format import CHECKSUM_KEY, metadata_checksum

MAGIC = b"\x89MCAP0\r\n"
(HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, CHUNK_INDEX, ATTACHMENT,
 ATTACHMENT_INDEX, STATISTICS, METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END) = range(1, 16)
FOOTER_SIZE = 9 + 20
#: Far above the chunk size a triseek writer uses; a header claiming more is damage.
MAX_CHUNK = 1 << 30


class Malformed(Exception):
    """A record whose bytes do not parse."""


class Cursor:
    """Bounded little-endian reads in ``buf[pos:end]``; :class:`Malformed` past the end."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def _need(self, n: int) -> int:
        at = self.pos
        if n < 0 or at + n > self.end:
            raise Malformed(f"a field runs past its record (byte {at})")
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
            raise Malformed("a string that is not UTF-8") from None

    def str_map(self) -> dict:
        return self._map(self.string, self.string)

    def u16_u64_map(self) -> dict:
        return self._map(self.u16, self.u64)

    def _map(self, key, value) -> dict:
        """An MCAP map: its byte length, then ``key()``/``value()`` pairs filling it exactly."""
        n = self.u32()
        end = self.pos + n  # from after the length
        if end > self.end:
            raise Malformed("a map runs past its record")
        out = {}
        while self.pos < end:
            k = key()
            out[k] = value()
        if self.pos != end:
            raise Malformed("a map's length does not match its entries")
        return out

    def done(self) -> None:
        if self.pos != self.end:
            raise Malformed(f"{self.end - self.pos} bytes left over in its record")

    # -- record bodies (the caller checks with done() that nothing is left over) ---------------
    def schema(self):
        """A Schema record's body, as ``mcap.records.Schema``."""
        from mcap.records import Schema

        sid = self.u16()
        name, encoding = self.string(), self.string()
        return Schema(id=sid, name=name, encoding=encoding, data=bytes(self.take(self.u32())))

    def channel(self):
        """A Channel record's body, as ``mcap.records.Channel``."""
        from mcap.records import Channel

        cid, sid = self.u16(), self.u16()
        topic, encoding = self.string(), self.string()
        return Channel(id=cid, topic=topic, message_encoding=encoding, metadata=self.str_map(), schema_id=sid)

    def chunk(self) -> tuple:
        """A Chunk record's body: ``(start_ns, end_ns, uncompressed size, crc, compression, records)``."""
        start_ns, end_ns, size, crc = self.u64(), self.u64(), self.u64(), self.u32()
        compression = self.string()
        return start_ns, end_ns, size, crc, compression, self.take(self.u64())

    def attachment(self) -> tuple:
        """An Attachment record's body: ``(log_ns, create_ns, name, media type, data, crc_at, crc)``,
        ``crc_at`` the offset where its CRC begins (the CRC covers the record from its body's start)."""
        log_ns, create_ns = self.u64(), self.u64()
        name, media = self.string(), self.string()
        data = bytes(self.take(self.u64()))
        crc_at = self.pos
        return log_ns, create_ns, name, media, data, crc_at, self.u32()

    def metadata(self) -> tuple:
        """A Metadata record's body: ``(name, values)``."""
        return self.string(), self.str_map()


def decompress(compression: str, data, size: int) -> bytes:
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
def mapped(path: Path):
    """The file's bytes, memory-mapped (a trace can be larger than is worth reading into memory)."""
    import mmap

    with path.open("rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            yield mm


_CANDIDATE = re.compile(rb"[\x06\x09\x0c]")  # the opcodes of chunks, attachments and metadata records


def next_verified(buf, start: int) -> int | None:
    """The first offset after ``start`` where a record with its own check that passes begins:
    a chunk (CRC), an attachment (CRC) or a sealed metadata record (checksum)."""
    n = len(buf)
    for m in _CANDIDATE.finditer(buf, start):
        pos = m.start()
        if pos + 9 > n:
            return None
        end = pos + 9 + struct.unpack_from("<Q", buf, pos + 1)[0]
        if end > n:
            continue
        if _verifies(buf, buf[pos], pos, end):
            return pos
    return None


def _verifies(buf, op: int, pos: int, end: int) -> bool:
    c = Cursor(buf, pos + 9, end)
    try:
        if op == CHUNK:
            _s, _e, size, crc, compression, records = c.chunk()
            c.done()
            if crc == 0 or (compression == "" and size != len(records)) or size > MAX_CHUNK:
                return False
            return zlib.crc32(records if compression == "" else decompress(compression, records, size)) == crc
        if op == ATTACHMENT:
            *_body, crc_at, crc = c.attachment()
            c.done()
            return crc != 0 and zlib.crc32(buf[pos + 9:crc_at]) == crc
        name, values = c.metadata()
        c.done()
        return values.get(CHECKSUM_KEY) == metadata_checksum(name, values)
    except Exception:  # a candidate that is not a record: any failure means no  # noqa: BLE001
        return False
