"""The start and the end of a run over Zenoh, as any launcher says them.

:class:`RunControl` is what ``triseek run``'s :class:`~deploy.run.launcher.Launcher` and
``triseek start`` (:mod:`deploy.run.external`, processes started by hand) share: waiting on the
liveliness tokens until every process is alive and linked, the common start time, the
launcher's log in the trace, and at the end its outcome (:func:`common.io.judge.launch_outcome`
on ``launcher/diag``) followed by ``stop``.
"""

from __future__ import annotations

import time

from common import keys, messages, roster
from common.io.judge import launch_outcome
from common.io.proc import RecorderWatch, TokenWatcher
from common.scenario import Scenario

#: Wall seconds a launcher waits for the processes' tokens (alive, then linked).
ALIVE_TIMEOUT_S = 30.0
#: Wall seconds between the start broadcast and the common start time t = 0.
START_LEAD_S = 0.5
#: After a run that did not finish: wall seconds to wait for the recorder to hold the outcome
#: before the processes are stopped.
OUTCOME_WAIT_S = 5.0


class LaunchError(RuntimeError):
    """The run could not be started or did not finish; the text says which process and why."""


def wall_misses_explained(scenario: Scenario) -> int | None:
    """On the wall clock, the deadline misses the fault plan explains (``None`` elsewhere)."""
    if scenario.run.clock != "wall":
        return None
    from agents.inproc import planned_misses

    return planned_misses(scenario)


class RunControl:
    """A launcher's side of run ``run_id`` on ``session``: its watchers of the processes'
    ``alive`` and ``ready`` tokens, its ``control`` publisher and its log in the trace."""

    def __init__(self, session, run_id: str):
        self.session, self.run_id = session, run_id
        self.alive = TokenWatcher(session, keys.all_alive(run_id))
        self.ready = TokenWatcher(session, keys.all_ready(run_id))
        self._control = session.declare_publisher(keys.control(run_id))
        self._log_seq = 0
        self.start_wall: float | None = None

    def wait(self, watcher: TokenWatcher, roles: set[str], what: str, timeout: float = ALIVE_TIMEOUT_S,
             check=None) -> None:
        """Until every one of ``roles`` holds its token on ``watcher``; else :class:`LaunchError`
        naming those that do not.

        Parameters
        ----------
        watcher : TokenWatcher
            :attr:`alive` or :attr:`ready`.
        roles : set of str
            The roles waited for.
        what : str
            What they are not, for the error (``"alive"``).
        timeout : float
            Wall seconds.
        check : callable, optional
            Called while waiting; may raise first (a child that died).
        """
        missing = watcher.wait(roles, timeout, check=check)
        if missing:
            raise LaunchError(f"not {what} after {timeout:.0f} s: " + ", ".join(roster.name(r) for r in sorted(missing)))

    def wait_linked(self, timeout: float = ALIVE_TIMEOUT_S, check=None) -> None:
        """Every process alive, then every process linked to its peers."""
        self.wait(self.alive, set(roster.CHILDREN), "alive", timeout, check)
        self.wait(self.ready, set(roster.LINKED), "linked to their peers", timeout, check)

    def start(self) -> float:
        """Broadcast the common start time (Unix s, :data:`START_LEAD_S` from now) and put the
        launcher's session id in the trace; returns the start time."""
        self.start_wall = time.time() + START_LEAD_S
        self._control.put(messages.encode(messages.Control(roster.LAUNCHER, 1, 0.0, "start", self.start_wall)))
        self.log(f"Zenoh session {self.session.zid()}")
        return self.start_wall

    def log(self, text: str, level: str = "INFO") -> None:
        """``text`` in the trace's log (``log/launcher``)."""
        self._log_seq += 1
        self.session.put(keys.log(self.run_id, roster.LAUNCHER),
                         messages.encode(messages.Log(roster.LAUNCHER, self._log_seq, 0.0, level, text)))

    def end(self, outcome: str, error: str | None, injected: list[str], wall_s: float | None,
            scenario: Scenario, wait_recorded: bool = False, protocol: dict | None = None,
            zids: dict[str, str] | None = None) -> None:
        """The launcher's outcome into the trace, then ``stop``. With ``wait_recorded``, waits
        (at most :data:`OUTCOME_WAIT_S`) until the recorder holds the outcome: for a run whose
        processes are stopped right after.

        Parameters
        ----------
        outcome, error, injected, wall_s
            As :func:`common.io.judge.launch_outcome` takes them.
        scenario : Scenario
            The run's (on the wall clock, the misses its plan explains are computed from it).
        wait_recorded : bool
            Wait until the recorder holds the outcome.
        protocol : dict, optional
            The lockstep coordinator's (:meth:`~deploy.run.coordinator.Coordinator.protocol`).
        zids : dict, optional
            A secured run's: the Zenoh session id each role was given (the judge holds the
            sessions seen on a role's keys to it).
        """
        watch = RecorderWatch(self.session, self.run_id, roster.LAUNCHER) if wait_recorded else None
        self.session.put(keys.diag(self.run_id, roster.LAUNCHER), messages.encode(messages.Diag(
            roster.LAUNCHER, 1, 0.0,
            launch_outcome(outcome, error, injected, wall_s, wall_misses_explained(scenario), protocol, zids))))
        if watch is not None:
            watch.wait(OUTCOME_WAIT_S)
        self._control.put(messages.encode(messages.Control(roster.LAUNCHER, 2, 0.0, "stop", 0.0)))

    def close(self) -> None:
        for w in (self.alive, self.ready):
            w.close()
        self._control.undeclare()
