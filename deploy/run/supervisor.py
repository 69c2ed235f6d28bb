"""The supervisor: a run's child processes -- spawning, watching, the process faults, stopping.

Children are started with ``subprocess`` (a fresh interpreter each: never ``fork`` around Zenoh),
each in its own session with its own log file in the run folder. A child that exits when it
should not is a :class:`ChildFailed` naming it, its PID, exit code and last log lines. Process
faults (``[[faults.processes]]``, scheduled by :mod:`common.process_faults`) are signals at
their simulated times on the run's clock: SIGKILL for a crash, SIGSTOP then SIGCONT for a pause.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from common import roster
from common.faults import FaultPlan
from common.io.clock import Clock
from common.io.proc import launcher_env
from common.process_faults import CRASH, PAUSE, RESUME, ProcessEvent, ProcessSchedule
from deploy.run.prepare import private_file

STOP_TIMEOUT_S = 5.0
#: The signal that carries out each action of the process-fault schedule.
SIGNAL_OF = {CRASH: signal.SIGKILL, PAUSE: signal.SIGSTOP, RESUME: signal.SIGCONT}


def _proc_state(pid: int) -> str | None:
    """The one-letter state of process ``pid`` (``/proc/<pid>/stat``), ``None`` if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


#: Longest single wait of the launcher's main thread (s): how soon it sees a signal another thread took.
SIGNAL_POLL_S = 0.2


class ChildFailed(RuntimeError):
    """A child process exited when it should not have; the text names it and says how."""


@dataclass
class Child:
    role: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def exit_code(self):
        return self.proc.poll()


class Supervisor:
    """The children of one run, started into ``out_dir`` (their logs, ``processes.json``)."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.children: list[Child] = []
        self.crashed: set[str] = set()  # roles we SIGKILLed on purpose (faults.processes)
        self.injected: list[str] = []  # what the injected process faults did, for the summary
        #: per role, what its command starts with (``ip netns exec NS`` in packet mode, which
        #: execs in place: the PID we signal is still the Python process's)
        self.prefix: dict[str, list[str]] = {}
        self._exited = threading.Condition()
        #: called (from a watcher thread) when any child exits: a waiter of its own is woken
        self.on_exit: list = []
        #: added to every child's environment (:func:`common.io.proc.launcher_env`'s)
        self.env: dict[str, str] = {}

    def spawn(self, role: str, module: str, args: list[str]) -> Child:
        log_path = self.out_dir / f"{roster.process_name(role)}.log"
        with open(log_path, "wb", opener=private_file) as logf:
            proc = subprocess.Popen([*self.prefix.get(role, []), sys.executable, "-u", "-m", module, *args],
                                    stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True, cwd=os.getcwd(),
                                    env={**launcher_env(), **self.env})  # the child dies with us: common.io.proc.die_with_parent
        child = Child(role, proc, log_path)
        self.children.append(child)
        threading.Thread(target=self._watch, args=(child,), daemon=True, name=f"watch-{role}").start()
        tmp = self.out_dir / "processes.json.tmp"  # replaced whole: a reader never sees half a file
        with open(tmp, "w", opener=private_file) as f:
            json.dump([{"role": c.role, "pid": c.proc.pid, "log": str(c.log_path)} for c in self.children], f, indent=2)
        tmp.replace(self.out_dir / "processes.json")
        return child

    def _watch(self, child: Child) -> None:
        child.proc.wait()
        with self._exited:
            self._exited.notify_all()
        for wake in list(self.on_exit):
            wake()

    def child(self, role: str) -> Child | None:
        return next((c for c in self.children if c.role == role), None)

    def check(self, finished_ok: frozenset[str] = frozenset()) -> None:
        """Raise :class:`ChildFailed` for a child that exited, unless it is one we crashed, one
        in ``finished_ok`` that exited with code 0, or one beside the run (:data:`common.roster.ASIDE`)."""
        for c in self.children:
            code = c.exit_code
            if c.role in self.crashed and code == -signal.SIGKILL or c.role in roster.ASIDE:
                continue  # the crash we injected, or a process beside the run (its log says why it ended)
            if code is not None and not (c.role in finished_ok and code == 0):
                tail = c.log_path.read_text(errors="replace").strip().splitlines()[-3:]
                raise ChildFailed(f"{roster.name(c.role)} (pid {c.proc.pid}) exited with code {code}"
                                  + (f": {' | '.join(tail)}" if tail else "") + f" (log: {c.log_path})")

    def wait_finished(self, roles: frozenset[str], timeout: float, done: frozenset[str] = frozenset()) -> set[str]:
        """Block until every child in ``roles`` has exited with 0 or was crashed on purpose,
        or ``timeout`` wall seconds pass (returns those still running); ``done``: children that
        already finished, for whom exit code 0 is no failure either. No polling: the
        children's exits wake it (and it looks for signals every :data:`SIGNAL_POLL_S`). Raises
        :class:`ChildFailed` as :meth:`check` does."""
        import time

        deadline = time.monotonic() + timeout
        with self._exited:
            while True:
                self.check(finished_ok=roles | done)
                running = {c.role for c in self.children
                           if c.role in roles and not (c.exit_code == 0 or c.role in self.crashed)}
                remaining = deadline - time.monotonic()
                if not running or remaining <= 0:
                    return running
                # in slices: a Ctrl-C that the kernel hands to another thread (one of Zenoh's)
                # only sets Python's flag, and the main thread runs its handler -- the
                # KeyboardInterrupt that stops the run -- only when it wakes
                self._exited.wait(min(remaining, SIGNAL_POLL_S))

    def schedule_process_faults(self, plan: FaultPlan, clock: Clock, say) -> None:
        """The events of the plan's process-fault schedule as signals at their simulated times
        on ``clock`` (:data:`SIGNAL_OF`); ``say(text, level)`` tells the run's log."""

        def fire(child: Child, event: ProcessEvent) -> None:
            if child.exit_code is not None:
                return
            sig = SIGNAL_OF[event.action]
            if sig == signal.SIGKILL:  # before the kill: the exit watcher must know it was us
                self.crashed.add(child.role)
            try:
                os.kill(child.proc.pid, sig)
            except ProcessLookupError:  # it exited on its own just now
                return
            if event.injects:
                self.injected.append(event.text)
                say(f"fault injected: {event.text} (pid {child.proc.pid}, signal {signal.Signals(sig).name})",
                    "WARNING")

        events = ProcessSchedule(plan).events
        for event in events:
            if self.child(event.role) is None:
                raise ValueError(f"a process fault names {roster.name(event.role)}, which this run did not start")
        for event in events:
            clock.at(event.t, fire, self.child(event.role), event)

    def describe(self, role: str) -> str:
        """``role``'s name with its PID and, when it is not simply running, its state (a process
        stopped by SIGSTOP or a debugger is the usual reason a run waits for it)."""
        child = self.child(role)
        if child is None:
            return roster.name(role)
        state = _proc_state(child.proc.pid)
        note = {"T": ", stopped (SIGSTOP?)", "t": ", stopped by a debugger", "D": ", in uninterruptible I/O",
                "Z": ", exited"}.get(state, "")
        return f"{roster.name(role)} (pid {child.proc.pid}{note})"

    def kill(self, role: str, text: str) -> None:
        """Crash ``role`` now (SIGKILL), on purpose (``text``: which fault of the plan it is)."""
        child = self.child(role)
        if child is None or child.exit_code is not None:
            return
        self.crashed.add(role)  # before the kill: the exit watcher must know it was us
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.proc.pid, signal.SIGKILL)
        child.proc.wait()

    def stop_all(self) -> None:
        """SIGTERM by :data:`common.roster.STOP_RANK` (agents, field, recorder, router: so the
        trace sees the end); SIGKILL whatever has not exited after :data:`STOP_TIMEOUT_S`."""
        for c in self.children:  # a paused process cannot take SIGTERM
            if c.exit_code is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGCONT)
        ranks = sorted({roster.STOP_RANK.get(c.role, 9) for c in self.children})
        for rank in ranks:
            group = [c for c in self.children if roster.STOP_RANK.get(c.role, 9) == rank and c.exit_code is None]
            for c in group:
                c.proc.send_signal(signal.SIGTERM)
            for c in group:
                try:
                    c.proc.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait(STOP_TIMEOUT_S)

    def processes(self) -> list[dict]:
        return [{"role": c.role, "pid": c.proc.pid, "exit_code": c.exit_code} for c in self.children]
