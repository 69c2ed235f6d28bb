"""``python -m agents --id {0,1,2} --scenario S --run R [zenoh flags]``: one robot process.

Declares its subscribers, then its liveliness token ``alive/<id>``; waits for the launcher's
start message; steps on the common grid ``t_k = k dt`` from the broadcast start time; publishes
a diag report; exits 0 (130 if stopped by a signal, 2 for a bad scenario, 1 on other errors).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

from common import keys, messages, roster
from common.io.proc import (RECORDED_WAIT_S, RecorderWatch, TokenWatcher, add_zenoh_arguments, close_session,
                            current_scheduling, hard_exit, start)
from common.io.transport import LOCKSTEP_PATIENCE_S


def main(role: str, scenario_path: str, run_id: str, zenoh_args, start_timeout: float) -> int:
    """Run agent ``role`` of run ``run_id`` to its end; the process's exit code (module docstring).

    Parameters
    ----------
    role : str
        The agent's role, ``"0"`` (the leader), ``"1"`` or ``"2"`` (:mod:`common.roster`).
    scenario_path : str
        The scenario TOML file (the launcher's resolved copy in a launched run).
    run_id : str
        The run id, one key chunk (:func:`common.keys.check_run_id`).
    zenoh_args : argparse.Namespace
        The transport flags of :func:`common.io.proc.add_zenoh_arguments`.
    start_timeout : float
        Wall seconds to wait for the links to the peers and the field service, and again for
        the launcher's start message.
    """
    import zenoh

    from agents.drive.lockstep import LockstepAgent, LockstepError
    from agents.drive.wall import Inbox, Interrupted, drive
    from agents.step import Agent
    from common.io.clock import WallClock
    from common.io.netem import FaultyTransport, LinkLayer
    from common.io.transport import ZenohTransport

    # real-time scheduling for every thread (asked before the session, so Zenoh's and
    # zenoh-python's threads, through which each state and reply comes, inherit it)
    log, stop, scenario, session, code = start(role, scenario_path, zenoh_args, realtime=True)
    if code:
        return code
    zenoh_transport = ZenohTransport(session, scenario.congestion)
    layer = LinkLayer(scenario.faults, scenario.run.seed, applies=scenario.emulation)
    transport = FaultyTransport(zenoh_transport, role, layer, stop=stop)
    lockstep = scenario.run.clock == "lockstep"
    token = ready = peers_watch = None
    started = threading.Event()
    code = 1
    try:
        agent = Agent(role, scenario, run_id, publish=None)
        if lockstep:  # time, deliveries and process faults come with the coordinator's ticks
            stepper = LockstepAgent(agent, zenoh_transport, layer, run_id, stop)
            stepper.listen()
            lock = threading.RLock()
        else:
            inbox = Inbox(agent)  # also takes over agent.publish: sends happen outside its lock
            for expr in agent.subscriptions():
                transport.subscribe(expr, inbox.deliver)
            lock = inbox.cond

        def on_liveliness(sample) -> None:  # a peer's token went (crashed, cut off, finished) or came back
            peer = keys.role_of(str(sample.key_expr))
            if lockstep:
                if sample.kind == zenoh.SampleKind.DELETE and roster.is_agent(peer) and peer != role:
                    log.info("%s's token went (on the lockstep clock, crashes come with the ticks)", roster.name(peer))
                return
            if roster.is_agent(peer) and peer != role:
                with inbox.cond:
                    if sample.kind == zenoh.SampleKind.DELETE:
                        if agent.peer_gone(peer):
                            log.warning("%s gone (liveliness)", roster.name(peer))
                        else:
                            log.info("%s finished (liveliness)", roster.name(peer))
                    else:
                        agent.peer_back(peer)
                    inbox.cond.notify_all()

        peers_watch = session.liveliness().declare_subscriber(keys.all_alive(run_id), on_liveliness)

        def on_control(_key, payload):
            try:
                msg = messages.decode(payload)
            except messages.MessageError as err:
                log.warning("dropped control message: %s", err)
                return
            if isinstance(msg, messages.Control) and msg.command == "start" and not started.is_set():
                if not lockstep:
                    with lock:
                        agent.clock = transport.clock = WallClock(msg.start_wall, scenario.run.time_scale,
                                                                  f"{roster.process_name(role)}-clock")
                started.set()
            elif isinstance(msg, messages.Control) and msg.command == "stop":
                stop.set()

        zenoh_transport.subscribe(keys.control(run_id), on_control)
        transport.declare_publisher(keys.state(run_id, role))
        transport.declare_publisher(keys.diag(run_id, role))
        transport.declare_publisher(keys.report(run_id, role))
        token = session.liveliness().declare_token(keys.alive(run_id, role))
        peers = roster.talks_to(role)
        watcher = TokenWatcher(session, keys.all_alive(run_id))
        missing = watcher.wait(peers, start_timeout, stop)
        watcher.close()
        if missing:
            log.error("no link to %s after %.0f s", ", ".join(sorted(missing)), start_timeout)
            return 130 if stop.is_set() else 1
        ready = session.liveliness().declare_token(keys.ready(run_id, role))
        recorder = RecorderWatch(session, run_id, role)  # before the diag: the recorder may take it and end at once
        log.info("alive and linked to %s; waiting for start (run %s, mode %s, clock %s)", ", ".join(sorted(peers)),
                 run_id, scenario.gradient_mode, scenario.run.clock)
        deadline = time.monotonic() + start_timeout
        while not started.wait(0.05):
            if stop.is_set() or time.monotonic() > deadline:
                log.error("no start message within %.0f s" % start_timeout if not stop.is_set() else "stopped before start")
                return 130 if stop.is_set() else 1
        clock = agent.clock
        log.info("started (%s clock)", "lockstep" if lockstep else "wall")
        agent.stats.realtime = current_scheduling()  # asked for by start(), before the session
        status = "ok"
        cpu0 = time.process_time()
        try:
            if lockstep:
                stepper.run()
            else:
                drive(agent, inbox, transport, clock, stop)
        except Interrupted:
            status = "interrupted"
        except LockstepError as err:
            log.error("lockstep clock: %s", err)
            status = "failed"
        agent.stats.cpu_s = time.process_time() - cpu0
        with lock:
            agent.flush_report(clock.now())  # what arrived after the last step's report
            agent.stats.unfaulted = transport.unfaulted  # before the start message: no link faults applied
            diag = agent.diag(status, clock.now())
        if not lockstep:
            inbox.flush(transport)
        transport.publish(keys.diag(run_id, role), messages.encode(diag))
        log.info("finished: %s %s", status, diag.stats)
        held = recorder.wait(LOCKSTEP_PATIENCE_S if lockstep else RECORDED_WAIT_S, stop)
        if held != "recorded":  # (on Ctrl-C, "stopped": the run is being ended anyway)
            log.log(logging.INFO if held == "stopped" else logging.WARNING,
                    "closing without the recorder's word that it holds this agent's messages: %s", held)
        code = {"ok": 0, "interrupted": 130}.get(status, 1)
        return code
    finally:
        if peers_watch is not None:
            try:
                peers_watch.undeclare()
            except Exception as err:  # the session is closing anyway
                log.warning("undeclare failed: %s", err)
        for t in (ready, token):
            if t is not None:
                try:
                    t.undeclare()
                except Exception as err:  # closing the session below still matters most
                    log.warning("undeclare failed: %s", err)
        zenoh_transport.undeclare_all()
        if transport.clock is not None:
            transport.clock.close()  # after the subscribers: nothing is scheduled on a closed clock
        if not close_session(session, log, scenario.run.clock):
            hard_exit(code)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m agents", description=__doc__.splitlines()[0])
    parser.add_argument("--id", choices=roster.AGENTS, required=True, help="the agent's role (0: the leader)")
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")
    parser.add_argument("--start-timeout", type=float, default=60.0, help="wall seconds to wait for the start")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(args.id, args.scenario, keys.check_run_id(args.run), args, args.start_timeout))
