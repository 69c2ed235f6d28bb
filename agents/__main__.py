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

import zenoh

from agents.drive.lockstep import LockstepAgent, LockstepError
from agents.drive.wall import Inbox, Interrupted, drive
from agents.step import Agent
from common import keys, messages, roster
from common.io.clock import WallClock
from common.io.netem import FaultyTransport, LinkLayer
from common.io.proc import (RECORDED_WAIT_S, RecorderWatch, TokenWatcher, add_run_arguments, add_zenoh_arguments, close_session,
                            current_scheduling, hard_exit, start)
from common.io.transport import LOCKSTEP_PATIENCE_S, ZenohTransport


class AgentNode:
    """One agent's Zenoh side: its transports, its driver (wall or lockstep), the start-up
    handshake with the launcher, the run, and the final diag.

    Parameters
    ----------
    role : str
        The agent's role (:mod:`common.roster`).
    scenario : Scenario
        The run's scenario.
    run_id : str
        The run id the keys are spelled with.
    session : zenoh.Session
        The open session (closed by the caller).
    log : logging.Logger
        The process's logger.
    stop : threading.Event
        Set by a signal or the run's ``stop`` control message.
    """

    def __init__(self, role: str, scenario, run_id: str, session, log: logging.Logger, stop: threading.Event):
        self.role, self.scenario, self.run_id, self.session, self.log, self.stop = role, scenario, run_id, session, log, stop
        # over UDP the states are best effort (QUIC's datagrams when secured); all else reliable
        self.zenoh = ZenohTransport(session, scenario.congestion,
                                    best_effort=keys.is_state if scenario.transport == "udp" else None)
        self.layer = LinkLayer(scenario.faults, scenario.run.seed, applies=scenario.link_faults_by("zenoh"),
                               radio=scenario.radio)
        self.transport = FaultyTransport(self.zenoh, role, self.layer, stop=stop)
        self.lockstep = scenario.run.clock == "lockstep"
        self.started = threading.Event()
        self.agent = self.stepper = self.inbox = self.lock = self.recorder = None
        self._token = self._ready = self._peers_watch = None

    def declare(self) -> None:
        """The agent, its driver and every subscriber and publisher, then the ``alive`` token."""
        run_id, role = self.run_id, self.role
        self.agent = Agent(role, self.scenario, run_id, publish=None)
        self.transport.position = self.agent.position_at  # the receiving end of its radio links
        if self.lockstep:  # time, deliveries and process faults come with the coordinator's ticks
            self.stepper = LockstepAgent(self.agent, self.zenoh, self.layer, run_id, self.stop)
            self.stepper.listen()
            self.lock = threading.RLock()
        else:
            self.inbox = Inbox(self.agent)  # also takes over agent.publish: sends happen outside its lock
            for expr in self.agent.subscriptions():
                self.transport.subscribe(expr, self.inbox.deliver)
            self.lock = self.inbox.cond
        self._peers_watch = self.session.liveliness().declare_subscriber(keys.all_alive(run_id), self._on_liveliness)
        self.zenoh.subscribe(keys.control(run_id), self._on_control)
        self.transport.declare_publisher(keys.state(run_id, role))
        self.transport.declare_publisher(keys.diag(run_id, role))
        self.transport.declare_publisher(keys.report(run_id, role))
        self._token = self.session.liveliness().declare_token(keys.alive(run_id, role))

    def _on_liveliness(self, sample) -> None:
        """A peer's token went (crashed, cut off, finished) or came back."""
        peer, role, log = keys.role_of(str(sample.key_expr)), self.role, self.log
        if self.lockstep:
            if sample.kind == zenoh.SampleKind.DELETE and roster.is_agent(peer) and peer != role:
                log.info("%s's token went (on the lockstep clock, crashes come with the ticks)", roster.name(peer))
            return
        if roster.is_agent(peer) and peer != role:
            with self.inbox.cond:
                if sample.kind == zenoh.SampleKind.DELETE:
                    if self.agent.peer_gone(peer):
                        log.warning("%s gone (liveliness)", roster.name(peer))
                    else:
                        log.info("%s finished (liveliness)", roster.name(peer))
                else:
                    self.agent.peer_back(peer)
                self.inbox.cond.notify_all()

    def _on_control(self, _key, payload) -> None:
        try:
            msg = messages.decode(payload)
        except messages.MessageError as err:
            self.log.warning("dropped control message: %s", err)
            return
        if isinstance(msg, messages.Control) and msg.command == "start" and not self.started.is_set():
            if not self.lockstep:
                with self.lock:
                    self.agent.clock = self.transport.clock = WallClock(
                        msg.start_wall, self.scenario.run.time_scale, f"{roster.process_name(self.role)}-clock")
            self.started.set()
        elif isinstance(msg, messages.Control) and msg.command == "stop":
            self.stop.set()

    def wait_for_start(self, timeout: float) -> int | None:
        """Wait for the links to the peers (then say ``ready``) and for the launcher's start
        message, ``timeout`` wall seconds each; ``None`` once started, else the exit code."""
        log, stop = self.log, self.stop
        peers = roster.talks_to(self.role)
        watcher = TokenWatcher(self.session, keys.all_alive(self.run_id))
        missing = watcher.wait(peers, timeout, stop)
        watcher.close()
        if missing:
            log.error("no link to %s after %.0f s", ", ".join(sorted(missing)), timeout)
            return 130 if stop.is_set() else 1
        self._ready = self.session.liveliness().declare_token(keys.ready(self.run_id, self.role))
        # before the diag: the recorder may take it and end at once
        self.recorder = RecorderWatch(self.session, self.run_id, self.role)
        log.info("alive and linked to %s; waiting for start (run %s, mode %s, clock %s)", ", ".join(sorted(peers)),
                 self.run_id, self.scenario.gradient_mode, self.scenario.run.clock)
        deadline = time.monotonic() + timeout
        while not self.started.wait(0.05):
            if stop.is_set() or time.monotonic() > deadline:
                log.error("no start message within %.0f s" % timeout if not stop.is_set() else "stopped before start")
                return 130 if stop.is_set() else 1
        return None

    def run(self) -> int:
        """Step to the end, publish the final diag and wait for the recorder to hold it; the
        exit code (0 done, 130 interrupted, 1 failed)."""
        log, agent, transport = self.log, self.agent, self.transport
        clock = agent.clock
        log.info("started (%s clock)", "lockstep" if self.lockstep else "wall")
        agent.stats.realtime = current_scheduling()  # asked for by start(), before the session
        status = "ok"
        cpu0 = time.process_time()
        try:
            if self.lockstep:
                self.stepper.run()
            else:
                drive(agent, self.inbox, transport, clock, self.stop)
        except Interrupted:
            status = "interrupted"
        except LockstepError as err:
            log.error("lockstep clock: %s", err)
            agent.errors.insert(0, f"lockstep clock: {err}")  # first in the final diag (and its log line)
            status = "failed"
        agent.stats.cpu_s = time.process_time() - cpu0
        with self.lock:
            agent.flush_report(clock.now())  # what arrived after the last step's report
            agent.stats.unfaulted = transport.unfaulted  # before the start message: no link faults applied
            diag = agent.diag(status, clock.now())
        if not self.lockstep:
            self.inbox.flush(transport)
        transport.publish(keys.diag(self.run_id, self.role), messages.encode(diag))
        log.info("finished: %s %s", status, diag.stats)
        held = self.recorder.wait(LOCKSTEP_PATIENCE_S if self.lockstep else RECORDED_WAIT_S, self.stop)
        if held != "recorded":  # ("stopped": no word within SIGNALLED_WAIT_S of a signal; the run is being ended)
            log.log(logging.INFO if held == "stopped" else logging.WARNING,
                    "closing without the recorder's word that it holds this agent's messages: %s", held)
        return {"ok": 0, "interrupted": 130}.get(status, 1)

    def close(self) -> None:
        """Undeclare everything and close the clock (the session is the caller's to close)."""
        if self._peers_watch is not None:
            try:
                self._peers_watch.undeclare()
            except Exception as err:  # the session is closing anyway
                self.log.warning("undeclare failed: %s", err)
        for t in (self._ready, self._token):
            if t is not None:
                try:
                    t.undeclare()
                except Exception as err:  # closing the session below still matters most
                    self.log.warning("undeclare failed: %s", err)
        self.zenoh.undeclare_all()
        if self.transport.clock is not None:
            self.transport.clock.close()  # after the subscribers: nothing is scheduled on a closed clock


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
    # real-time scheduling for every thread (asked before the session, so Zenoh's and
    # zenoh-python's threads, through which each state and reply comes, inherit it)
    log, stop, scenario, session, code = start(role, scenario_path, zenoh_args, realtime=True)
    if code:
        return code
    node = AgentNode(role, scenario, run_id, session, log, stop)
    code = 1
    try:
        node.declare()
        failed = node.wait_for_start(start_timeout)
        if failed is not None:
            return failed
        code = node.run()
        return code
    finally:
        node.close()
        if not close_session(session, log, scenario.run.clock):
            hard_exit(code)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m agents", description=__doc__.splitlines()[0])
    parser.add_argument("--id", choices=roster.AGENTS, required=True, help="the agent's role (0: the leader)")
    add_run_arguments(parser)
    parser.add_argument("--start-timeout", type=float, default=60.0, help="wall seconds to wait for the start")
    add_zenoh_arguments(parser)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    sys.exit(main(args.id, args.scenario, keys.check_run_id(args.run), args, args.start_timeout))
