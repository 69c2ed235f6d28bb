"""A sweep's append-only results file, ``DIR/results.jsonl``: what makes a sweep resumable.

The first line is a header naming the sweep's setup (:func:`setup_of`); every other line is one
finished point's row, appended and flushed as the point ends, so a sweep stopped by Ctrl-C or
killed loses only the points it was running. A sweep run again into the same folder keeps the
rows whose point key (:func:`point_key`) it finds and runs the other points, after removing what
a point it did not finish left behind (:func:`leftovers`). ``results.json`` and the CSV files
are written from all the rows, in the points' order, when every point is done.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

ROWS_FILE = "results.jsonl"
FORMAT = "triseek-sweep-rows/1"


class ResumeError(Exception):
    """A results folder this sweep cannot resume: another setup's rows, or a damaged file."""


def point_key(point: dict) -> str:
    """A point's identity in the rows file: its axis values and seed, in column order."""
    return json.dumps(point)


def setup_of(sweep_name: str, tasks: list[tuple], fingerprint: str) -> dict:
    """The header of a sweep's rows file: a digest of everything its rows depend on (each point's
    scenario, engine, trace and security settings) and the machine's arithmetic fingerprint."""
    what = [[doc, point, engine, trace is not None, secure] for doc, point, engine, trace, _b, _o, secure in tasks]
    digest = hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()
    return {"format": FORMAT, "sweep": sweep_name, "points": len(tasks), "setup": digest, "arithmetic": fingerprint}


def leftovers(out: Path, name: str) -> list[Path]:
    """What a point named ``name`` (its run id) may have left in ``out``: its Zenoh run folder and
    its trace, those that exist."""
    return [p for p in (out / "runs" / name, out / "traces" / f"{name}.mcap") if p.is_symlink() or p.exists()]


def remove(path: Path) -> None:
    """A point's leftover: a folder with what it holds, a file or a link (never what it points to)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


class RowsFile:
    """The rows file of one sweep in ``out``: :attr:`rows` the finished points' rows by point key,
    :meth:`append` one more. Opened on an existing file of the same setup it resumes; without
    one, or with ``fresh``, it starts with the header alone.

    Raises :class:`ResumeError` for a file of another setup or with a line that is not a row."""

    def __init__(self, out: Path, header: dict, fresh: bool = False):
        self.path = out / ROWS_FILE
        self.rows: dict[str, dict] = {}
        try:
            resume = self.path.exists() and not fresh
            if resume:
                self.rows = self._read(header)
            if resume and self.path.stat().st_size:
                self._file = self.path.open("a")
            else:
                self._file = self.path.open("w")
                self._write(header)
        except OSError as err:
            raise ResumeError(f"{self.path}: cannot be read or written ({err.strerror or err})") from None

    def _read(self, header: dict) -> dict[str, dict]:
        data = self.path.read_bytes()
        whole = data[:data.rfind(b"\n") + 1]
        if len(whole) < len(data):  # a line cut by a kill: the point is run again
            with self.path.open("r+b") as f:
                f.truncate(len(whole))
        lines = whole.decode("utf-8", "replace").splitlines()
        if not lines:
            return {}
        again = "give another --out, or --fresh to start over"
        try:
            found = json.loads(lines[0])
        except ValueError:
            found = None
        if not isinstance(found, dict) or found.get("format") != FORMAT:
            raise ResumeError(f"{self.path}: not a sweep's rows file; {again}")
        if found.get("arithmetic") != header["arithmetic"]:
            raise ResumeError(f"{self.path}: rows of a machine whose arithmetic differs (fingerprint "
                              f"{found.get('arithmetic')}, here {header['arithmetic']}): its rows are not this "
                              f"machine's; {again}")
        if found.get("setup") != header["setup"]:
            raise ResumeError(f"{self.path}: the rows of another sweep setup ({found.get('sweep')!r}, "
                              f"{found.get('points')} points: its file, engine or options differ); {again}")
        rows = {}
        for n, line in enumerate(lines[1:], start=2):
            try:
                row = json.loads(line)
            except ValueError:
                row = None
            if not isinstance(row, dict) or not isinstance(row.get("key"), str) or not isinstance(row.get("row"), dict):
                raise ResumeError(f"{self.path}: line {n} is not a result row; {again}")
            rows[row["key"]] = row["row"]
        return rows

    def _write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def append(self, point: dict, row: dict) -> None:
        """One finished point's row, on disk before this returns (flushed to the kernel: a killed
        process loses none of it)."""
        self._write({"key": point_key(point), "row": row})
        self.rows[point_key(point)] = row

    def close(self) -> None:
        self._file.close()
