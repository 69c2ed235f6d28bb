"""What a triseek trace holds, as the writer writes it and the reader expects it.

Raw channels (the ground truth): one per Zenoh key (topic = the key), message encoding
``msgpack``, with a ``jsonschema`` schema record per message schema (``triseek.state/1``, ...)
describing the map. ``log_time`` is the receive time and ``publish_time`` the sender's
``stamp``, both in nanoseconds on the run's simulated timeline; ``sequence`` is the sender's
``seq``. View channels (``json``, Foxglove schemas): see :mod:`common.views`.

Metadata record ``triseek`` (written first, so a trace cut short still has it): ``format``, the
run id, the resolved scenario (TOML), ``time_scale``, the seed, triseek's and Zenoh's versions,
the git revision where known, the host, the ``engine`` (``zenoh`` or ``inproc``); the scenario
file is attached as ``scenario.toml``. Metadata ``triseek.end`` (written by a clean finish):
message counts and the wall start time. ``triseek trace recover`` adds ``triseek.recovered``.
MCAP gives metadata records no CRC, so triseek seals each of its own with a ``checksum`` key
(:func:`metadata_checksum`).
"""

from __future__ import annotations

import dataclasses
import json
import socket
import types
import typing
import zlib
from pathlib import Path

from common import messages

TRACE_FORMAT = "triseek.trace/1"
#: A run folder's trace.
TRACE_FILE = "trace.mcap"
MESSAGE_ENCODING = "msgpack"
#: Payloads that do not decode are kept on the channel ``<key>#invalid`` (no schema).
INVALID_SUFFIX = "#invalid"
NS_MAX = 2**63 - 1


def ns(seconds: float) -> int:
    """Nanoseconds for an MCAP time field (unsigned 64 bit): clamped, never an error."""
    if not seconds > 0:
        return 0
    return min(int(round(seconds * 1e9)), NS_MAX) if seconds < 9.2e9 else NS_MAX


# -- JSON Schemas of the raw channels' schema records: the message dataclasses' own ---------------

_J_NUM = {"type": "number"}
_J_STR = {"type": "string"}
_J_INT = {"type": "integer", "minimum": 0}
_J_VEC = {"type": "array", "items": _J_NUM, "minItems": 2, "maxItems": 2}
_J_ROWS = {"type": "array", "items": {"type": "array"}}
_J_PLAIN = {str: _J_STR, int: _J_INT, float: _J_NUM, bool: {"type": "boolean"}, dict: {"type": "object"},
            list: {"type": "array"}}


def _json_of(kind) -> dict:
    """The JSON Schema of a field of Python type ``kind`` (a type hint of a message dataclass)."""
    if kind in _J_PLAIN:
        return _J_PLAIN[kind]
    if kind == tuple[float, float]:
        return _J_VEC
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is list:  # a list of rows (report rows, [role, until] pairs)
        return _J_ROWS
    if origin in (types.UnionType, typing.Union) and len(args) == 2 and args[1] is type(None):
        return {"anyOf": [_json_of(args[0]), {"type": "null"}]}
    raise TypeError(f"no JSON Schema for a message field of type {kind!r}")


def _json_properties(cls) -> dict:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    order = [*messages.HEAD, *(name for name in fields if name not in messages.HEAD)]  # the wire's head first
    return {"schema": _J_STR, **{name: fields[name].metadata.get("json") or _json_of(hints[name]) for name in order}}


#: The JSON Schema properties (of the msgpack map) of each message schema.
JSON_SCHEMAS = {schema: _json_properties(cls) for cls, schema in messages.SCHEMA_OF.items()}
_J_HEAD = {"schema": _J_STR, "sender": _J_STR, "seq": _J_INT, "stamp": _J_NUM}


def json_schema(name: str) -> bytes:
    """The JSON Schema record (draft 2020-12) of message schema ``name`` for a trace's raw
    channels; a schema without a dataclass (``FIELD_ERROR``) gets the common head."""
    props = JSON_SCHEMAS.get(name, _J_HEAD)  # never a crash: an unknown name gets the head
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name,
                       "type": "object", "properties": props, "required": sorted(_J_HEAD)}).encode()


def run_metadata(run_id: str, scenario_toml: str, time_scale: float, seed: int, engine: str) -> dict:
    """The ``triseek`` metadata record of a trace (all values strings, as MCAP wants).

    Parameters
    ----------
    run_id : str
        The run's id.
    scenario_toml : str
        The resolved scenario, as every process of the run read it.
    time_scale : float
        Simulated seconds per wall second (wall clock; recorded on any clock).
    seed : int
        The scenario's seed.
    engine : str
        ``"zenoh"`` (separate processes) or ``"inproc"`` (the in-process world).
    """
    return {
        "format": TRACE_FORMAT,
        "run_id": run_id,
        "engine": engine,
        "time_scale": repr(float(time_scale)),
        "scenario_toml": scenario_toml,
        "seed": str(seed),
        "git_revision": _git_revision(),
        "triseek_version": version("triseek"),
        "zenoh_version": version("eclipse-zenoh"),
        "host": socket.gethostname(),
    }


def host_lateness(diags: dict) -> dict:
    """The agents' wake-up lateness on the wall clock (ms), from their final reports: the median
    of their p50s, the worst p99 and the max (``{}`` off the wall clock)."""
    keys = ("wake_lateness_p50_ms", "wake_lateness_p99_ms", "wake_lateness_max_ms")
    got = [d for d in diags.values() if all(isinstance(d.get(k), (int, float)) for k in keys)]
    if not got:
        return {}
    return {"p50": float(sorted(d["wake_lateness_p50_ms"] for d in got)[len(got) // 2]),
            "p99": max(d["wake_lateness_p99_ms"] for d in got), "max": max(d["wake_lateness_max_ms"] for d in got)}


def _git_revision() -> str:
    """The source tree's commit where triseek runs from a checkout, else ``unknown``."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=2)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def version(dist: str) -> str:
    """The installed version of a distribution, or ``unknown``."""
    from importlib import metadata  # (only a trace's writer asks: its readers do without the import)

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


class TraceError(ValueError):
    """A file that is not a readable triseek trace; the text says why."""


#: Metadata records triseek writes (each sealed with a ``checksum``).
OUR_METADATA = ("triseek", "triseek.end", "triseek.recovered")
CHECKSUM_KEY = "checksum"


def metadata_checksum(name: str, values: dict) -> str:
    """The ``checksum`` value sealing a triseek metadata record: CRC-32 of the canonical JSON
    ``[name, [[key, value], ...]]`` (keys sorted, the checksum itself left out)."""
    body = json.dumps([name, sorted((k, v) for k, v in values.items() if k != CHECKSUM_KEY)],
                      ensure_ascii=False, separators=(",", ":"))
    return f"crc32:{zlib.crc32(body.encode()):08x}"


def sealed(name: str, values: dict) -> dict:
    """``values`` with the checksum a reader verifies (MCAP has no CRC on metadata records)."""
    return {**values, CHECKSUM_KEY: metadata_checksum(name, values)}


def short(value, n: int = 60) -> str:
    """``repr(value)``, cut to ``n`` characters for an error message."""
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."

