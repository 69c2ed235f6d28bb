"""``python -m agents --id {0,1,2} --scenario S --run R [zenoh flags]``: one robot process.

Declares its subscribers, then its liveliness token ``alive/<id>``; waits for the launcher's
start message; steps on the common grid ``t_k = k dt`` from the broadcast start time; publishes
a diag report; exits 0 (130 if stopped by a signal, 2 for a bad scenario, 1 on other errors).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from common import keys, messages
from common.proc import TokenWatcher, add_zenoh_arguments, close_session, hard_exit, start


def main(agent_id: int, scenario_path: str, run_id: str, zenoh_args, start_timeout: float) -> int:
    import zenoh

    from agents.runtime import FaultyLinks, Inbox, Interrupted, drive
    from agents.step import Agent
    from common.clock import WallClock
    from common.faults import DelayLine, Links
    from common.transport import ZenohTransport

    role = str(agent_id)
    log, stop, scenario, session, code = start(f"agent{role}", scenario_path, zenoh_args)
    if code:
        return code
    transport = ZenohTransport(session)
    token = ready = peers_watch = delay_line = None
    started = threading.Event()
    code = 1
    try:
        agent = Agent(agent_id, scenario, run_id, publish=None)
        inbox = Inbox(agent)  # also takes over agent.publish: sends happen outside its lock
        links = Links(scenario.faults, scenario.run.seed)
        delay_line = DelayLine(f"agent{role}-delays")
        faulty = FaultyLinks(agent, inbox, transport, links, delay_line)
        for expr in agent.subscriptions():
            transport.subscribe(expr, faulty.on_state)

        def on_liveliness(sample) -> None:  # a peer's token went (crashed, cut off) or came back
            peer = keys.role_of(str(sample.key_expr))
            if peer in ("0", "1", "2") and peer != role:
                with inbox.cond:
                    if sample.kind == zenoh.SampleKind.DELETE:
                        agent.peer_gone(int(peer))
                        log.warning("agent %s gone (liveliness)", peer)
                    else:
                        agent.peer_back(int(peer))
                    inbox.cond.notify_all()

        peers_watch = session.liveliness().declare_subscriber(keys.all_alive(run_id), on_liveliness)

        def on_control(_key, payload):
            try:
                msg = messages.decode(payload)
            except messages.MessageError as err:
                log.warning("dropped control message: %s", err)
                return
            if isinstance(msg, messages.Control) and msg.command == "start" and not started.is_set():
                with inbox.cond:
                    agent.clock = WallClock(msg.start_wall, scenario.run.time_scale)
                started.set()
            elif isinstance(msg, messages.Control) and msg.command == "stop":
                stop.set()

        transport.subscribe(keys.control(run_id), on_control)
        transport.declare_publisher(keys.state(run_id, role))
        transport.declare_publisher(keys.diag(run_id, role))
        transport.declare_publisher(keys.report(run_id, role))
        token = session.liveliness().declare_token(keys.alive(run_id, role))
        peers = {"field"} | {str(j) for j in (0, 1, 2) if j != agent_id}
        watcher = TokenWatcher(session, keys.all_alive(run_id))
        missing = watcher.wait(peers, start_timeout, stop)
        watcher.close()
        if missing:
            log.error("no link to %s after %.0f s", ", ".join(sorted(missing)), start_timeout)
            return 130 if stop.is_set() else 1
        ready = session.liveliness().declare_token(keys.ready(run_id, role))
        log.info("alive and linked to %s; waiting for start (run %s, mode %s)", ", ".join(sorted(peers)),
                 run_id, scenario.gradient_mode)
        deadline = time.monotonic() + start_timeout
        while not started.wait(0.05):
            if stop.is_set() or time.monotonic() > deadline:
                log.error("no start message within %.0f s" % start_timeout if not stop.is_set() else "stopped before start")
                return 130 if stop.is_set() else 1
        clock = agent.clock
        status = "ok"
        try:
            drive(agent, inbox, transport, clock, stop, query=faulty.query)
        except Interrupted:
            status = "interrupted"
        with inbox.cond:
            agent.flush_report(clock.now())  # what arrived after the last step's report
            diag = agent.diag(status, clock.now())
        inbox.flush(transport)
        transport.publish(keys.diag(run_id, role), messages.encode(diag))
        log.info("finished: %s %s", status, diag.stats)
        code = 0 if status == "ok" else 130
        return code
    finally:
        if peers_watch is not None:
            try:
                peers_watch.undeclare()
            except Exception as err:  # the session is closing anyway
                log.warning("undeclare failed: %s", err)
        if delay_line is not None:
            delay_line.close()
        for t in (ready, token):
            if t is not None:
                try:
                    t.undeclare()
                except Exception as err:  # closing the session below still matters most
                    log.warning("undeclare failed: %s", err)
        transport.undeclare_all()
        if not close_session(session, log):
            hard_exit(code)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m agents", description=__doc__.splitlines()[0])
    parser.add_argument("--id", type=int, choices=[0, 1, 2], required=True)
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")
    parser.add_argument("--start-timeout", type=float, default=60.0, help="wall seconds to wait for the start")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(args.id, args.scenario, keys.check_run_id(args.run), args, args.start_timeout))
