"""``python -m deploy.nodes.recorder --run R --scenario S --out TRACE [zenoh flags]``: the recorder.

Subscribes to the run's whole key space and writes every sample as received into an MCAP trace
(format in :mod:`common.io.trace`). Flushes a chunk at least once a second, so a crash loses at
most the last second; finishes the file (summary, metadata, attachment) on SIGTERM/SIGINT, or
after the run's ``stop`` control message once every process's final diag is in (or nothing more comes).
"""

from __future__ import annotations

import argparse
import collections
import json
import queue
import sys
import time
from pathlib import Path

from common import keys, messages, roster
from common.io.proc import (SessionError, TokenWatcher, add_zenoh_arguments, attach_bus_log, close_session,
                            detach_bus_log, hard_exit, open_session, start)
from common.io.trace import TraceError, TraceWriter

FLUSH_EVERY_S = 1.0
LINK_TIMEOUT_S = 30.0
#: After the run's stop message the recorder waits for every process's final diag; it gives up
#: on one that died without it once nothing has come for this long (s) ...
QUIET_S = 10.0
#: ... and at most this long after the stop message, whatever still comes.
FINISH_CAP_S = 60.0


def main(scenario_path: str, run_id: str, out: Path, zenoh_args, bound_file: Path | None = None) -> int:
    log, stop, scenario, _, code = start(roster.RECORDER, scenario_path, zenoh_args, connect=False)
    if code:
        return code
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    out.parent.mkdir(parents=True, exist_ok=True)
    bound = None
    if bound_file is not None:
        try:
            bound = json.loads(bound_file.read_text())
        except (OSError, ValueError) as err:
            log.warning("--bound %s unreadable (%s); the trace will not cache the bound (review computes it)",
                        bound_file, err)
    lockstep = scenario.run.clock == "lockstep"
    try:
        writer = TraceWriter(out, run_id, scenario, bound=bound, stamp_time=lockstep, views_at_finish=True)
        # (key, payload, Unix time received or None on the lockstep clock, the sending session)
        if lockstep:
            def take(key, payload, _t, source):
                writer.add(key, payload, None, source=source)
        else:
            def take(key, payload, t, source):
                writer.add_wire(key, payload, t, source)
    except TraceError as err:
        log.error("%s", err)
        return 2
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
        if lockstep:  # no wall to read: the writer logs at the stamps (stamp_time)
            sub = session.declare_subscriber(
                keys.everything(run_id), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), None, _source(s))))
        else:
            sub = session.declare_subscriber(
                keys.everything(run_id), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), time.time(), _source(s))))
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
        next_flush = time.monotonic() + FLUSH_EVERY_S
        # After the run's stop message: until every process the plan does not crash has sent its
        # final diag -- its last message, so everything it sent before is in (one session's
        # messages arrive in order; its liveliness token may go before them) -- or nothing has
        # come for QUIET_S (a process that died without one), at most FINISH_CAP_S.
        # On the lockstep clock nothing may be lost, so what an agent's diag counts -- the states
        # and reports it sent -- is awaited too: the recorder ends once it holds them all, or says
        # which never came (docs/robustness.md: Zenoh's shared memory, now off, lost reports here).
        # A sender closes its session once told that its diag is here (common.io.proc.RecorderWatch).
        diag_of = {keys.diag(run_id, r): r for r in (*roster.AGENTS, roster.FIELD, roster.LAUNCHER)}
        finals = {k for k, r in diag_of.items() if r not in scenario.faults.crashed}
        agent_diags = {k: r for k, r in diag_of.items() if roster.is_agent(r)}
        expected: dict[str, int] = {}  # key -> how many its sender's diag says it sent
        taken: collections.Counter = collections.Counter()
        stop_seen = late_since = None
        last_message = time.monotonic()
        while not stop.is_set():
            try:
                key, payload, t, source = inbox.get(timeout=0.1)
                take(key, payload, t, source)
                taken[key] += 1
                finals.discard(key)
                if key in diag_of and diag_of[key] not in recorded:
                    try:
                        recorded[diag_of[key]] = session.liveliness().declare_token(keys.recorded(run_id, diag_of[key]))
                    except Exception as err:  # its sender closes after its own wait instead; the trace goes on
                        recorded[diag_of[key]] = None
                        log.warning("cannot tell %s its diag is here: %s", roster.name(diag_of[key]), err)
                if lockstep and key in agent_diags:
                    expected.update(_sent_by(agent_diags[key], run_id, payload))
                last_message = time.monotonic()
            except queue.Empty:
                pass
            now = time.monotonic()
            if writer.stopped and stop_seen is None:
                stop_seen = now
            short = {k: n - taken[k] for k, n in expected.items() if taken[k] < n}
            if short and not finals and inbox.empty() and late_since is None:
                late_since = (now, sum(short.values()))  # every diag in, yet messages they count are not
            if stop_seen is not None and ((not finals and inbox.empty() and not short) or now - last_message > QUIET_S
                                          or now - stop_seen > FINISH_CAP_S):
                if short:
                    log.warning("ending the trace without %d messages the senders' diags count (%s): never received",
                                sum(short.values()), ", ".join(f"{k.split('/', 2)[-1]}: {n}" for k, n in sorted(short.items())))
                elif late_since is not None:
                    log.warning("%d messages came %.0f ms after their senders' final diags (out of order)",
                                late_since[1], 1e3 * (now - late_since[0]))
                break
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + FLUSH_EVERY_S
    except OSError as err:  # the disk is full, or gone: keep what is on it, say so, end
        write_error = err
        log.error("cannot write the trace %s: %s; it keeps what was written before (%d messages taken); "
                  "`triseek trace recover %s` makes that a complete file", out, err.strerror or err, writer.written, out)
    finally:
        # finish the trace whatever happens while letting go of Zenoh
        try:
            detach_bus_log()  # from here on the recorder hears nothing: its last lines go to its log file
            for entity in (agents, ready, token, sub, *recorded.values()):
                if entity is not None:
                    try:
                        entity.close() if isinstance(entity, TokenWatcher) else entity.undeclare()
                    except Exception as err:  # the session may be going down; the trace matters more
                        log.warning("undeclare failed: %s", err)
            log.info("finishing the trace: %d messages (%d invalid), %d view messages", writer.written,
                     writer.invalid, writer.view_messages)
            if write_error is None:
                _drain(take, inbox)  # what arrived before the subscriber went away
        except OSError as err:
            write_error = err
            log.error("cannot write the trace %s: %s", out, err.strerror or err)
        finally:
            if write_error is None:
                try:
                    writer.finish()
                except OSError as err:
                    write_error = err
                    log.error("cannot finish the trace %s: %s; it keeps what was written before", out, err.strerror or err)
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


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m deploy.nodes.recorder", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")
    parser.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    parser.add_argument("--bound", type=Path, metavar="FILE",
                        help="Theorem 1's bound as JSON (common.theory.bound_of), cached in the trace's metadata; "
                             "without it the trace has none and review computes it")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(args.scenario, keys.check_run_id(args.run), args.out, args, args.bound))

