"""The link emulator's capture: ``packets.pcapng``, every packet it saw, with its fate.

A pcapng file (IETF draft-ietf-opsawg-pcapng; Wireshark, tshark and scapy read it) of one section:
an Interface Description Block per directed link, named as the link is (``0->1``), of link type
``LINKTYPE_RAW`` (101: each packet is an IPv4 packet, as the TUN devices carry it), written before
the link's first packet; then an Enhanced Packet Block per packet the link took, in the order the
emulator took them, its first ``snaplen`` bytes and its length on the wire, stamped on the run's
clock (microseconds; the run's start wall time plus its simulated time, so Wireshark's time since
the first packet is the run's time; before the start, the wall time), with the packet's fate as
its comment: ``delivered delay_ms=D``, ``duplicated delay_ms=D1,D2``, ``lost``, ``partitioned``,
``queue-drop``, ``radio-lost``, or ``unfaulted`` (before the start, passed on as it came).
"""

from __future__ import annotations

import os
import struct

#: Its name in the run folder.
PCAP_FILE = "packets.pcapng"
LINKTYPE_RAW = 101
DEFAULT_SNAPLEN = 256
MAX_SNAPLEN = 65535
_SHB, _IDB, _EPB = 0x0A0D0D0A, 0x00000001, 0x00000006
_BYTE_ORDER_MAGIC = 0x1A2B3C4D
_OPT_END, _OPT_COMMENT, _OPT_IF_NAME, _OPT_SHB_USERAPPL = 0, 1, 2, 4


def _option(code: int, value: bytes) -> bytes:
    return struct.pack("<HH", code, len(value)) + value + b"\0" * (-len(value) % 4)


def _block(kind: int, body: bytes) -> bytes:
    body += b"\0" * (-len(body) % 4)
    total = len(body) + 12
    return struct.pack("<II", kind, total) + body + struct.pack("<I", total)


class PcapWriter:
    """Writes ``path`` as packets come (:meth:`packet`); :meth:`close` flushes it.

    Parameters
    ----------
    path : path-like
        The file, created (or emptied).
    snaplen : int
        The most bytes of a packet kept (its length on the wire is kept whole).
    """

    def __init__(self, path, snaplen: int = DEFAULT_SNAPLEN):
        if not 1 <= snaplen <= MAX_SNAPLEN:
            raise ValueError(f"snaplen must be within [1, {MAX_SNAPLEN}], got {snaplen}")
        self.snaplen = snaplen
        self.packets = 0
        self.bytes = 0
        self.error: str | None = None  # why it stopped writing (a full disk): the network goes on without it
        self._ids: dict[str, int] = {}
        # (the emulator runs as root; the run folder's files are its user's alone: 0600)
        self._f = open(path, "wb", buffering=1 << 16, opener=lambda p, flags: os.open(p, flags, 0o600))
        options = _option(_OPT_SHB_USERAPPL, b"triseek link emulator") + _option(_OPT_END, b"")
        # byte-order magic, version 1.0, section length unknown (-1)
        self._write(_block(_SHB, struct.pack("<IHHq", _BYTE_ORDER_MAGIC, 1, 0, -1) + options))

    def _write(self, data: bytes) -> None:
        if self.error is not None:
            return
        try:
            self._f.write(data)
        except OSError as err:
            self.error = f"{err.strerror or err}: the capture ends at packet {self.packets}"
            return
        self.bytes += len(data)

    def _interface(self, link: str) -> int:
        n = self._ids.get(link)
        if n is None:
            n = self._ids[link] = len(self._ids)
            options = _option(_OPT_IF_NAME, link.encode()) + _option(_OPT_END, b"")
            self._write(_block(_IDB, struct.pack("<HHI", LINKTYPE_RAW, 0, self.snaplen) + options))
        return n

    def packet(self, link: str, stamp_s: float, pkt: bytes, comment: str) -> None:
        """One packet of directed link ``link`` at ``stamp_s`` (seconds since the epoch) and its fate."""
        n = self._interface(link)
        us = max(0, int(round(stamp_s * 1e6)))
        data = pkt[:self.snaplen]
        body = (struct.pack("<IIIII", n, us >> 32, us & 0xFFFFFFFF, len(data), len(pkt)) + data
                + b"\0" * (-len(data) % 4) + _option(_OPT_COMMENT, comment.encode()) + _option(_OPT_END, b""))
        self._write(_block(_EPB, body))
        if self.error is None:
            self.packets += 1

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError as err:  # what was buffered could not be written
                self.error = self.error or f"{err.strerror or err}: the capture's last packets were not written"
