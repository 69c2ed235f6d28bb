"""One pass over the bytes of an MCAP trace that trusts nothing it cannot check."""

from __future__ import annotations

import mmap
import struct
import zlib
from collections import defaultdict

from common.io.trace.format import CHECKSUM_KEY, OUR_METADATA, metadata_checksum
from common.io.trace.integrity import BadChunk, Integrity
from common.io.trace.records import (ATTACHMENT, ATTACHMENT_INDEX, CHANNEL, CHUNK, CHUNK_INDEX, DATA_END, FOOTER,
                                     FOOTER_SIZE, HEADER, MAGIC, MAX_CHUNK, MESSAGE, MESSAGE_INDEX, METADATA,
                                     METADATA_INDEX, SCHEMA, STATISTICS, SUMMARY_OFFSET, Cursor, Malformed,
                                     decompress, next_verified)
from common.io.trace.summary import Index, footer_index, summary_at

#: A mapped file's pages are released behind the reader in steps of this many bytes.
_RELEASE_BYTES = 8 << 20


class Scan:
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
        self.index: Index | None = None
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
        self._crc, self._crc_at = 0, 0  # the CRC of the bytes before ``_crc_at``
        self._released = 0  # the bytes before this one are released from memory (a mapped file's)

    # -- entry -----------------------------------------------------------------------------
    def is_mcap(self) -> bool:
        head = bytes(self.buf[:8])
        if head == MAGIC:
            return True
        # one damaged opening magic in front of a header record and a closing magic: still ours to read
        if self.n > 17 and self.buf[8] == HEADER and bytes(self.buf[-8:]) == MAGIC:
            self.integrity.damaged("the file's opening magic is damaged", lost=False)
            return True
        return False

    def records(self):
        from mcap.records import Attachment, Metadata

        self.index = footer_index(self.buf, self.integrity)
        limit = self.index.summary_start if self.index is not None else self.n
        pos = 8
        while pos < limit:
            self._passed(pos)
            end = pos + 9 + struct.unpack_from("<Q", self.buf, pos + 1)[0] if pos + 9 <= limit else None
            if end is None or end > limit:  # its header or its body runs past the data section
                pos = self._short(pos, limit)
                if pos is None:
                    break
                continue
            op = self.buf[pos]
            try:
                if op == CHUNK:
                    yield from self._chunk(pos, end)
                elif op == MESSAGE_INDEX:
                    self._message_index(pos, end)
                elif op == METADATA:
                    meta = self._metadata(pos, end)
                    if meta is not None:
                        name, values, verified = meta
                        yield "metadata", Metadata(name=name, metadata=values), verified
                elif op == ATTACHMENT:
                    att = self._attachment(pos, end)
                    if att is not None:
                        yield "attachment", Attachment(*att), None
                elif op == HEADER and pos == 8:
                    c = Cursor(self.buf, pos + 9, end)
                    self.profile, self.library = c.string(), c.string()
                elif op == DATA_END:
                    self._data_end(pos, end)
                    break
                else:
                    raise Malformed(f"a record a triseek trace never has here (opcode 0x{op:02x})")
            except Malformed as err:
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
        c = Cursor(self.buf, pos + 9, end)
        start_ns, end_ns, size, crc, compression, records = c.chunk()
        c.done()
        reason = None
        data = None
        if self.index is not None and pos not in self.index.chunks:
            reason = "a chunk the summary's index does not list (not read)"
        elif compression == "":
            data = records if size == len(records) else None
            reason = None if data is not None else "its size does not match its header"
        elif size > MAX_CHUNK:
            reason = f"its header claims {size} bytes uncompressed"
        else:
            try:
                data = decompress(compression, records, size)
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
            except Malformed as err:
                reason = f"its records do not parse ({err})"
        if reason is not None:
            self._last_chunk = self._bad(pos, reason, start_ns, end_ns)
            return
        self._last_chunk = None
        self.integrity.chunks += 1
        self.chunks_read[pos] = sum(1 for r in parsed if r[0] == "message")
        yield from self._emit(parsed)

    def _chunk_records(self, data) -> list:
        from mcap.records import Message

        out, pos, n = [], 0, len(data)
        while pos < n:
            if pos + 9 > n:
                raise Malformed("a record header runs past the chunk")
            op = data[pos]
            end = pos + 9 + struct.unpack_from("<Q", data, pos + 1)[0]
            if end > n:
                raise Malformed("a record runs past the chunk")
            c = Cursor(data, pos + 9, end)
            if op == MESSAGE:
                cid, seq, log_ns, pub_ns = c.u16(), c.u32(), c.u64(), c.u64()
                out.append(("message", cid, Message(channel_id=cid, log_time=log_ns, data=bytes(data[c.pos:end]),
                                                    publish_time=pub_ns, sequence=seq)))
            elif op == SCHEMA:
                schema = c.schema()
                c.done()
                out.append(("schema", schema.id, schema))
            elif op == CHANNEL:
                channel = c.channel()
                c.done()
                out.append(("channel", channel.id, channel))
            else:
                raise Malformed(f"a record a chunk never holds (opcode 0x{op:02x})")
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
        c = Cursor(self.buf, pos + 9, end)
        cid = c.u16()
        size = c.u32()
        if size % 16:
            raise Malformed("a message index whose entries are not 16 bytes each")
        c.take(size)
        c.done()  # (a chunk whose opcode was damaged into this one's does not parse as one)
        entries = size // 16
        bad = self._last_chunk
        if bad is not None:
            bad.channels.append(self._topic(cid))
            bad.messages = (bad.messages or 0) + entries

    def _metadata(self, pos: int, end: int):
        c = Cursor(self.buf, pos + 9, end)
        name, values = c.metadata()
        c.done()
        check = values.get(CHECKSUM_KEY)
        if check is None:
            verified = None
            if name in OUR_METADATA:
                self.integrity.unchecked(f"metadata record {name!r}: no checksum (written by an older triseek)")
        else:
            verified = check == metadata_checksum(name, values)
            if not verified:
                self.integrity.damaged(f"metadata record {name!r} at byte {pos} fails its checksum: not used")
        self.metadata_read[pos] = (name, verified)
        return name, {k: v for k, v in values.items() if k != CHECKSUM_KEY}, verified

    def _attachment(self, pos: int, end: int):
        c = Cursor(self.buf, pos + 9, end)
        log_ns, create_ns, name, media, data, crc_at, crc = c.attachment()
        c.done()
        self.attachments_read.add(pos)
        if crc == 0:
            self.integrity.unchecked(f"attachment {name!r}: no CRC")
        elif zlib.crc32(self.buf[pos + 9:crc_at]) != crc:
            self.integrity.damaged(f"attachment {name!r} at byte {pos} fails its CRC: not used", lost=False)
            return None
        return create_ns, log_ns, name, media, data

    def _data_end(self, pos: int, end: int) -> None:
        crc = Cursor(self.buf, pos + 9, end).u32()
        self.data_end = end
        if crc == 0:
            self.integrity.unchecked("the data section as a whole: no CRC (written by an older triseek)")
        elif self._passed(pos) != crc:
            self._data_crc_failed = True

    def _passed(self, pos: int) -> int:
        """Every byte before ``pos`` is read (``pos`` never goes back): the data section's CRC
        taken on to it, and a mapped file's pages behind it released, so that reading a trace
        holds a bounded part of it in memory. Returns the CRC of the bytes before ``pos``."""
        if pos > self._crc_at:
            with memoryview(self.buf) as view:
                self._crc = zlib.crc32(view[self._crc_at:pos], self._crc)
            self._crc_at = pos
        release = getattr(self.buf, "madvise", None) if hasattr(mmap, "MADV_DONTNEED") else None
        if release is not None and pos - self._released >= _RELEASE_BYTES:
            upto = pos - pos % mmap.PAGESIZE
            release(mmap.MADV_DONTNEED, self._released, upto - self._released)
            self._released = upto
        return self._crc

    # -- after the data section ---------------------------------------------------------------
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
            if pos == self.n or pos + 9 > self.n or (self.buf[pos] != FOOTER and
                                                      pos + 9 + struct.unpack_from("<Q", self.buf, pos + 1)[0] > self.n):
                where = "after its data section" if pos == self.data_end else "inside its summary section"
                self.integrity.cut(f"the file ends {where}, without its summary index and footer (`triseek "
                                   "trace recover` rewrites them)", lost=False)
                return
            op, length = self.buf[pos], struct.unpack_from("<Q", self.buf, pos + 1)[0]
            if op == FOOTER:
                after = pos + FOOTER_SIZE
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
                index = summary_at(self.buf, pos, self.integrity)
                if after + 8 < self.n:
                    self.integrity.damaged(f"{self.n - after - 8} bytes after the end of the MCAP file", lost=False)
                if index is not None:
                    self.index = index
                return
            if op not in (SCHEMA, CHANNEL, CHUNK_INDEX, ATTACHMENT_INDEX, METADATA_INDEX, STATISTICS,
                          SUMMARY_OFFSET):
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
                nxt = end - 13 if end - 13 > pos and self.buf[end - 13] == DATA_END else None
        else:
            nxt, end = next_verified(self.buf, pos + 1), self.n
        stop = nxt if nxt is not None else end
        # with a verified index, what the skipped bytes held is known: the cross-check says if it was lost
        self.integrity.damaged(f"{why}; bytes {pos}..{stop} skipped", lost=self.index is None)
        return nxt


    def _topic(self, cid: int) -> str:
        ch = self.channels.get(cid)
        if ch is not None:
            return ch.topic
        if self.index is not None and cid in self.index.channels:
            return self.index.channels[cid].topic
        return f"channel {cid} (its definition is in a damaged chunk)"

