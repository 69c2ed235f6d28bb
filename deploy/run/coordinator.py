"""The lockstep clock's coordinator: virtual time over Zenoh, moved by agreement.

The launcher runs a :class:`Coordinator` in place of waiting on the wall. It publishes ticks
(:class:`~common.messages.Tick`) and collects every live agent's answer
(:class:`~common.messages.Done`) to each. The rule, the in-process world's
(:func:`agents.inproc.schedule`):

- a superstep at the current instant carries, per agent, how many states it has published so
  far; each receiver takes exactly those before it runs (no message in flight is ever missed,
  none from the running superstep is ever taken early -- termination detection by counts);
- while the last superstep published anything, the next one runs at the same instant;
- otherwise time jumps to the earliest of the agents' wake times (a sleep, a deadline, the
  end of a pause, a delayed delivery to an agent waiting for states:
  :meth:`~common.io.clock.VirtualClock.next_wake`) and of the schedule's process faults
  (:mod:`common.process_faults`), which are applied
  there: a crash is a SIGKILL by the supervisor and a notice in the tick, a pause a notice (the
  paused agent holds its deliveries and does not step, as in-process); a pause or crash of the
  field service is in the network layer's query rule, and a crash also kills the process;
- states an agent published ahead of time (:mod:`agents.drive.lockstep`, Done ``ahead``) are not
  counted before their time; at their time, if every agent that wakes then published ahead,
  the tick carries them as ``early`` (taken after a first run: the two supersteps of a step's
  instant in one), else they count as published at that instant and the next superstep
  takes them;
- where nothing but the agents' steps can happen -- every live agent wakes at the early tick's
  instant, no link can bring a state within its step or touch a field query (:func:`frees`),
  no pause is still to end, the field service has not crashed -- the early tick also carries
  ``free_until``, the next process fault's time (at most :data:`FREE_SPAN_INSTANTS` steps on):
  the agents go on through the instants before it by themselves (:mod:`agents.drive.lockstep`)
  and answer once; the coordinator checks that they all reached the same instant with one state
  per instant each, and goes on from there.

No sleeps and no timeouts decide anything: the waits only watch for a child that died and for
a stall -- no answer taken for :data:`STALL_S` wall seconds -- either of which fails the run,
naming the agents whose answers are owed. A run is never cut for being long, only for stopping.

An answer is taken only if it can be its role's answer to the current tick (:meth:`Coordinator._admit`):
from a live agent, for exactly the current tick's ``seq``, the first for it, its counts not
going back, and from the role's one Zenoh session -- the id its keystore gave it (which the ACL
already holds its key to), else the session of its first answer taken. Every other
answer is dropped and counted, and the counts and a digest of every tick sent and answer taken
go into the launcher's outcome (:meth:`Coordinator.protocol`): an answer from someone else with a
role's key can neither end, skip nor hold a wait, and the judge says it was there.
"""

from __future__ import annotations

import collections
import hashlib
import math
import threading
import time

from common import keys, messages, roster
from common.faults import FaultPlan
from agents.drive.lockstep import QUERY_TIMEOUT_S
from common.io.netem import LinkLayer
from common.io.transport import LOCKSTEP_PATIENCE_S
from common.process_faults import CRASH, Cursor
from common.roster import LINK_ENDS

#: Wall seconds between looks at the children while waiting for answers (a dead child fails the
#: run; a child's exit also ends the wait at once).
WATCH_S = 1.0
#: The largest answer decoded (bytes): a Done is some hundred bytes; a larger one is dropped unread.
DONE_MAX_BYTES = 4096
#: Sessions told apart per role's key (bounded memory): answers from more are counted together.
SOURCES_KEPT = 16
#: Wall seconds without an answer taken after which the run has stalled and fails: a stopped
#: process only delays a run as long as its links' patience, and a field query is retried for
#: :data:`agents.drive.lockstep.QUERY_TIMEOUT_S`; beyond both together nothing is coming.
STALL_S = LOCKSTEP_PATIENCE_S + QUERY_TIMEOUT_S
#: The most instants the agents go through on their own before they answer (``free_until`` is
#: at most this many steps ahead): a free stretch has to end in an answer well within
#: :data:`STALL_S`, or a long run would be taken for a stalled one (docs/robustness.md, *Long
#: runs*); a host would have to step a hundred times slower than ours for 1000 to take that long.
FREE_SPAN_INSTANTS = 1000
#: Simulated seconds beyond a step that a link's least delay must exceed for its states to count
#: as never on time (:func:`frees`): past the float rounding of ``t_k + delay`` against ``t_{k+1}``.
FREE_MARGIN_S = 1e-6


class LockstepFailed(RuntimeError):
    """The coordinator could not go on; the text says why."""


class Coordinator:
    """Moves a run's virtual time (``session``: the launcher's Zenoh session).

    The next tick is decided and published in the callback that takes the last answer of a
    superstep (one thread hop fewer per superstep than handing over to a waiting thread);
    :meth:`run` only starts it, watches the children and the wall-time limit, and waits.

    Parameters
    ----------
    session : zenoh.Session
        The launcher's.
    run_id : str
        The run's id (its ``@clock`` keys).
    plan : FaultPlan
        The scenario's faults: its process faults are applied at their instants
        (:class:`~common.process_faults.ProcessSchedule`).
    supervisor : Supervisor, optional
        The launcher's children, to signal and watch; ``None`` for processes started by hand.
    say : callable
        ``say(text, level)``: the run's log.
    zids : dict, optional
        A secured run's Zenoh session id per role (its keystore's): each agent's answers are
        taken from that session only. Without it, from the session of its first answer taken.
    radio : Radio, optional
        The scenario's ``[network.radio]`` (its links lose states).
    dt : float, optional
        The scenario's step (s): with it, links that delay every state past the next step do not
        keep the agents from running free (:func:`frees`).
    pace : float, optional
        At most this many simulated seconds a wall second (``triseek run --pace``, to watch a
        run live): each tick waits until its instant's wall time. Pacing only waits: the run is
        the unpaced one, bit for bit.
    """

    def __init__(self, session, run_id: str, plan: FaultPlan, supervisor=None, say=lambda text, level="INFO": None,
                 zids: dict[str, str] | None = None, radio=None, dt: float | None = None, pace: float | None = None):
        import zenoh

        self.run_id, self.plan, self.supervisor, self.say = run_id, plan, supervisor, say
        self._pub = session.declare_publisher(keys.clock_tick(run_id), congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
        self._cond = threading.Condition()
        if supervisor is not None:  # a child's exit is seen at once, not at the next WATCH_S
            supervisor.on_exit.append(self._wake)
        self._done: dict[str, messages.Done] = {}
        self.supersteps = 0
        self.instants = 0
        self.early_ticks = 0  # instants whose two supersteps ran as one (states published ahead)
        self.free_instants = 0  # of those, the ones the agents went through on their own
        self._live = set(roster.AGENTS)
        self._sent = {r: 0 for r in roster.AGENTS}
        self._t, self._epoch = 0.0, 0
        layer = LinkLayer(plan, seed=0, radio=radio)  # whether a link is faulted does not depend on the seed
        # (a paced run takes every instant's tick: the agents running free would outrun the pace)
        self._links_free = frees(layer, dt) and pace is None
        self._free_span_s = math.inf if dt is None else FREE_SPAN_INSTANTS * dt
        self.pace, self._t0_wall = pace, None
        self._schedule = layer.schedule
        self._faults = Cursor(self._schedule)  # the process faults, taken at their instants
        self.injected: list[str] = self._faults.injected  # the process faults it applied, for the run's status
        self._freed = False  # the current tick let the agents run free
        self._over = False
        self._error: Exception | None = None
        # the answers not taken, per role's key; the sessions answers came from, per role's key;
        # the session of each agent's first answer taken; what was sent and taken, hashed
        self.dropped: collections.Counter = collections.Counter()
        self._sources: dict[str, collections.Counter] = {}
        self._session_of: dict[str, str | None] = {r: zids[r] for r in roster.AGENTS} if zids else {}
        self._digest, self._hashed = hashlib.sha256(), 0
        self._progress = time.monotonic()  # when the last answer was taken (or the first tick sent)
        self._sub = session.declare_subscriber(keys.all_clock_done(run_id), self._on_done)

    def close(self) -> None:
        if self.supervisor is not None and self._wake in self.supervisor.on_exit:
            self.supervisor.on_exit.remove(self._wake)
        self._sub.undeclare()
        self._pub.undeclare()

    def _tick(self, crashed: list, paused: list, final: bool = False, sent: dict | None = None,
              early: dict | None = None, free_until: float | None = None) -> None:
        self._epoch += 1
        self._freed = free_until is not None
        if self.pace is not None:  # only waits: what the tick says is what it would say unpaced
            now = time.monotonic()
            self._t0_wall = now if self._t0_wall is None else self._t0_wall
            wait = self._t0_wall + self._t / self.pace - now
            if wait > PACE_WAIT_MAX_S:  # a jump to a far instant: waited in part, the pace's origin moved by the rest
                self._t0_wall -= wait - PACE_WAIT_MAX_S
                wait = PACE_WAIT_MAX_S
            time.sleep(max(0.0, wait))
        payload = messages.encode(messages.Tick(roster.LAUNCHER, self._epoch, self._t,
                                                dict(self._sent) if sent is None else sent,
                                                crashed, paused, final, early, free_until))
        self._hash(payload)
        self._pub.put(payload)

    def _hash(self, payload: bytes) -> None:
        """Into the digest of the protocol as the coordinator saw it (lock held)."""
        self._digest.update(len(payload).to_bytes(8, "big") + payload)
        self._hashed += 1

    def _on_done(self, sample) -> None:
        role = keys.role_of(str(sample.key_expr))
        role = role if roster.is_agent(role) else "?"
        payload = sample.payload.to_bytes()
        with self._cond:
            done = self._admit(role, payload, _source(sample))
            if done is None:
                self.dropped[role] += 1
                return
            self._hash(payload)
            self._done[role] = done
            self._progress = time.monotonic()
            if self._over or not all(r in self._done and self._done[r].seq >= self._epoch for r in self._live):
                return
            try:
                self._next()
            except Exception as err:  # the run cannot go on: the waiting thread says why
                self._error, self._over = err, True
            self._cond.notify_all()

    def _admit(self, role: str, payload: bytes, source: str | None) -> messages.Done | None:
        """The answer in ``payload`` on ``role``'s key from session ``source``, if it can be that
        role's answer to the current tick; ``None`` (to be dropped) if not (lock held).

        A live agent answers each tick once, with the tick's ``seq`` (its half never answers a
        tick twice nor one it has not had: :mod:`agents.drive.lockstep`), and its counts of states
        published never go back; the role's session is the id given to it, else the one of its
        first answer taken."""
        seen = self._sources.setdefault(role, collections.Counter())
        seen[source if source in seen or len(seen) < SOURCES_KEPT else "..."] += 1
        if role not in self._live or len(payload) > DONE_MAX_BYTES:
            return None
        if role in self._session_of and source != self._session_of[role]:
            return None
        try:
            done = messages.decode(payload)
        except messages.MessageError:
            return None
        held = self._done.get(role)
        if not (isinstance(done, messages.Done) and done.sender == role and done.seq == self._epoch > 0
                and not self._over and (held is None or (held.seq < done.seq and held.sent <= done.sent))
                and done.stamp >= self._t):
            return None
        self._session_of.setdefault(role, source)
        return done

    def _stalled(self, stall_s: float) -> str:
        """Why the run cannot go on: who owes an answer to the current tick (lock held)."""
        waiting = sorted(r for r in self._live if r not in self._done or self._done[r].seq < self._epoch)
        who = [self.supervisor.describe(r) if self.supervisor is not None else roster.name(r) for r in waiting]
        dropped = [f"{n} on {roster.name(r)}'s key" for r, n in sorted(self.dropped.items()) if n]
        return (f"stalled at t={self._t:g} s (virtual): no answer to tick {self._epoch} from {', '.join(who)} "
                f"for {stall_s:g} s" + (f"; answers dropped (not the current tick's, or from another session): "
                                          f"{', '.join(dropped)}" if dropped else ""))

    def protocol(self) -> dict:
        """The protocol as the coordinator saw it: ``dropped``, per role's key, the answers not
        taken; ``foreign``, per role, the answers from a session not the one of its first answer
        taken (dropped too); ``digest`` (SHA-256) of the ticks sent and answers taken, in order,
        each preceded by its length (8 bytes, big-endian), and ``messages``, how many."""
        with self._cond:
            foreign = {}
            for role, seen in self._sources.items():
                own = self._session_of.get(role, max(seen, key=seen.get))
                n = sum(c for s, c in seen.items() if s != own)
                if n:
                    foreign[role] = n
            return {"dropped": dict(sorted(self.dropped.items())), "foreign": dict(sorted(foreign.items())),
                    "digest": self._digest.hexdigest(), "messages": self._hashed}

    def _next(self) -> None:
        """Every live agent answered the current tick: decide and publish the next (lock held)."""
        self.supersteps += 1
        answers = {r: self._done[r] for r in self._live}
        if self._freed:
            before = self._ran_free(answers)
        else:
            before = dict(self._sent)
        for r, done in answers.items():
            # what was published ahead of its time is not published yet
            self._sent[r] = done.sent - (done.ahead[1] if done.ahead is not None else 0)
        if self._sent != before:
            self._tick([], [])  # what was published is taken at the same instant
            return
        if all(d.finished for d in answers.values()):
            self._finish()
            return
        wake = min((d.wake for d in answers.values() if d.wake is not None), default=math.inf)
        nxt = min(wake, self._faults.next_time)
        if not math.isfinite(nxt) or nxt < self._t:
            raise LockstepFailed(f"virtual time cannot move on from t={self._t:g} s: no agent has anything to do")
        self._t = nxt
        self.instants += 1
        crashed, paused = [], []
        for event in self._faults.take(nxt):
            role = event.role
            if event.action == CRASH:
                # our children are SIGKILLed now; an agent started by hand ends itself on the
                # tick that names it (a field service started by hand keeps running, but the
                # query rule already sends it nothing from its crash on)
                if self.supervisor is not None:
                    self.supervisor.kill(role, event.text)
                self._live.discard(role)
                crashed.append(role)
            elif roster.is_agent(role):
                paused.append([role, event.until])
            self.say(f"fault injected at t={nxt:g} s (virtual): {event.text}", "WARNING")
        if not self._live:
            self._finish()
            return
        due = [r for r in self._live if answers[r].wake == nxt]
        if due and not (crashed or paused) and all(answers[r].ahead is not None and answers[r].ahead[0] == nxt
                                                   for r in due):
            sent = dict(self._sent)
            for r in due:
                self._sent[r] = answers[r].sent
            self.early_ticks += 1
            self._tick(crashed, paused, sent=sent, early=dict(self._sent), free_until=self._free_until(due))
            return
        self._tick(crashed, paused)

    def _free_until(self, due: list) -> float | None:
        """How far the agents may run on their own from an early tick at ``self._t``: up to the
        next process fault, and at most :data:`FREE_SPAN_INSTANTS` steps, if every live agent
        wakes now, none is paused, the links let them (:func:`frees`) and the field service
        answers at once; else ``None``."""
        t = self._t
        if not (self._links_free and not self._schedule.crashed_by(roster.FIELD, t)
                and not self._schedule.pause_open(t) and set(due) == self._live):
            return None
        return min(self._faults.next_time, t + self._free_span_s)

    def _ran_free(self, answers: dict) -> dict:
        """The answers to a tick that let the agents run free: move to the instant they reached
        and check they agree; returns their counts as they must be (one state per instant each)."""
        free = {d.free for d in answers.values()}
        stamps = {d.stamp for d in answers.values()}
        if len(free) != 1 or len(stamps) != 1:
            raise LockstepFailed("the agents ran free to different instants: "
                                 + ", ".join(f"{roster.name(r)} {d.free} to t={d.stamp:g} s" for r, d in answers.items()))
        n = free.pop()
        self._t = stamps.pop()
        self.instants += n
        self.early_ticks += n
        self.free_instants += n
        expected = {r: self._sent[r] + n for r in self._live}
        for r, done in answers.items():
            got = done.sent - (done.ahead[1] if done.ahead is not None else 0)
            if got != expected[r]:
                raise LockstepFailed(f"{roster.name(r)} published {got - self._sent[r]} states in {n} instants "
                                     "run free (one each expected)")
        return {**self._sent, **expected}

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _finish(self) -> None:
        self._tick([], [], final=True)
        self._over = True

    def run(self, stall_s: float = STALL_S) -> dict:
        """Tick until every live agent's steps are done; returns counts for the summary.

        Raises :class:`LockstepFailed` when no answer was taken for ``stall_s`` wall seconds,
        naming the agents that owe one (however long the run is: only a stop ends it)."""
        t0 = time.perf_counter()
        with self._cond:
            self._tick([], [])
            self._progress = time.monotonic()
            while not self._over:
                if self.supervisor is not None:
                    self.supervisor.check()
                if time.monotonic() - self._progress > stall_s:
                    raise LockstepFailed(self._stalled(stall_s))
                self._cond.wait(min(WATCH_S, stall_s))
        if self._error is not None:
            raise self._error if isinstance(self._error, LockstepFailed) else LockstepFailed(str(self._error))
        return {"supersteps": self.supersteps, "instants": self.instants, "early_ticks": self.early_ticks,
                "free_instants": self.free_instants,
                "virtual_end_s": self._t,
                "lockstep_wall_s": time.perf_counter() - t0, "protocol": self.protocol()}


#: The longest a paced tick waits (wall s, in a Zenoh callback, the coordinator's lock held): a
#: jump to a far instant is not waited out whole.
PACE_WAIT_MAX_S = 1.0


def frees(layer: LinkLayer, dt: float | None) -> bool:
    """Whether the links let the agents run free: nothing delays, drops or duplicates a field
    query or its reply, and every agent link either passes states as they are or delays each
    past the next step (by more than ``dt`` and :data:`FREE_MARGIN_S`: then no state is ever
    on time, no agent waits for one after its first step -- and a free window starts only at an
    early tick, after it -- and an instant holds nothing but the agents' steps; its losses and
    late deliveries are each receiver's own). ``dt`` ``None``: only unfaulted links."""
    for a in LINK_ENDS:
        for b in LINK_ENDS:
            if a == b or not layer.faulted(a, b):
                continue
            link = layer.link(a, b)
            late = dt is not None and link is not None and link.least_delay > dt + FREE_MARGIN_S
            if roster.FIELD in (a, b) or not late:
                return False
    return True


def _source(sample) -> str | None:
    """The Zenoh session that published ``sample``: the id in its timestamp (every triseek session
    timestamps what it sends); ``None`` for a sample without one."""
    ts = getattr(sample, "timestamp", None)
    return str(ts.get_id()) if ts is not None else None
