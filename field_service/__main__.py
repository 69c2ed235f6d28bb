"""``python -m field_service --scenario S --run R [zenoh flags]``: the field process.

A Zenoh queryable on ``triseek/<run>/field/sample`` answering f(x) (with the scenario's seeded
sensor noise); malformed queries get an error reply and are counted. Runs until SIGTERM/SIGINT
or the run's ``stop`` control message.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time

from common import keys, messages, roster
from common.io.proc import (RECORDED_WAIT_S, CpuSpan, RecorderWatch, add_zenoh_arguments, close_session,
                            current_scheduling, hard_exit, start)


def main(scenario_path: str, run_id: str, zenoh_args) -> int:
    from common.io.clock import LockstepClock, WallClock
    from common.io.netem import FaultyTransport, LinkLayer
    from common.io.transport import ZenohTransport
    from field_service.service import FieldService

    log, stop, scenario, session, code = start(roster.FIELD, scenario_path, zenoh_args, realtime=True)
    if code:
        return code
    cpu0 = time.process_time()
    realtime = current_scheduling()
    transport = ZenohTransport(session, scenario.congestion)
    layer = LinkLayer(scenario.faults, scenario.run.seed, applies=scenario.emulation)
    faulty = FaultyTransport(transport, roster.FIELD, layer, stop=stop)
    lockstep = scenario.run.clock == "lockstep"
    # Reports are sent by a thread of their own: a publication that blocks (congestion control)
    # must never hold up the query callback, and so the agents' measurements.
    outbox: queue.SimpleQueue = queue.SimpleQueue()
    service = FieldService(scenario, run_id, publish=lambda key, payload: outbox.put((key, payload)), wall=time.time)
    lock = threading.Lock()  # queries and the final report never interleave
    # the CPU per query from the first reply to the last (a rejected query's too), without the
    # session's start-up and the run's end, as bench's baseline
    serving = CpuSpan()

    def send_reports() -> None:
        while (item := outbox.get()) is not None:
            try:
                transport.publish(*item)
            except Exception as err:  # a report is best effort; the service keeps answering
                log.warning("report not sent: %s", err)

    sender = threading.Thread(target=send_reports, name="reports", daemon=True)
    sender.start()

    def reply(payload: bytes) -> bytes:
        with lock:
            out = service.reply(payload)
            serving.mark()
            return out

    def reply_in_virtual_time(payload: bytes) -> bytes:
        """On the lockstep clock: taken at the time the network layer says the query arrives
        (issued at its ``wall`` stamp, which is virtual time), answered at once -- the agent's
        time does not move while it waits."""
        sender, seq, issued = messages.peek(payload)
        with lock:
            service.clock.follow(issued)
            t_arr = layer.query_arrival(sender, seq, issued, issued) if sender else None
            out = service.reply(payload, at=issued if t_arr is None else t_arr)
            serving.mark()
            return out


    def on_control(_key, payload: bytes) -> None:
        msg = _control(payload)
        if msg is None:
            return
        if msg.command == "start" and service.clock is None and not lockstep:
            with lock:
                service.clock = faulty.clock = WallClock(msg.start_wall, scenario.run.time_scale, "field-clock")
        elif msg.command == "stop":
            stop.set()

    token = None
    try:
        transport.declare_publisher(keys.report(run_id, roster.FIELD))
        # the agent -> field links' faults, applied where the queries arrive; a lost query is
        # ended without a reply two steps later (the querier has given up by then)
        if lockstep:
            service.clock = LockstepClock()
            transport.serve(keys.field_sample(run_id), reply_in_virtual_time)
        else:
            faulty.serve(keys.field_sample(run_id), reply, lost_after_s=2 * scenario.run.dt)
        transport.subscribe(keys.control(run_id), on_control)
        token = session.liveliness().declare_token(keys.alive(run_id, roster.FIELD))
        recorder = RecorderWatch(session, run_id, roster.FIELD)  # before the diag: the recorder ends on taking it
        log.info("alive; serving %s (noise std %g)", keys.field_sample(run_id), scenario.noise_std)
        # block until told to stop, with no periodic wake-up: on a loaded host each one takes a
        # core from the agents' queries (docs/benchmarks.md)
        while not stop.wait(3600):
            pass
        transport.undeclare_all()  # no new queries from here on (publishers come back on use)
        if faulty.clock is not None:
            faulty.clock.run_pending()  # answer what is still delayed: the report covers every query taken
        with lock:
            service.flush_report()
            stats = {"status": "ok", "answered": service.answered, "rejected": service.rejected,
                     "realtime": realtime, "cpu_s": time.process_time() - cpu0,
                     "serving_cpu_s": serving.cpu_s, "served": serving.n}
            outbox.put((keys.diag(run_id, roster.FIELD),
                        messages.encode(messages.Diag(roster.FIELD, 1, service.clock.now() if service.clock else 0.0, stats))))
        outbox.put(None)
        sender.join(3.0)
        held = recorder.wait(RECORDED_WAIT_S, stop.signalled)  # (stop is set: a stop message ends the service)
        if held != "recorded":
            log.warning("closing without the recorder's word that it holds the field service's messages: %s", held)
        log.info("stopping: answered %d queries, rejected %d%s", service.answered, service.rejected,
                 f" ({'; '.join(service.errors[:3])})" if service.errors else "")
        if faulty.unfaulted:
            log.warning("%d queries came before the start message and met no link fault", faulty.unfaulted)
        return 0
    finally:
        if token is not None:
            token.undeclare()
        transport.undeclare_all()
        if not close_session(session, log, scenario.run.clock):
            hard_exit(0)


def _control(payload: bytes) -> messages.Control | None:
    try:
        msg = messages.decode(payload)
    except messages.MessageError:
        return None
    return msg if isinstance(msg, messages.Control) else None


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m field_service", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args))
