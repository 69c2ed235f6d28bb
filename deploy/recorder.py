"""``python -m deploy.recorder --run R --scenario S --out TRACE [zenoh flags]``: the recorder.

Subscribes to the run's whole key space and writes every sample as received into an MCAP trace
(format in :mod:`common.trace`). Flushes a chunk at least once a second, so a crash loses at
most the last second; finishes the file (summary, metadata, attachment) on SIGTERM/SIGINT, or
after the run's ``stop`` control message once the agents (and their final reports) are gone.
"""

from __future__ import annotations

import argparse
import queue
import socket
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

from common import keys, messages
from common.proc import SessionError, TokenWatcher, add_zenoh_arguments, close_session, hard_exit, open_session, start
from common.scenario import to_toml
from common.trace import MESSAGE_ENCODING, TRACE_FORMAT, json_schema

FLUSH_EVERY_S = 1.0
LINK_TIMEOUT_S = 30.0
#: After the run's stop message, how long the recorder waits for the agents' final reports.
AGENTS_GONE_S = 10.0


class TraceWriter:
    """Wraps ``mcap.writer.Writer``: schemas and channels registered on first use."""

    def __init__(self, path: Path, run_id: str, time_scale: float, seed: int = 0):
        from mcap.writer import CompressionType, Writer

        self.file = path.open("wb")
        # Uncompressed on purpose: zstd compression of a chunk holds the GIL, which stalls this
        # process's Zenoh callbacks, and with the low-latency transport that back-pressure
        # reached the agents' publishers (measured: 23 deadline misses in a 40 s run at
        # time_scale 2 with zstd, 0-6 without). A 500 s run is about 1.5 MB.
        self.writer = Writer(self.file, compression=CompressionType.NONE)
        self.writer.start(profile="", library=f"triseek {_version('triseek')}")
        self.run_id, self.time_scale, self.seed = run_id, time_scale, seed
        self.start_wall: float | None = None
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.written = 0
        self.invalid = 0
        self.stopped = False

    def _channel(self, key: str, schema: str | None) -> int:
        ch = self.channels.get(key)
        if ch is None:
            sid = 0
            if schema is not None:
                sid = self.schemas.get(schema)
                if sid is None:
                    sid = self.writer.register_schema(schema, "jsonschema", json_schema(schema))
                    self.schemas[schema] = sid
            ch = self.writer.register_channel(key, MESSAGE_ENCODING, sid, {"zenoh_key": key})
            self.channels[key] = ch
        return ch

    def sim_ns(self, wall: float) -> int:
        if self.start_wall is None:
            return 0
        return max(0, int(round((wall - self.start_wall) * self.time_scale * 1e9)))

    def add(self, key: str, payload: bytes, recv_wall: float) -> None:
        try:
            msg = messages.decode(payload)
            schema = messages.SCHEMA_OF[type(msg)]
        except messages.MessageError:  # kept raw: the trace records what was on the wire
            msg, schema = None, None
            self.invalid += 1
        if isinstance(msg, messages.Control) and msg.command == "start" and self.start_wall is None:
            self.start_wall = msg.start_wall
        if isinstance(msg, messages.Control) and msg.command == "stop":
            self.stopped = True
        stamp = getattr(msg, "stamp", 0.0) if msg is not None else 0.0
        seq = getattr(msg, "seq", 0) if msg is not None else 0
        self.writer.add_message(self._channel(key, schema), log_time=self.sim_ns(recv_wall), data=payload,
                                publish_time=int(round(stamp * 1e9)), sequence=int(seq) & 0xFFFFFFFF)
        self.written += 1

    def flush(self) -> None:
        self.writer.flush()

    def finish(self, scenario_toml: str) -> None:
        meta = {
            "format": TRACE_FORMAT,
            "run_id": self.run_id,
            "time_scale": repr(self.time_scale),
            "start_wall": repr(self.start_wall) if self.start_wall is not None else "",
            "scenario_toml": scenario_toml,
            "seed": str(self.seed),
            "git_revision": _git_revision(),
            "triseek_version": _version("triseek"),
            "zenoh_version": _version("eclipse-zenoh"),
            "host": socket.gethostname(),
            "messages": str(self.written),
            "invalid_messages": str(self.invalid),
        }
        self.writer.add_metadata("triseek", meta)
        now = time.time_ns()
        self.writer.add_attachment(now, now, "scenario.toml", "application/toml", scenario_toml.encode())
        self.writer.finish()
        self.file.close()


def _git_revision() -> str:
    """The source tree's commit where triseek runs from a checkout, else ``unknown``."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=2)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def main(scenario_path: str, run_id: str, out: Path, zenoh_args) -> int:
    log, stop, scenario, _, code = start("recorder", scenario_path, zenoh_args, connect=False)
    if code:
        return code
    scenario_toml = to_toml(scenario.resolved())
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = TraceWriter(out, run_id, scenario.run.time_scale, scenario.run.seed)
    try:
        session = open_session(zenoh_args)
    except SessionError as err:
        log.error("%s", err)
        writer.finish(scenario_toml)  # an empty but complete trace, not a torn file
        return 1
    sub = token = ready = agents = None
    try:
        sub = session.declare_subscriber(
            keys.everything(run_id),
            lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), time.time())))
        token = session.liveliness().declare_token(keys.alive(run_id, "recorder"))
        agents = TokenWatcher(session, keys.all_alive(run_id))
        missing = agents.wait({"0", "1", "2", "field"}, LINK_TIMEOUT_S, stop)
        if missing:
            log.error("no link to %s after %.0f s; recording what arrives", ", ".join(sorted(missing)), LINK_TIMEOUT_S)
        else:
            ready = session.liveliness().declare_token(keys.ready(run_id, "recorder"))
        log.info("alive; recording %s to %s", keys.everything(run_id), out)
        next_flush = time.monotonic() + FLUSH_EVERY_S
        stop_by = None  # after the run's stop message: until the agents are gone, at most AGENTS_GONE_S
        while not stop.is_set():
            try:
                writer.add(*inbox.get(timeout=0.1))
            except queue.Empty:
                pass
            if writer.stopped and stop_by is None:
                stop_by = time.monotonic() + AGENTS_GONE_S
            if stop_by is not None:
                with agents.cond:
                    gone = not (agents.roles & {"0", "1", "2"})
                if (gone and inbox.empty()) or time.monotonic() > stop_by:
                    break
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + FLUSH_EVERY_S
        return 0
    finally:
        # finish the trace whatever happens while letting go of Zenoh
        try:
            for entity in (agents, ready, token, sub):
                if entity is not None:
                    try:
                        entity.close() if isinstance(entity, TokenWatcher) else entity.undeclare()
                    except Exception as err:  # the session may be going down; the trace matters more
                        log.warning("undeclare failed: %s", err)
            while True:  # what arrived before the subscriber went away
                try:
                    writer.add(*inbox.get_nowait())
                except queue.Empty:
                    break
        finally:
            writer.finish(scenario_toml)
            log.info("trace finished: %d messages (%d invalid) on %d channels", writer.written, writer.invalid,
                     len(writer.channels))
        if not close_session(session, log):
            hard_exit(0)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m deploy.recorder", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")
    parser.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args.out, args))
