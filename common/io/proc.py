"""What every triseek process shares: Zenoh flags, opening and closing a session, stop signals.

Zenoh 1.10 pitfalls this module designs around: a session must not be used across ``fork``
(processes are started with ``subprocess``, which execs a fresh interpreter); a process that
exits with declared entities but without closing its session can hang, so sessions are closed in
``finally``; ``close()`` can block for seconds on a dead TCP link, so it runs under a watchdog
and the process exits regardless.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from common import keys, roster
from common.io.transport import LOCKSTEP_PATIENCE_S, zenoh_config

#: Wall seconds a session's close() may take before the process exits without it.
CLOSE_TIMEOUT_S = 3.0
#: How long a process waits, after its final diag, for the recorder to say it holds it
#: (:class:`RecorderWatch`): an agent on the wall clock and the field service on either (short
#: enough to fit, with its report thread and its close, in the launcher's FINISH_TIMEOUT_S); an
#: agent on the lockstep clock waits LOCKSTEP_PATIENCE_S, as its links do.
RECORDED_WAIT_S = 10.0
#: How long :class:`RecorderWatch` asks whether the recorder's liveliness token is there.
RECORDER_SEEN_S = 2.0
#: How long a process stopped by a signal still waits for the recorder's word on its final diag:
#: a session closed right after its last puts can drop them, so a process that closed at once
#: lost its last report and its diag (docs/testing.md, *Failures seen*). Below the recorder's own
#: grace on a signal (``deploy.nodes.recorder.SIGNAL_GRACE_S``) and, with the close, below the
#: launcher's ``STOP_TIMEOUT_S``.
SIGNALLED_WAIT_S = 1.0


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every process of a run takes: its scenario file and its run id."""
    parser.add_argument("--scenario", required=True, help="scenario TOML file")
    parser.add_argument("--run", required=True, help="run id (one key chunk)")


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The transport flags of every process (as in zenoh-python's examples)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="the Zenoh session mode")
    g.add_argument("--connect", metavar="ENDPOINT", action="append", default=[], help="endpoint to connect to (repeatable)")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", default=[], help="endpoint to listen on (repeatable)")
    g.add_argument("--keystore", metavar="DIR", help="the run's keystore (triseek keystore): mutual TLS as this "
                   "process's role and the run's access control")
    g.add_argument("--auth", choices=["tls", "password"], default="tls",
                   help="with --keystore: a certificate (the default) or the role's password (router layout)")


class SessionError(RuntimeError):
    """A Zenoh session could not be opened (bad config file, unreachable router, port in use)."""


def open_session(args, role: str | None = None, clock: str = "wall"):
    """Open a Zenoh session from the parsed flags as ``role`` (its certificate, with
    ``--keystore``); multicast scouting is always off; on the ``lockstep`` clock, links that
    outlast a stopped process (:data:`~common.io.transport.LOCKSTEP_PATIENCE_S`).

    Raises :class:`SessionError` with the endpoints involved instead of Zenoh's own error."""
    import zenoh

    from common.io.security import SecurityError

    try:
        return zenoh.open(zenoh_config(args.zenoh_config, args.mode, args.connect, args.listen,
                                       getattr(args, "keystore", None), role, getattr(args, "auth", "tls"),
                                       LOCKSTEP_PATIENCE_S if clock == "lockstep" else None))
    except SecurityError as err:
        raise SessionError(str(err)) from None
    except zenoh.ZError as err:
        where = ", ".join(f"{k} {' '.join(v)}" for k, v in (("connect", args.connect), ("listen", args.listen)) if v)
        raise SessionError(f"cannot open a Zenoh session ({where or 'defaults'}"
                           f"{', config ' + str(args.zenoh_config) if args.zenoh_config else ''}): {err}") from None


#: The environment that keeps OpenBLAS (numpy's and scipy's) to the calling thread. By default
#: it starts a thread per core, which spin after each call before they sleep: triseek's matrices
#: are a few rows, and the spinning took CPU from the run's own processes (docs/benchmarks.md,
#: *One BLAS thread*).
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1"}


def use_one_blas_thread() -> None:
    """Set :data:`ONE_BLAS_THREAD` in this process's environment unless it sets the variable
    already. OpenBLAS reads it when numpy is first imported, so call this before; the processes
    this one starts inherit it."""
    for name, value in ONE_BLAS_THREAD.items():
        os.environ.setdefault(name, value)


#: Set by the launcher in its children's environment: its PID (see :func:`die_with_parent`).
PARENT_ENV = "TRISEEK_LAUNCHER_PID"
_PR_SET_PDEATHSIG = 1


def launcher_env() -> dict:
    """The environment a launcher gives a child: its own, plus :data:`PARENT_ENV`."""
    return {**os.environ, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """Called first thing in a child of a launcher: SIGTERM when the launcher dies, however it
    dies (Linux ``PR_SET_PDEATHSIG``) -- a SIGKILLed launcher leaves no orphans, and the
    recorder still finishes its trace on that SIGTERM. Asked here, in the child, rather than
    between fork and exec: the launcher spawns with Zenoh's threads running, and a child of a
    threaded parent must run no Python before exec. If the launcher is already gone (it died
    before the request took effect), the child stops now. No-op for a process started by hand."""
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit():
        die_with(int(parent))


def die_with(parent: int) -> None:
    """SIGTERM to this process when its parent, ``parent`` (a PID), dies (Linux
    ``PR_SET_PDEATHSIG``); at once if it is already gone. Also the initializer of a sweep's
    worker processes: a killed ``triseek sweep`` leaves no worker running its points."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the parent's own cleanup is all there is
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def start(role: str, scenario_path: str, zenoh_args, connect: bool = True, realtime: bool = False):
    """What every triseek process does first: logging, stop signals, its scenario, its session.

    Parameters
    ----------
    role : str
        The process's role (:mod:`common.roster`): its logger, certificate and log key.
    scenario_path : str
        The scenario TOML file.
    zenoh_args : argparse.Namespace
        The transport flags of :func:`add_zenoh_arguments` (and ``run``, for the bus log).
    connect : bool
        Open the session here; ``False`` leaves the opening to the caller.
    realtime : bool
        On the wall clock, ask for real-time scheduling first (:func:`ask_realtime`; the
        agents and the field service do, the recorder does not: it must not compete with
        them). On the lockstep clock every process asks.

    Returns
    -------
    (log, stop, scenario, session, code)
        ``code`` is 0 on success, else the exit code to return (2: bad scenario, 1: no
        session), with the reason already logged; ``session`` is ``None`` when not connected.
    """
    from common.scenario import ScenarioError, load_scenario

    die_with_parent()
    log = setup_logging(roster.process_name(role))
    stop = stop_event()
    try:
        scenario = load_scenario(scenario_path)
    except ScenarioError as err:
        log.error("%s", err)
        return log, stop, None, None, 2
    if (realtime and scenario.run.clock == "wall") or scenario.run.clock == "lockstep":
        # before the session: Zenoh's threads, which run the callbacks, inherit it. On the
        # lockstep clock every process asks: nothing there waits for the wall, so priority
        # changes no result, only how soon the run's processes get a core on a busy host (a
        # recorder left behind real-time agents can lose messages: docs/robustness.md)
        log.info("real-time scheduling: %s", ask_realtime(realtime_priority(scenario.run.clock)))
    if not connect:
        return log, stop, scenario, None, 0
    try:
        session = open_session(zenoh_args, role, scenario.run.clock)
    except SessionError as err:
        log.error("%s", err)
        return log, stop, scenario, None, 1
    run_id = getattr(zenoh_args, "run", None)
    if run_id:
        attach_bus_log(lambda key, payload: session.put(key, payload), run_id, role)
    # the id the recorder keeps as each message's source, and Zenoh's threads (common.io.transport)
    log.info("Zenoh session %s (ZENOH_RUNTIME=%s)", session.zid(), os.environ.get("ZENOH_RUNTIME", "-"))
    return log, stop, scenario, session, 0


class BusLogHandler(logging.Handler):
    """Sends every log record of this process also as a ``triseek.log/1`` message on
    ``log/<role>`` (the recorder turns them into ``foxglove.Log``). Never raises: a log record
    that cannot be sent (session closing) is dropped; the stderr log keeps it."""

    def __init__(self, send, key: str, role: str):
        super().__init__(level=logging.INFO)
        self.send, self.key, self.role = send, key, role
        self.seq = 0
        self.dropped = 0  # records that could not be sent (the stderr log has them)
        self._local = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        from common import messages

        if getattr(self._local, "busy", False):  # a log record raised while sending one
            return
        self._local.busy = True
        try:
            self.seq += 1
            text = record.getMessage()
            self.send(self.key, messages.encode(messages.Log(self.role, self.seq, 0.0, record.levelname, text)))
        except Exception:  # the bus copy of a log line is best effort: counted, never raised
            self.dropped += 1
        finally:
            self._local.busy = False


def attach_bus_log(send, run_id: str, role: str) -> BusLogHandler:
    """Copy this process's log records to the run's bus, as ``role`` (:mod:`common.roster`)."""
    from common import keys

    handler = BusLogHandler(send, keys.log(run_id, role), role)
    logging.getLogger("triseek").addHandler(handler)
    return handler


def detach_bus_log() -> None:
    logger = logging.getLogger("triseek")
    for h in list(logger.handlers):
        if isinstance(h, BusLogHandler):
            logger.removeHandler(h)


def close_session(session, log: logging.Logger | None = None, clock: str = "wall") -> bool:
    """Close ``session`` within :data:`CLOSE_TIMEOUT_S` -- on the ``lockstep`` clock within
    :data:`~common.io.transport.LOCKSTEP_PATIENCE_S`: what is still queued for a stopped peer (a
    recorder that fell behind) is sent when it continues -- ; ``False`` if it had to be abandoned."""
    detach_bus_log()
    done = threading.Event()

    def close():
        try:
            session.close()
        except Exception as err:  # closing is best effort; the process is ending anyway
            if log:
                log.warning("zenoh close failed: %s", err)
        finally:
            done.set()

    threading.Thread(target=close, daemon=True, name="zenoh-close").start()
    timeout = LOCKSTEP_PATIENCE_S if clock == "lockstep" else CLOSE_TIMEOUT_S
    if not done.wait(timeout):
        if log:
            log.warning("zenoh close did not finish in %.1f s; exiting without it", timeout)
        return False
    return True


class RecorderWatch:
    """Whether the recorder holds ``role``'s final diag (its ``recorded/<role>`` token), and
    whether the recorder is there at all (its ``alive`` token). Made before the diag is sent --
    the recorder may take it and finish at once -- and waited on after.

    Zenoh's close gives up after 10 s, dropping what is still queued: a process that closed
    while the recorder was behind (stopped, starved) would lose its last states and its diag
    (docs/step-semantics.md, *After the last step*)."""

    def __init__(self, session, run_id: str, role: str):
        import zenoh

        self._put = zenoh.SampleKind.PUT
        self._cond = threading.Condition()
        self._recorded = False
        self._alive: bool | None = None  # None: not heard yet
        lv = session.liveliness()
        self._subs = []
        try:
            self._subs.append(lv.declare_subscriber(keys.recorded(run_id, role), self._on_recorded, history=True))
            self._subs.append(lv.declare_subscriber(keys.alive(run_id, roster.RECORDER), self._on_alive, history=True))
            # the history of a token already gone is nothing: ask whether the recorder is there now
            there = any(r.ok is not None for r in lv.get(keys.alive(run_id, roster.RECORDER), timeout=RECORDER_SEEN_S))
        except Exception as err:  # cannot watch: the caller closes without the recorder's word
            self.error = f"cannot watch the recorder's tokens: {err}"
        else:
            self.error = None
            with self._cond:
                if self._alive is None:  # (the history's sample may come after the answer)
                    self._alive = there
                self._cond.notify_all()

    def _on_recorded(self, sample) -> None:
        with self._cond:
            self._recorded = self._recorded or sample.kind == self._put
            self._cond.notify_all()

    def _on_alive(self, sample) -> None:
        with self._cond:
            self._alive = sample.kind == self._put
            self._cond.notify_all()

    def wait(self, timeout_s: float, stop: threading.Event | None = None) -> str:
        """Until the recorder holds the diag (``"recorded"``), is gone -- finished, crashed, or
        not there when the watch began (``"recorder gone"``) --, ``timeout_s`` passed
        (``"timeout"``), or :data:`SIGNALLED_WAIT_S` passed since ``stop`` was seen set
        (``"stopped"``); then undeclares."""
        deadline = time.monotonic() + timeout_s
        stopped_at = None
        try:
            if self.error:
                return self.error
            with self._cond:
                while True:
                    if self._recorded:
                        return "recorded"
                    if self._alive is False:
                        return "recorder gone"
                    now = time.monotonic()
                    if stopped_at is None and stop is not None and stop.is_set():
                        stopped_at = now
                    if stopped_at is not None and now > stopped_at + SIGNALLED_WAIT_S:
                        return "stopped"
                    if now > deadline:
                        return "timeout"
                    self._cond.wait(0.05)
        finally:
            for sub in self._subs:
                try:
                    sub.undeclare()
                except Exception:  # the session is about to close anyway
                    pass


class CpuSpan:
    """This process's CPU time from the first of a series of calls to the last (``mark()`` after
    each): the CPU per call in the steady state, without start-up or the run's end -- the field
    service's per query, and the benchmark's bare queryables'. Not locked: mark from one thread
    at a time (the caller's lock, or zenoh-python's one callback thread)."""

    def __init__(self) -> None:
        self.n = 0
        self.first = self.last = 0.0

    def mark(self) -> None:
        self.last = time.process_time()
        self.n += 1
        if self.n == 1:
            self.first = self.last

    @property
    def cpu_s(self) -> float:
        """CPU seconds from the first call's end to the last's: ``n - 1`` calls' worth."""
        return self.last - self.first

    def ms_per_call(self) -> float | None:
        return 1e3 * self.cpu_s / (self.n - 1) if self.n > 1 else None


def hard_exit(code: int) -> None:
    """Exit now, without interpreter teardown (used when a Zenoh session could not be closed)."""
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


#: SCHED_FIFO priorities: a wall-clock run's processes, whose deadlines are the wall's, above a
#: lockstep run's, which ask only not to fall behind one another. A real-time process is not
#: preempted by another of its priority, and a lockstep one busy for a long stretch (a recorder
#: finishing its trace) would otherwise hold a core from a wall-clock run beside it.
LOCKSTEP_PRIORITY, WALL_PRIORITY = 1, 2


def realtime_priority(clock: str) -> int:
    """The SCHED_FIFO priority a run's process asks for on ``clock`` ("wall" or "lockstep")."""
    return WALL_PRIORITY if clock == "wall" else LOCKSTEP_PRIORITY


def ask_realtime(priority: int) -> str:
    """Ask for real-time scheduling (SCHED_FIFO at ``priority``, else at 1 where only that is
    permitted: ``RLIMIT_RTPRIO``) for the calling thread and the threads it starts from then on;
    what was granted, as text for the summary."""
    err = None
    for p in sorted({priority, 1}, reverse=True):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p))
            return f"SCHED_FIFO {p}"
        except (AttributeError, OSError) as e:  # not Linux, or not permitted (no CAP_SYS_NICE)
            err = e
    return f"no ({getattr(err, 'strerror', None) or type(err).__name__})"


def current_scheduling() -> str:
    """The calling thread's scheduling policy as :func:`ask_realtime` words it (``SCHED_OTHER``
    when it was not asked for or not granted)."""
    try:
        policy = os.sched_getscheduler(0)
    except (AttributeError, OSError) as err:
        return f"unknown ({type(err).__name__})"
    if policy == getattr(os, "SCHED_FIFO", None):
        return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    return "SCHED_OTHER"


def stop_event() -> threading.Event:
    """An event set soon after SIGTERM or SIGINT, so loops can stop cleanly.

    The handler never touches the event itself: Python runs it on the main thread between two
    bytecodes, possibly inside ``Event.set``/``wait`` holding the event's lock, and a second
    ``set`` there deadlocks the process for good (docs/robustness.md). It only writes a byte to
    a pipe; a thread of its own
    reads it and sets the event. ``ev.signalled`` is set by a signal only, for a process whose
    ``ev`` is also set by a stop message (the field service's final wait ends on a signal)."""
    ev = threading.Event()
    ev.signalled = threading.Event()  # set by a signal only (``ev`` is also set by a stop message)
    r, w = os.pipe()
    os.set_blocking(w, False)

    def handler(_signum, _frame):
        try:
            os.write(w, b"s")
        except OSError:  # the pipe is full: a stop is already on its way
            pass

    def relay():
        os.read(r, 1)
        ev.signalled.set()
        ev.set()

    threading.Thread(target=relay, daemon=True, name="stop-signal").start()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return ev


def setup_logging(role: str) -> logging.Logger:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(message)s")
    logging.Formatter.converter = time.gmtime
    return logging.getLogger(f"triseek.{role}")


class TokenWatcher:
    """The liveliness tokens under a key expression, as a set of roles kept up to date."""

    def __init__(self, session, key_expr: str):
        import zenoh

        self._put = zenoh.SampleKind.PUT
        self.roles: set[str] = set()
        self._left: dict[str, float] = {}  # role -> when (monotonic s) its token last went
        self.cond = threading.Condition()
        self._session, self._key_expr = session, key_expr
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on, history=True)

    def _on(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if sample.kind == self._put:
                self.roles.add(role)
                self._left.pop(role, None)
            else:
                self.roles.discard(role)
                self._left[role] = time.monotonic()
            self.cond.notify_all()

    def present(self, left_within: float = 0.0) -> set[str]:
        """The roles whose token is there now, and those whose token went in the last
        ``left_within`` seconds."""
        with self.cond:
            now = time.monotonic()
            return self.roles | {r for r, t in self._left.items() if now - t <= left_within}

    def wait(self, roles, timeout: float, stop: threading.Event | None = None, check=None) -> set[str]:
        """Wait until every role in ``roles`` is present; return the missing ones on timeout/stop.

        ``check()`` is called while waiting (it may raise, e.g. when a child process died)."""
        roles = set(roles)
        deadline = time.monotonic() + timeout
        next_poll = time.monotonic() + self.POLL_S
        with self.cond:
            while not roles <= self.roles:
                if check is not None:
                    check()
                if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                    return roles - self.roles
                if time.monotonic() >= next_poll:
                    self.cond.release()
                    try:
                        self._poll()
                    finally:
                        self.cond.acquire()
                    next_poll = time.monotonic() + self.POLL_S
                self.cond.wait(0.05)
        return set()

    #: The subscriber's history is fetched once, at declaration; a client whose router came up
    #: later would miss tokens declared before it connected, so they are also polled.
    POLL_S = 0.5

    def _poll(self) -> None:
        found = set()
        for reply in self._session.liveliness().get(self._key_expr, timeout=0.2):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        with self.cond:
            if not found <= self.roles:
                self.roles |= found
                self.cond.notify_all()

    def close(self) -> None:
        self._sub.undeclare()
