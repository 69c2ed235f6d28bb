"""Scenario, fault and sweep files as TOML text: the one reader, the writer of a resolved
scenario, and :class:`ScenarioError`, the error that names the file, the key and what was expected.

Part of :mod:`common.scenario`, which re-exports what is public here.
"""

from __future__ import annotations

import os
import re
import stat
import tomllib
from pathlib import Path

#: A scenario, fault or sweep file larger than this is refused unread (one of 16 terms and a
#: fault plan is a few kB; tomllib takes about a second on 256 KiB of tables and dotted keys).
MAX_FILE_BYTES = 256 << 10
#: Nesting of arrays and tables, and parts of a dotted key, beyond which a file is refused before
#: it is parsed: tomllib recurses on nesting and takes time quadratic in a dotted key's parts
#: at every table header (a 20000-part key in 40 kB took it minutes). A scenario needs 5.
MAX_TOML_DEPTH = 8

class ScenarioError(ValueError):
    """A scenario file is malformed; ``str(err)`` is ``"<file>: <key>: <what was expected>"``, one
    line (a character that would break it, from the file name or a key, is escaped)."""

    def __init__(self, file: str | Path, key: str, message: str):
        self.file, self.key = str(file), key
        text = f"{file}: {_cut(key, 120)}: {message}" if key else f"{file}: {message}"
        super().__init__(_one_line(text))


def _one_line(text: str, limit: int = 2000) -> str:
    """``text`` with every character that is not printable escaped (newlines, U+2028, controls), cut to ``limit``."""
    return _cut("".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in text), limit)


def read_toml(path: str | Path) -> dict:
    """The TOML document in ``path``: the one reader of scenario, fault and sweep files. Raises
    :class:`ScenarioError` naming the file and what was wrong.

    Only a regular file is read (opened without blocking, so a FIFO is refused, not waited on), at
    most :data:`MAX_FILE_BYTES` of it; its nesting and dotted keys are checked before tomllib sees
    it (:data:`MAX_TOML_DEPTH`)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as err:
        raise ScenarioError(path, "", f"cannot read: {err.strerror or err}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ScenarioError(path, "", f"not a regular file ({_file_kind(mode)}): not a scenario")
        chunks, size = [], 0
        while size <= MAX_FILE_BYTES:  # one byte more than allowed says it is too large
            chunk = os.read(fd, MAX_FILE_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        data = b"".join(chunks)
    except OSError as err:
        raise ScenarioError(path, "", f"cannot read: {err.strerror or err}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError(path, "", f"larger than {MAX_FILE_BYTES // 1024} KiB: not a scenario")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(path, "", f"not UTF-8 text (byte {err.start}): not a TOML file") from None
    too_deep = _toml_too_deep(text)
    if too_deep:
        raise ScenarioError(path, "", f"not a scenario: {too_deep}")
    try:
        return tomllib.loads(text)
    except ValueError as err:  # TOMLDecodeError, and Python's own limit on an integer's digits
        raise ScenarioError(path, "", f"not valid TOML: {err}") from None
    except RecursionError:  # not reached after _toml_too_deep; kept so that no input gives a traceback
        raise ScenarioError(path, "", "not valid TOML: nested too deeply") from None


def _file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


#: What the nesting check of a TOML text looks at: strings and comments (skipped whole; an
#: unterminated one runs to the end of its line or of the text, so every character is scanned
#: once), brackets and braces, dots, and what ends a key (``=``, ``,``, a newline).
_TOML_TOKEN = re.compile(r'''"""(?:[^\\]|\\.)*?(?:"""|\Z)|\'\'\'.*?(?:\'\'\'|\Z)|"(?:[^"\\\n]|\\.)*(?:"|$)|\'[^\'\n]*(?:\'|$)|#[^\n]*|[\[\]{}.=,\n]''',
                         re.S | re.M)


def _toml_too_deep(text: str) -> str | None:
    """Why ``text`` nests arrays or tables more than :data:`MAX_TOML_DEPTH` deep, or has a dotted key
    of more parts, or ``None``. Outside strings a dot is a dotted key's separator, or the one dot
    of a float or a time, so more than one between two key ends is a dotted key (or not TOML)."""
    depth = dots = 0
    for m in _TOML_TOKEN.finditer(text):
        c = m.group()
        if c in ("[", "{"):
            depth, dots = depth + 1, 0
            if depth > MAX_TOML_DEPTH:
                return f"nested too deeply: arrays or tables more than {MAX_TOML_DEPTH} levels (line {text.count(chr(10), 0, m.start()) + 1})"
        elif c in ("]", "}"):
            depth, dots = depth - 1, 0
        elif c == ".":
            dots += 1
            if dots >= MAX_TOML_DEPTH:
                return f"a dotted key of more than {MAX_TOML_DEPTH} parts (line {text.count(chr(10), 0, m.start()) + 1})"
        elif c in ("=", ",", "\n"):
            dots = 0
    return None


def to_toml(doc: dict) -> str:
    """TOML text of a scenario-shaped dict (tables, arrays of tables, scalars, lists, ``None`` omitted)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(e) for e in v) + "]"
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, dict):  # inline table (inside an array of tables)
            return "{ " + ", ".join(f"{k} = {val(e)}" for k, e in v.items() if e is not None) + " }"
        return str(v)

    def table(name, t, out):
        scalars = {k: v for k, v in t.items() if v is not None and not isinstance(v, dict)
                   and not (isinstance(v, list) and v and all(isinstance(e, dict) for e in v))}
        if name:
            out.append(f"[{name}]")
        out += [f"{k} = {val(v)}" for k, v in scalars.items()]
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{name}.{k}" if name else k, v, out)
            elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
                for item in v:
                    out.append(f"[[{name}.{k}]]" if name else f"[[{k}]]")
                    out += [f"{kk} = {val(vv)}" for kk, vv in item.items()]

    out: list[str] = []
    table("", doc, out)
    return "\n".join(out) + "\n"


def _short(v, limit: int = 60) -> str:
    """``repr(v)`` (a string as itself), cut to ``limit`` characters: a 400-digit integer, a 300 kB
    list or a deeply nested one is not an error message."""
    try:
        text = repr(v)
    except RecursionError:
        text = f"<a {type(v).__name__} nested too deeply>"
    return _cut(text, limit)


def _cut(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."
