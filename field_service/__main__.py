"""``python -m field_service --scenario S --run R [zenoh flags]``: the field process.

A Zenoh queryable on ``triseek/<run>/field/sample`` answering f(x) (with the scenario's seeded
sensor noise); malformed queries get an error reply and are counted. Runs until SIGTERM/SIGINT
or the run's ``stop`` control message.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time

from common import keys, messages, roster
from common.io.clock import LockstepClock, WallClock
from common.io.netem import FaultyTransport, LinkLayer
from common.io.proc import (RECORDED_WAIT_S, CpuSpan, RecorderWatch, add_run_arguments, add_zenoh_arguments, close_session,
                            current_scheduling, hard_exit, start)
from common.io.transport import ZenohTransport
from field_service.service import FieldService


class FieldNode:
    """The field service's Zenoh side: serves :class:`~field_service.service.FieldService` on
    the run's query key (through the network layer's agent -> field link faults), sends its
    receive reports from a thread of its own, and publishes the final diag.

    Parameters
    ----------
    scenario : Scenario
        The field, the sensor noise, the link faults and the clock of the run.
    run_id : str
        The run whose ``field/sample`` key is served.
    session : zenoh.Session
        The field service's session, which :func:`main` closes.
    log : logging.Logger
        Where the serving and the final counts are told.
    stop : threading.Event
        Ends the serving (a signal, or the run's ``stop`` message).
    """

    def __init__(self, scenario, run_id: str, session, log: logging.Logger, stop: threading.Event):
        self.scenario, self.run_id, self.session, self.log, self.stop = scenario, run_id, session, log, stop
        self.cpu0 = time.process_time()
        self.realtime = current_scheduling()
        self.transport = ZenohTransport(session, scenario.congestion)
        self.layer = LinkLayer(scenario.faults, scenario.run.seed, applies=scenario.emulation)
        self.faulty = FaultyTransport(self.transport, roster.FIELD, self.layer, stop=stop)
        self.lockstep = scenario.run.clock == "lockstep"
        # Reports are sent by a thread of their own: a publication that blocks (congestion control)
        # must never hold up the query callback, and so the agents' measurements.
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.service = FieldService(scenario, run_id, publish=lambda key, payload: self.outbox.put((key, payload)),
                                    wall=time.time)
        self.lock = threading.Lock()  # queries and the final report never interleave
        # the CPU per query from the first reply to the last (a rejected query's too), without the
        # session's start-up and the run's end, as bench's baseline
        self.serving = CpuSpan()
        self.sender = threading.Thread(target=self._send_reports, name="reports", daemon=True)
        self.sender.start()
        self.recorder = None
        self._token = None

    def _send_reports(self) -> None:
        while (item := self.outbox.get()) is not None:
            try:
                self.transport.publish(*item)
            except Exception as err:  # a report is best effort; the service keeps answering
                self.log.warning("report not sent: %s", err)

    def _reply(self, payload: bytes) -> bytes:
        with self.lock:
            out = self.service.reply(payload)
            self.serving.mark()
            return out

    def _reply_in_virtual_time(self, payload: bytes) -> bytes:
        """On the lockstep clock: taken at the time the network layer says the query arrives
        (issued at its ``wall`` stamp, which is virtual time), answered at once -- the agent's
        time does not move while it waits."""
        sender, seq, issued = messages.peek(payload)
        with self.lock:
            self.service.clock.follow(issued)
            t_arr = self.layer.query_arrival(sender, seq, issued, issued) if sender else None
            out = self.service.reply(payload, at=issued if t_arr is None else t_arr)
            self.serving.mark()
            return out

    def _on_control(self, _key, payload: bytes) -> None:
        msg = _control(payload)
        if msg is None:
            return
        if msg.command == "start" and self.service.clock is None and not self.lockstep:
            with self.lock:
                self.service.clock = self.faulty.clock = WallClock(msg.start_wall, self.scenario.run.time_scale,
                                                                   "field-clock")
        elif msg.command == "stop":
            self.stop.set()

    def declare(self) -> None:
        """The report publisher, the queryable, the control subscriber, then the ``alive`` token."""
        run_id = self.run_id
        self.transport.declare_publisher(keys.report(run_id, roster.FIELD))
        # the agent -> field links' faults, applied where the queries arrive; a lost query is
        # ended without a reply two steps later (the querier has given up by then)
        if self.lockstep:
            self.service.clock = LockstepClock()
            self.transport.serve(keys.field_sample(run_id), self._reply_in_virtual_time)
        else:
            self.faulty.serve(keys.field_sample(run_id), self._reply, lost_after_s=2 * self.scenario.run.dt)
        self.transport.subscribe(keys.control(run_id), self._on_control)
        self._token = self.session.liveliness().declare_token(keys.alive(run_id, roster.FIELD))
        # before the diag: the recorder ends on taking it
        self.recorder = RecorderWatch(self.session, run_id, roster.FIELD)
        self.log.info("alive; serving %s (noise std %g)", keys.field_sample(run_id), self.scenario.noise_std)

    def serve_until_stopped(self) -> None:
        # no periodic wake-up: on a loaded host each one takes a core from the agents' queries
        # (docs/benchmarks.md)
        while not self.stop.wait(3600):
            pass

    def finish(self) -> None:
        """Answer what is still delayed, publish the final diag and wait for the recorder to hold it."""
        log, service, faulty = self.log, self.service, self.faulty
        self.transport.undeclare_all()  # no new queries from here on (publishers come back on use)
        if faulty.clock is not None:
            faulty.clock.run_pending()  # answer what is still delayed: the report covers every query taken
        with self.lock:
            service.flush_report()
            stats = {"status": "ok", "answered": service.answered, "rejected": service.rejected,
                     "realtime": self.realtime, "cpu_s": time.process_time() - self.cpu0,
                     "serving_cpu_s": self.serving.cpu_s, "served": self.serving.n}
            self.outbox.put((keys.diag(self.run_id, roster.FIELD),
                             messages.encode(messages.Diag(roster.FIELD, 1, service.clock.now() if service.clock else 0.0,
                                                           stats))))
        self.outbox.put(None)
        self.sender.join(3.0)
        held = self.recorder.wait(RECORDED_WAIT_S, self.stop.signalled)  # (stop is set: a stop message ends the service)
        if held != "recorded":
            log.warning("closing without the recorder's word that it holds the field service's messages: %s", held)
        log.info("stopping: answered %d queries, rejected %d%s", service.answered, service.rejected,
                 f" ({'; '.join(service.errors[:3])})" if service.errors else "")
        if faulty.unfaulted:
            log.warning("%d queries came before the start message and met no link fault", faulty.unfaulted)

    def close(self) -> None:
        """Undeclare everything (the session is the caller's to close)."""
        if self._token is not None:
            self._token.undeclare()
        self.transport.undeclare_all()


def _control(payload: bytes) -> messages.Control | None:
    try:
        msg = messages.decode(payload)
    except messages.MessageError:
        return None
    return msg if isinstance(msg, messages.Control) else None


def main(scenario_path: str, run_id: str, zenoh_args) -> int:
    log, stop, scenario, session, code = start(roster.FIELD, scenario_path, zenoh_args, realtime=True)
    if code:
        return code
    node = FieldNode(scenario, run_id, session, log, stop)
    try:
        node.declare()
        node.serve_until_stopped()
        node.finish()
        return 0
    finally:
        node.close()
        if not close_session(session, log, scenario.run.clock):
            hard_exit(0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m field_service", description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    add_zenoh_arguments(parser)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args))
