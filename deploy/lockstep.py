"""The lockstep clock's coordinator: virtual time over Zenoh, moved by agreement.

The launcher runs a :class:`Coordinator` in place of waiting on the wall. It publishes ticks
(:class:`~common.messages.Tick`) and collects every live agent's answer
(:class:`~common.messages.Done`) to each. The rule, the in-process world's
(:func:`agents.inproc.schedule`):

- a superstep at the current instant carries, per agent, how many states it has published so
  far; each receiver takes exactly those before it runs (no message in flight is ever missed,
  none from the running superstep is ever taken early -- termination detection by counts);
- while the last superstep published anything, the next one runs at the same instant;
- otherwise time jumps to the earliest of the agents' wake times (a sleep, a deadline, a
  delayed delivery, the end of a pause) and of the plan's process faults, which are applied
  there: a crash is a SIGKILL by the supervisor and a notice in the tick, a pause a notice (the
  paused agent holds its deliveries and does not step, as in-process); a pause or crash of the
  field service is in the network layer's query rule, and a crash also kills the process.

No sleeps and no timeouts decide anything: the waits only watch for a child that died and for
an overall wall-time limit, either of which fails the run.
"""

from __future__ import annotations

import math
import threading
import time

from common import keys, messages, roster
from common.faults import FaultPlan

#: Wall seconds between looks at the children while waiting for answers (a dead child fails the run).
WATCH_S = 1.0


class LockstepFailed(RuntimeError):
    """The coordinator could not go on; the text says why."""


class Coordinator:
    """Moves a run's virtual time (``session``: the launcher's Zenoh session)."""

    def __init__(self, session, run_id: str, plan: FaultPlan, supervisor=None, say=lambda text, level="INFO": None):
        import zenoh

        self.run_id, self.plan, self.supervisor, self.say = run_id, plan, supervisor, say
        self._pub = session.declare_publisher(keys.clock_tick(run_id), congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
        self._cond = threading.Condition()
        self._done: dict[str, messages.Done] = {}
        self._sub = session.declare_subscriber(keys.all_clock_done(run_id), self._on_done)
        self.supersteps = 0
        self.instants = 0
        self.injected: list[str] = []  # the process faults it applied, for the run's status

    def _on_done(self, sample) -> None:
        role = keys.role_of(str(sample.key_expr))
        try:
            done = messages.decode(sample.payload.to_bytes())
        except messages.MessageError:
            return  # not the protocol's: ignored (only agents answer ticks)
        if isinstance(done, messages.Done) and done.sender == role and roster.is_agent(role):
            with self._cond:
                held = self._done.get(role)
                if held is None or done.seq > held.seq:
                    self._done[role] = done
                    self._cond.notify_all()

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()

    def _tick(self, epoch: int, t: float, sent: dict, crashed: list, paused: list, final: bool = False) -> None:
        self._pub.put(messages.encode(messages.Tick(roster.LAUNCHER, epoch, t, sent, crashed, paused, final)))

    def _answers(self, epoch: int, live: set[str], deadline: float) -> dict[str, messages.Done]:
        with self._cond:
            while not all(r in self._done and self._done[r].seq >= epoch for r in live):
                if self.supervisor is not None:
                    self.supervisor.check()
                if time.monotonic() > deadline:
                    waiting = sorted(r for r in live if r not in self._done or self._done[r].seq < epoch)
                    raise LockstepFailed(f"no answer to tick {epoch} from {', '.join(map(roster.name, waiting))} "
                                         "before the run's wall-time limit")
                self._cond.wait(WATCH_S)
            return {r: self._done[r] for r in live}

    def run(self, wall_limit_s: float) -> dict:
        """Tick until every live agent's steps are done; returns counts for the summary."""
        deadline = time.monotonic() + wall_limit_s
        live = set(roster.AGENTS)
        sent = {r: 0 for r in roster.AGENTS}
        # the plan's process faults, by time: (t, role, action, until)
        faults = sorted((p.at, p.role, p.action, p.end) for p in self.plan.processes)
        t, epoch = 0.0, 0
        crashed_now: list[str] = []
        paused_now: list[list] = []
        t0 = time.perf_counter()
        while True:
            epoch += 1
            self._tick(epoch, t, dict(sent), crashed_now, paused_now)
            crashed_now, paused_now = [], []
            answers = self._answers(epoch, live, deadline)
            self.supersteps += 1
            before = dict(sent)
            for r, done in answers.items():
                sent[r] = done.sent
            if sent != before:
                continue  # what was published is taken at the same instant
            if all(d.finished for d in answers.values()):
                break
            wake = min((d.wake for d in answers.values() if d.wake is not None), default=math.inf)
            nxt = min(wake, faults[0][0] if faults else math.inf)
            if not math.isfinite(nxt) or nxt < t:
                raise LockstepFailed(f"virtual time cannot move on from t={t:g} s: no agent has anything to do")
            t = nxt
            self.instants += 1
            while faults and faults[0][0] <= t:
                _at, role, action, until = faults.pop(0)
                text = next(p.describe() for p in self.plan.processes if (p.at, p.role, p.action) == (_at, role, action))
                self.injected.append(text)
                if action == "crash":
                    # our children are SIGKILLed now; a process started by hand ends itself on
                    # the tick that names it
                    if self.supervisor is not None:
                        self.supervisor.kill(role, text)
                    live.discard(role)
                    crashed_now.append(role)
                elif roster.is_agent(role):
                    paused_now.append([role, until])
                self.say(f"fault injected at t={t:g} s (virtual): {text}", "WARNING")
            if not live:
                break
        epoch += 1
        self._tick(epoch, t, dict(sent), [], [], final=True)
        return {"supersteps": self.supersteps, "instants": self.instants, "virtual_end_s": t,
                "lockstep_wall_s": time.perf_counter() - t0}
