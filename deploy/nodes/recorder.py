"""``python -m deploy.nodes.recorder --run R --scenario S --out TRACE [zenoh flags]``: the recorder.

Subscribes to the run's whole key space and writes every sample as received into an MCAP trace
(format in :mod:`common.io.trace`). Flushes a chunk at least once a second, so a crash loses at
most the last second; finishes the file (summary, metadata, attachment) after the run's ``stop``
control message once every process's final diag is in (or nothing more comes), or on SIGTERM/SIGINT
once the processes still there have sent theirs (at most :data:`SIGNAL_GRACE_S` later).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import queue
import sys
import time
from pathlib import Path

from common import keys, messages, roster
from common.io.proc import (SessionError, TokenWatcher, add_run_arguments, add_zenoh_arguments, attach_bus_log, close_session,
                            detach_bus_log, hard_exit, open_session, start)
from common.io.trace import TraceError, TraceWriter

FLUSH_EVERY_S = 1.0
#: How often (wall s) the recorder takes what has come, and at most how much at a time: a
#: message wakes no thread of the recorder's but the one Zenoh hands it to (the one that queues
#: it), and a backlog still lets the trace be flushed and the run's end be seen between batches.
TAKE_EVERY_S, TAKE_AT_MOST = 0.02, 4096
LINK_TIMEOUT_S = 30.0
#: After the run's stop message the recorder waits for every process's final diag; it gives up
#: on one that died without it once nothing has come for this long (s) ...
QUIET_S = 10.0
#: ... and at most this long after the stop message, whatever still comes.
FINISH_CAP_S = 60.0
#: On SIGTERM/SIGINT the recorder still takes, at most this long (wall s), the final diags owed by
#: the processes that were there when the signal came: the children of a killed launcher get
#: SIGTERM together, and the agents answer theirs with their final diag. Below the launcher's
#: ``STOP_TIMEOUT_S``, after which it SIGKILLs a recorder it stopped.
SIGNAL_GRACE_S = 3.0
#: While it builds the views at the finish, the recorder says how far it is this often (s).
PROGRESS_EVERY_S = 5.0


class RunEnd:
    """When the recording may end, after the run's stop message: once every process the plan
    does not crash has sent its final diag -- its last message, so everything it sent before is
    in (one session's messages arrive in order; its liveliness token may go before them) -- or
    nothing has come for :data:`QUIET_S` (a process that died without one), at most
    :data:`FINISH_CAP_S` after the stop.

    On the lockstep clock nothing may be lost, so what an agent's diag counts -- the states and
    reports it sent -- is awaited too: the recording ends once it holds them all, or says which
    never came (docs/robustness.md). Each final diag taken is answered with a ``recorded/<role>``
    token: its sender closes its session only then (:class:`common.io.proc.RecorderWatch`).

    Parameters
    ----------
    scenario : Scenario
        The run's scenario (its clock, and the processes its fault plan crashes).
    run_id : str
        The run id the keys are spelled with.
    session : zenoh.Session
        Where the ``recorded`` tokens are declared.
    recorded : dict
        Role -> its ``recorded`` token (``None`` if it could not be declared), filled here; the
        caller undeclares them.
    log : logging.Logger
        The recorder's logger.
    present : callable, optional
        ``present(left_within)``: the roles whose liveliness token is there now or went in the
        last ``left_within`` s (:meth:`over_on_signal`; :meth:`common.io.proc.TokenWatcher.present`).
    """

    def __init__(self, scenario, run_id: str, session, recorded: dict, log, present=lambda left_within=0.0: set()):
        self.run_id, self.session, self.recorded, self.log = run_id, session, recorded, log
        self.present = present
        self._there_at_signal: set[str] | None = None
        self.lockstep = scenario.run.clock == "lockstep"
        self.diag_of = {keys.diag(run_id, r): r for r in (*roster.AGENTS, roster.FIELD, roster.LAUNCHER)}
        self.finals = {k for k, r in self.diag_of.items() if r not in scenario.faults.crashed}
        self.agent_diags = {k: r for k, r in self.diag_of.items() if roster.is_agent(r)}
        self.expected: dict[str, int] = {}  # key -> how many its sender's diag says it sent
        self.taken: collections.Counter = collections.Counter()
        self.stop_seen = self.late_since = None
        self.last_message = time.monotonic()

    def took(self, key: str, payload: bytes) -> None:
        """Note a message just written to the trace."""
        self.taken[key] += 1
        self.finals.discard(key)
        role = self.diag_of.get(key)
        if role is not None and role not in self.recorded:
            try:
                self.recorded[role] = self.session.liveliness().declare_token(keys.recorded(self.run_id, role))
            except Exception as err:  # its sender closes after its own wait instead; the trace goes on
                self.recorded[role] = None
                self.log.warning("cannot tell %s its diag is here: %s", roster.name(role), err)
        if self.lockstep and key in self.agent_diags:
            self.expected.update(_sent_by(self.agent_diags[key], self.run_id, payload))
        self.last_message = time.monotonic()

    def over(self, stopped: bool, drained) -> bool:
        """Whether to end now; ``stopped``: the stop message is in the trace; ``drained()``:
        nothing is waiting to be written. Says what is missing or came late when it ends."""
        now = time.monotonic()
        if stopped and self.stop_seen is None:
            self.stop_seen = now
        taken = self.taken
        short = {k: n - taken[k] for k, n in self.expected.items() if taken[k] < n}
        if short and not self.finals and drained() and self.late_since is None:
            self.late_since = (now, sum(short.values()))  # every diag in, yet messages they count are not
        if self.stop_seen is None or not ((not self.finals and drained() and not short)
                                          or now - self.last_message > QUIET_S or now - self.stop_seen > FINISH_CAP_S):
            return False
        if short:
            self.log.warning("ending the trace without %d messages the senders' diags count (%s): never received",
                             sum(short.values()), ", ".join(f"{k.split('/', 2)[-1]}: {n}" for k, n in sorted(short.items())))
        elif self.late_since is not None:
            self.log.warning("%d messages came %.0f ms after their senders' final diags (out of order)",
                             self.late_since[1], 1e3 * (now - self.late_since[0]))
        return True

    def over_on_signal(self, signalled: float, drained) -> bool:
        """After SIGTERM/SIGINT (at ``signalled``, monotonic s): whether to end now -- every process
        whose liveliness token was there at the first call, or went in the :data:`SIGNAL_GRACE_S`
        before it, has sent its final diag and nothing is waiting to be written; or
        :data:`SIGNAL_GRACE_S` passed. Who was there is taken once. A token seen gone does not
        mean its process's last messages are in: the token and the messages come through
        different subscribers' callbacks, and a process that sent its diag and closed just before
        the signal can be seen gone while its diag is still on its way to the inbox."""
        if self._there_at_signal is None:
            self._there_at_signal = set(self.present(SIGNAL_GRACE_S))
        owed = sorted({self.diag_of[k] for k in self.finals} & self._there_at_signal)
        if not owed and drained():
            return True
        if time.monotonic() - signalled <= SIGNAL_GRACE_S:
            return False
        if owed:
            self.log.warning("ending the trace on a signal without the final diag of %s (not in %.0f s after it)",
                             ", ".join(roster.name(r) for r in owed), SIGNAL_GRACE_S)
        return True


def record(inbox: queue.SimpleQueue, take, writer: TraceWriter, end: RunEnd, stop) -> None:
    """Write what arrives until ``end`` says the run is over (:meth:`RunEnd.over`, or once
    ``stop`` is set :meth:`RunEnd.over_on_signal`), flushing a chunk at least every
    :data:`FLUSH_EVERY_S`, and as soon as the first agent state is in: a growing trace holds the
    run's start (what a run that dies at once leaves; what a test acting mid-run waits for)
    within :data:`TAKE_EVERY_S` of it, not a second later.

    Parameters
    ----------
    inbox : queue.SimpleQueue
        ``(key, payload, t, source)`` as the subscription puts them.
    take : callable
        ``take(key, payload, t, source)``: one message into the trace.
    writer : TraceWriter
        The trace.
    end : RunEnd
        What is still owed before the trace may end.
    stop : threading.Event
        Set on SIGTERM/SIGINT.
    """
    next_flush = time.monotonic() + FLUSH_EVERY_S
    signalled = None
    states = [keys.state(end.run_id, r) for r in roster.AGENTS]  # until the first is in
    while True:
        if signalled is None and stop.is_set():
            signalled = time.monotonic()
        for _ in range(TAKE_AT_MOST):
            try:
                key, payload, t, source = inbox.get_nowait()
            except queue.Empty:
                time.sleep(TAKE_EVERY_S)
                break
            take(key, payload, t, source)
            end.took(key, payload)
        if signalled is not None:
            if end.over_on_signal(signalled, inbox.empty):
                break
        elif end.over(writer.stopped, inbox.empty):
            break
        if states and any(end.taken[k] for k in states):
            states = []
            next_flush = 0.0
        if time.monotonic() >= next_flush:
            writer.flush()
            next_flush = time.monotonic() + FLUSH_EVERY_S


def _read_bound(bound_file: Path | None, log) -> dict | None:
    if bound_file is None:
        return None
    try:
        return json.loads(bound_file.read_text())
    except (OSError, ValueError) as err:
        log.warning("--bound %s unreadable (%s); the trace will not cache the bound (review computes it)",
                    bound_file, err)
        return None


def _taker(writer: TraceWriter, lockstep: bool):
    """``take(key, payload, t, source)``: writes one sample (``t``: Unix time received, ``None``
    on the lockstep clock, where the writer logs at the stamps; ``source``: the sending session)."""
    if lockstep:
        def take(key, payload, _t, source):
            writer.add(key, payload, None, source=source)
    else:
        def take(key, payload, t, source):
            writer.add_wire(key, payload, t, source)
    return take


def _subscribe(session, run_id: str, inbox: queue.SimpleQueue, lockstep: bool):
    """The subscriber to the run's whole key space, queueing ``(key, payload, t, source)``."""
    if lockstep:  # no wall to read: the writer logs at the stamps (stamp_time)
        return session.declare_subscriber(
            keys.everything(run_id), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), None, _source(s))))
    return session.declare_subscriber(
        keys.everything(run_id), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), time.time(), _source(s))))


def _finish_trace(writer: TraceWriter, take, inbox: queue.SimpleQueue, entities, write_error: OSError | None,
                  out: Path, log) -> OSError | None:
    """Let go of Zenoh (``entities``), write what is still queued and finish the trace, whatever
    happens on the way; the write error that stopped it, if any."""
    try:
        detach_bus_log()  # from here on the recorder hears nothing: its last lines go to its log file
        for entity in entities:
            if entity is not None:
                try:
                    entity.close() if isinstance(entity, TokenWatcher) else entity.undeclare()
                except Exception as err:  # the session may be going down; the trace matters more
                    log.warning("undeclare failed: %s", err)
        log.info("finishing the trace: %d messages (%d invalid) so far, %d of them to build the views from",
                 writer.written, writer.invalid, writer.views_owed)
        if write_error is None:
            _drain(take, inbox)  # what arrived before the subscriber went away
    except OSError as err:
        write_error = err
        log.error("cannot write the trace %s: %s", out, err.strerror or err)
    finally:
        if write_error is None:
            try:
                writer.finish(progress=_views_progress(log))
            except OSError as err:
                write_error = err
                log.error("cannot finish the trace %s: %s; it keeps what was written before", out, err.strerror or err)
    return write_error


def main(scenario_path: str, run_id: str, out: Path, zenoh_args, bound_file: Path | None = None) -> int:
    """Record run ``run_id`` into ``out`` until it ends; the exit code (0, 1 when the session
    could not be opened or the trace not written, 2 for a bad scenario or a file already at ``out``).

    Parameters
    ----------
    scenario_path : str
        The scenario TOML file (kept in the trace).
    run_id : str
        The run id, one key chunk (:func:`common.keys.check_run_id`).
    out : Path
        The MCAP file to write (its folder is made).
    zenoh_args : argparse.Namespace
        The transport flags of :func:`common.io.proc.add_zenoh_arguments`.
    bound_file : Path, optional
        Theorem 1's bound as JSON, cached in the trace's metadata.
    """
    log, stop, scenario, _, code = start(roster.RECORDER, scenario_path, zenoh_args, connect=False)
    if code:
        return code
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    # the trace (and a folder made for it) readable by its owner only, however the recorder was
    # started: a trace holds every message of the run, which another user could replay
    os.umask(0o077)
    out.parent.mkdir(parents=True, exist_ok=True)
    bound = _read_bound(bound_file, log)
    lockstep = scenario.run.clock == "lockstep"
    try:
        writer = TraceWriter(out, run_id, scenario, bound=bound, stamp_time=lockstep, views_at_finish=True)
    except TraceError as err:
        log.error("%s", err)
        return 2
    take = _taker(writer, lockstep)
    # The recorder's own log records go over Zenoh like everyone else's (it hears its own
    # puts): held until its session is open, sent then.
    held: list[tuple[str, bytes]] = []
    bus_log = attach_bus_log(lambda key, payload: held.append((key, payload)), run_id, roster.RECORDER)
    log.info("trace %s started; opening the Zenoh session", out)
    try:
        session = open_session(zenoh_args, roster.RECORDER, scenario.run.clock)
    except SessionError as err:
        log.error("%s", err)
        for key, payload in held:  # never on the wire: written as they are, the trace says why
            writer.add_wire(key, payload, time.time())
        writer.finish()  # a complete trace with the reason in its log, not a torn file
        return 1
    sub = token = ready = agents = write_error = None
    recorded: dict[str, object] = {}  # role -> the token saying its final diag is here
    try:
        sub = _subscribe(session, run_id, inbox, lockstep)
        bus_log.send = session.put
        for key, payload in held:
            session.put(key, payload)
        token = session.liveliness().declare_token(keys.alive(run_id, roster.RECORDER))
        log.info("session open (Zenoh session %s), subscribed; waiting for the others' liveliness", session.zid())
        agents = TokenWatcher(session, keys.all_alive(run_id))
        missing = agents.wait(roster.talks_to(roster.RECORDER), LINK_TIMEOUT_S, stop)
        if missing:
            log.error("no link to %s after %.0f s; recording what arrives", ", ".join(sorted(missing)), LINK_TIMEOUT_S)
        else:
            ready = session.liveliness().declare_token(keys.ready(run_id, roster.RECORDER))
        log.info("alive; recording %s to %s", keys.everything(run_id), out)
        end = RunEnd(scenario, run_id, session, recorded, log, present=agents.present)
        record(inbox, take, writer, end, stop)
    except OSError as err:  # the disk is full, or gone: keep what is on it, say so, end
        write_error = err
        log.error("cannot write the trace %s: %s; it keeps what was written before (%d messages taken); "
                  "`triseek trace recover %s` makes that a complete file", out, err.strerror or err, writer.written, out)
    finally:
        write_error = _finish_trace(writer, take, inbox, (agents, ready, token, sub, *recorded.values()), write_error,
                                    out, log)
        code = 0 if write_error is None else 1
        if not close_session(session, log):
            hard_exit(code)
    return code


def _sent_by(role: str, run_id: str, payload: bytes) -> dict[str, int]:
    """From agent ``role``'s final diag: key -> how many states and reports it says it sent."""
    try:
        msg = messages.decode(payload)
    except messages.MessageError:
        return {}
    stats = msg.stats if isinstance(msg, messages.Diag) else {}
    out = {}
    for key, stat in ((keys.state(run_id, role), "states_published"), (keys.report(run_id, role), "reports")):
        n = stats.get(stat)
        if type(n) is int and n >= 0:
            out[key] = n
    return out


def _views_progress(log):
    """``progress(done, total)`` for :meth:`TraceWriter.finish`: a log line every
    :data:`PROGRESS_EVERY_S` and at the end."""
    last = time.monotonic()

    def progress(done: int, total: int) -> None:
        nonlocal last
        if done == total or time.monotonic() - last >= PROGRESS_EVERY_S:
            last = time.monotonic()
            log.info("views built for %d of %d messages", done, total)
    return progress


def _drain(take, inbox: queue.SimpleQueue) -> None:
    while True:
        try:
            take(*inbox.get_nowait())
        except queue.Empty:
            return


def _source(sample) -> str | None:
    """The Zenoh session that published ``sample``: the id in its timestamp (every triseek
    session timestamps what it sends)."""
    ts = sample.timestamp
    return str(ts.get_id()) if ts is not None else None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m deploy.nodes.recorder", description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    parser.add_argument("--bound", type=Path, metavar="FILE",
                        help="Theorem 1's bound as JSON (common.theory.bound_of), cached in the trace's metadata; "
                             "without it the trace has none and review computes it")
    add_zenoh_arguments(parser)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args.out, args, args.bound))
