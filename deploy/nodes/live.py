"""``python -m deploy.nodes.live``: a run's live view, served to the Foxglove app over WebSocket.

Started by ``triseek run --live`` once the run's processes are linked, as role ``live`` (its own
certificate; the ACL lets it listen to the run's keys and send nothing in): it takes every
message of the run, builds the views the trace gets from them (:class:`common.views.ViewBuilder`:
``/tf``, ``/triseek/scene``, ``/triseek/trails``, ``/triseek/field``, the per-agent plots, the
radio, ``/triseek/log``) and serves them with Foxglove's SDK (``foxglove.start_server``), one
channel per view topic with its JSON Schema, and the server's time the run's simulated time (the
newest stamp seen). The one-off views (the field, the robots' fixtures) are sent again when a
viewer subscribes and every :data:`ONCE_EVERY_S`. It runs at a lower priority than the run's
processes and is not part of the run: nothing waits for it, and its end is not the run's.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import sys
import time

from common import keys, messages, roster, views
from common.io.proc import SessionError, add_run_arguments, add_zenoh_arguments, close_session, open_session, start
from common.io.trace.format import ns

#: Wall seconds between two sendings of the one-off views; and between two time broadcasts.
ONCE_EVERY_S, TIME_EVERY_S = 5.0, 0.05
#: The most messages waiting for their views; beyond it the newest are dropped and counted (the
#: run's publishers never wait for the live view).
INBOX_MAX = 100_000
#: What its log says once it serves and listens to the run (the launcher waits for it).
SERVING = "serving the live view on"


class LiveView:
    """The views of one run on a Foxglove WebSocket server (``host:port``)."""

    def __init__(self, scenario, run_id: str, host: str, port: int):
        import foxglove

        self._foxglove = foxglove
        live = self

        class Listener(foxglove.ServerListener):
            def on_subscribe(self, client, channel) -> None:  # a viewer that came late: the one-off views again
                live.once_due = True

        self.once_due = True
        self.server = foxglove.start_server(name=f"triseek {run_id}", host=host, port=port,
                                            capabilities=[foxglove.Capability.Time], server_listener=Listener())
        self.builder = views.ViewBuilder(scenario)
        # every view's channel from the start: a viewer subscribed on the first advertisement
        # gets a view's first message too (a channel made at its first message would lose it)
        self.channels = {topic: self._new_channel(topic, schema) for topic, schema in self.builder.topics().items()}
        self.once = [self.builder.field_grid(), self.builder.fixtures()]
        self.now_ns = 0
        self.sent = self.errors = 0
        self._last_once = self._last_time = 0.0

    def _new_channel(self, topic: str, schema: str):
        fg = self._foxglove
        return fg.Channel(topic, schema=fg.Schema(name=schema, encoding="jsonschema", data=views.schema_bytes(schema)),
                          message_encoding="json")

    def _log(self, topic: str, _schema: str, log_ns: int, msg: dict) -> None:
        self.channels[topic].log(views.encode(msg), log_time=log_ns)
        self.sent += 1

    def take(self, key: str, payload: bytes) -> None:
        """One message of the run: its views, on their channels, at its stamp."""
        try:
            msg = messages.decode(payload)
        except messages.MessageError:
            self.errors += 1
            return
        stamp_ns = ns(getattr(msg, "stamp", 0.0))
        self.now_ns = max(self.now_ns, stamp_ns)
        try:
            for view in self.builder.on_message(key, msg, stamp_ns):
                self._log(*view)
        except (ValueError, TypeError, KeyError, IndexError, OverflowError):
            self.errors += 1  # a valid message the views cannot draw (absurd values): counted, never fatal

    def tick(self) -> None:
        """The one-off views again when due, and the server's time."""
        wall = time.monotonic()
        if self.once_due or wall - self._last_once >= ONCE_EVERY_S:
            # (here, not in the server's callback: by now the new subscription is in place)
            self._last_once, self.once_due = wall, False
            for view in self.once:
                self._log(*view)
        if wall - self._last_time >= TIME_EVERY_S:
            self._last_time = wall
            self.server.broadcast_time(self.now_ns)

    def stop(self) -> None:
        self.server.stop()


def main(scenario_path: str, run_id: str, host: str, port: int, zenoh_args) -> int:
    log, stop, scenario, _, code = start(roster.LIVE, scenario_path, zenoh_args, connect=False)
    if code:
        return code
    # the run's processes first: no real-time priority (start() asks it on the lockstep clock)
    # before any thread of Zenoh or of the server exists, and a lower one than theirs
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(10)
    try:
        live = LiveView(scenario, run_id, host, port)
    except Exception as err:  # the port taken, most likely: one line, and the run goes on without it
        log.error("cannot serve the live view on %s:%d: %s", host, port, err)
        return 1
    try:
        session = open_session(zenoh_args, roster.LIVE, scenario.run.clock)
    except SessionError as err:
        log.error("%s", err)
        live.stop()
        return 1
    inbox: queue.Queue = queue.Queue(INBOX_MAX)
    dropped = 0

    def on_sample(sample) -> None:
        nonlocal dropped
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            dropped += 1

    sub = session.declare_subscriber(keys.everything(run_id), on_sample)
    log.info("%s ws://%s:%d (Foxglove: Open connection, Foxglove WebSocket)", SERVING, host, live.server.port)
    try:
        while not stop.is_set():
            try:
                live.take(*inbox.get(timeout=TIME_EVERY_S))
            except queue.Empty:
                pass
            live.tick()
        return 0
    finally:
        log.info("live view stopped: %d view messages sent, %d messages it could not draw, %d dropped behind",
                 live.sent, live.errors, dropped)
        try:
            sub.undeclare()
        except Exception as err:  # the session may be going down
            log.warning("undeclare failed: %s", err)
        close_session(session, log)
        live.stop()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m deploy.nodes.live", description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    parser.add_argument("--host", default="127.0.0.1", help="the address the WebSocket server listens on")
    parser.add_argument("--port", type=int, default=8765, help="its port")
    add_zenoh_arguments(parser)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args.host, args.port, args))
