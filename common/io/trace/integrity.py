"""Integrity: what of a trace file could be checked, and what was found."""

from __future__ import annotations

from dataclasses import dataclass, field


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

