"""An agent process on the lockstep clock: supersteps on the coordinator's ticks.

The same :class:`~agents.step.Agent`, the same Zenoh messages and the same network layer as a
wall-clock run -- but time is the coordinator's (:mod:`deploy.run.coordinator`). For each tick
(:class:`~common.messages.Tick`, superstep ``seq`` at simulated time ``stamp``) the process:

1. runs its scheduled calls due before ``stamp`` (delayed deliveries, which wake no one, may be
   due since the last tick: each runs at its own time), then applies the process faults of this
   instant (a peer crashed: ``peer_gone``; itself paused: deliveries are held until the pause
   ends);
2. runs its scheduled calls due at ``stamp`` (deliveries, the end of its pause);
3. takes, from each peer, exactly the states the tick says that peer had published before
   this superstep -- waiting for any still on the wire -- and passes them through the
   network layer at ``stamp`` (delivered now, delayed, dropped, duplicated);
4. runs the agent as far as its operations go at ``stamp`` (:class:`~agents.drive.superstep.Runner`);
   a field query is a real Zenoh query, answered by the field service in virtual time;
5. if the tick has ``early`` counts, takes those states too and runs the agent again (below);
6. answers with a :class:`~common.messages.Done`: states published so far, the earliest time
   it has anything to do, whether its steps are done.

Step 3 is the in-process world's end of a superstep, so a lockstep run is the in-process run,
bit for bit, whatever the host's load.

**Ahead of time.** A step's first superstep only publishes the agents' states, and the second
delivers them. In ``local`` gradient mode, an agent whose next operation is a
:class:`~agents.step.StepStart` at ``t`` -- with no process fault of the plan in ``(now, t]`` --
publishes its state for ``t`` at once, ahead of time, and says so in its Done (``ahead``); the
state depends on its own position, measurement and velocity only. When every agent that wakes
at ``t`` did so, the coordinator's tick for ``t`` carries their counts as ``early``: each agent
runs what the first superstep would have run, takes the early states where that superstep would
have ended, and runs again -- the same operations on the same messages in the same order, in one
superstep instead of two (half the ticks and answers of a fault-free run). Otherwise the states
published ahead are taken as if published at ``t``, in the superstep after it. ``leader`` mode,
where a superstep's first run can publish (the leader's g), never runs ahead.

**Running free.** An early tick may also carry ``free_until`` (the coordinator decides where:
:mod:`deploy.run.coordinator`). The agent then goes on by itself through every instant before it for
which it published ahead: each is the early tick the coordinator would have sent -- nothing
else can happen there (deliveries, if its links delay states past the next step, are its own:
it waits for none), so the counts to take follow from the last ones taken, one more state
per live peer -- and it answers once, at the last, with how many it went through (Done
``free``). An agent that finds it did not publish exactly one state ahead fails at once (its
peers would wait for it for ever): that cannot happen where the coordinator frees.
"""

from __future__ import annotations

import collections
import math
import os
import queue
import threading
import time

from agents.step import Agent, StepStart
from agents.drive.superstep import Runner
from common import keys, messages, roster
from common.io.clock import Interrupted, LockstepClock
from common.io.netem import FaultyTransport
from common.io.transport import LOCKSTEP_PATIENCE_S, ChannelClosed
from common.process_faults import Mailbox

#: Wall seconds a field query may take before the run is declared broken (not a fault of the
#: plan: in virtual time the field service answers at once).
QUERY_TIMEOUT_S = 30.0
#: Wall seconds between asking again a query that found no field service.
QUERY_RETRY_S = 0.2
#: How often (wall s) a blocked wait looks at the stop event.
STOP_POLL_S = 0.5
#: Wall seconds a tick's states may still be on the wire: its peers published them before they
#: answered, so only a link held up delays them, and a link is held up at most its patience.
STATES_WAIT_S = LOCKSTEP_PATIENCE_S


class LockstepError(RuntimeError):
    """The lockstep protocol cannot go on (a reply that never came, a tick out of order)."""


class _Memory:
    """A peer's channel in memory (:meth:`Arrivals.on_sample` fills it): what a process without
    Zenoh channels, or a unit test, hands the arrivals; the API of
    :class:`~common.io.transport.SampleChannel`."""

    _CLOSED = object()

    def __init__(self):
        self._q: queue.SimpleQueue = queue.SimpleQueue()

    def put(self, item: tuple[str, bytes]) -> None:
        self._q.put(item)

    def _item(self, item):
        if item is self._CLOSED:
            self._q.put(item)  # closed for every later call too
            raise ChannelClosed()
        return item

    def try_recv(self):
        try:
            return self._item(self._q.get_nowait())
        except queue.Empty:
            return None

    def recv(self):
        return self._item(self._q.get())

    def close(self) -> None:
        self._q.put(self._CLOSED)


class Arrivals:
    """The peers' states as they come off Zenoh, in order per peer, until a tick takes them.

    It is the ``inner`` transport of the agent's :class:`~common.io.netem.FaultyTransport`, so
    what a tick takes goes through the network layer on the main thread, at the tick's time.
    Each peer's states wait in a channel of their own (:meth:`listen`:
    :meth:`~common.io.transport.ZenohTransport.channel`) until :meth:`take` drains it on the main
    thread: no other thread wakes for a state. While :meth:`take` waits, a watchdog thread ends
    the wait (it closes the channels) on a stop or when ``wait_s`` has passed.

    Whatever comes on a peer's state key is that peer's, counted and taken in order: on a
    secured run only the peer's session can publish there (the ACL binds the key to the peer's
    certificate and session id). The agent then drops and counts what cannot be a state of the
    peer's (:meth:`~agents.step.Agent.on_message`), in its place in the order, so a peer's bad
    message never makes its receivers wait for one of its states, nor take one early. A channel
    holds at most ``capacity`` messages (a peer is never more than a few states ahead of a tick),
    and what is drained is kept cut to a state's size: a flood of large messages on the key holds
    little memory and loses its oldest (docs/security.md).
    ``wait_s``: how long (wall s) :meth:`take` waits for states a tick says were published."""

    def __init__(self, stop: threading.Event, wait_s: float = STATES_WAIT_S):
        self.stop, self.wait_s = stop, wait_s
        self.channels: dict[str, object] = {r: _Memory() for r in roster.AGENTS}
        self.queues: dict[str, collections.deque] = {r: collections.deque() for r in roster.AGENTS}
        self.arrived = {r: 0 for r in roster.AGENTS}
        self.taken = {r: 0 for r in roster.AGENTS}
        self._callbacks: list[tuple[str, object]] = []
        self._lock = threading.Lock()  # the watchdog's view of the wait
        self._waiting_since: float | None = None
        self._ended: str | None = None  # why the watchdog closed the channels: "stop" or "patience"
        self._watchdog: threading.Thread | None = None
        self._done = threading.Event()

    def listen(self, zenoh, keys_by_peer: dict[str, str], capacity: int = 64) -> None:
        """Take each peer's states from a Zenoh channel on its key (``zenoh``: the process's
        :class:`~common.io.transport.ZenohTransport`)."""
        for peer, key in keys_by_peer.items():
            self.channels[peer] = zenoh.channel(key, capacity)

    # -- the Transport side the network layer sees ----------------------------------------
    def subscribe(self, key_expr: str, callback) -> None:
        self._callbacks.append((key_expr, callback))

    def on_sample(self, peer: str, key: str, payload: bytes) -> None:
        """``payload`` came on ``peer``'s state key (a peer whose channel is in memory)."""
        self.channels[peer].put((key, payload))

    def _add(self, peer: str, item: tuple[str, bytes]) -> None:
        key, payload = item
        self.queues[peer].append((key, payload[:messages.STATE_MAX_BYTES + 1]))
        self.arrived[peer] += 1

    def _wait_for_one(self, peer: str, owed: int) -> None:
        """Wait for ``peer``'s next state; the error that ends the wait otherwise."""
        with self._lock:
            if self._ended is None:
                self._waiting_since = time.monotonic()
        if self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, daemon=True, name="arrivals-watchdog")
            self._watchdog.start()
        try:
            item = self.channels[peer].recv()
        except ChannelClosed:
            if self._ended == "patience":
                raise LockstepError(f"the coordinator's tick says {roster.name(peer)} had published {owed} "
                                    f"states; {self.arrived[peer]} came in {self.wait_s:g} s") from None
            raise Interrupted() from None
        finally:
            with self._lock:
                self._waiting_since = None
        self._add(peer, item)

    def _watch(self) -> None:
        """Close every channel on a stop, or once a wait has lasted ``wait_s`` (the watchdog thread)."""
        while not self._done.wait(STOP_POLL_S):
            with self._lock:
                since = self._waiting_since
                if self.stop.is_set():
                    self._ended = "stop"
                elif since is not None and time.monotonic() - since >= self.wait_s:
                    self._ended = "patience"
                if self._ended is not None:
                    for channel in self.channels.values():
                        channel.close()
                    return

    def close(self) -> None:
        """End the watchdog (the channels are undeclared with the process's transport)."""
        self._done.set()

    def take(self, sent: dict) -> None:
        """Hand on, per peer, the states up to count ``sent[peer]`` (waiting, at most
        ``wait_s``, for those still on the wire), in role order.

        Raises
        ------
        LockstepError
            A peer's states the tick counts did not all come within ``wait_s``: the peer
            answered for states it never sent (its receivers would wait for ever).
        Interrupted
            The run was stopped meanwhile.
        """
        for r, n in sorted(sent.items()):
            if r not in self.arrived:
                continue
            channel = self.channels[r]
            try:
                while (item := channel.try_recv()) is not None:
                    self._add(r, item)
            except ChannelClosed:
                pass  # the watchdog has ended the run's waits: the wait below says why
            while self.arrived[r] < n:
                self._wait_for_one(r, n)
        batch = []
        for r in roster.AGENTS:
            for _ in range(max(0, sent.get(r, self.taken[r]) - self.taken[r])):
                batch.append(self.queues[r].popleft())
            self.taken[r] = max(self.taken[r], sent.get(r, self.taken[r]))
        for key, payload in batch:
            for expr, callback in self._callbacks:
                if expr == key:
                    callback(key, payload)


class LockstepAgent:
    """An agent driven by the lockstep coordinator's ticks.

    Parameters
    ----------
    agent : Agent
        The agent; its clock and ``publish`` are taken over here.
    zenoh : ZenohTransport
        The process's transport (:class:`~common.io.transport.ZenohTransport`), without faults:
        the ticks say what to take, and the network layer is applied here.
    layer : LinkLayer
        The run's network layer (:class:`~common.io.netem.LinkLayer`) and process-fault schedule.
    run_id : str
        The run id its keys are spelled with.
    stop : threading.Event
        Set to end the run; every blocked wait then raises :class:`~common.io.clock.Interrupted`.
    """

    def __init__(self, agent: Agent, zenoh, layer, run_id: str, stop: threading.Event):
        self.agent, self.zenoh, self.layer, self.run_id, self.stop = agent, zenoh, layer, run_id, stop
        self.role = agent.role
        self.clock = LockstepClock()
        agent.clock = self.clock
        self.arrivals = Arrivals(stop)
        self.mailbox = Mailbox()  # held while the ticks say this agent is paused
        self.net = FaultyTransport(self.arrivals, self.role, layer, self.clock, deliver=self.mailbox.deliver,
                                   position=agent.position_at)
        for expr in agent.subscriptions():
            self.net.subscribe(expr, agent.on_message)
        self.sent = 0
        self._state_key = keys.state(run_id, self.role)
        agent.publish = self._publish
        self.ticks: queue.SimpleQueue = queue.SimpleQueue()
        self._ahead: list | None = None  # [t, n]: the last n states sent are for time t, sent ahead of it
        self._runs_ahead = agent.mode == "local"
        self._gone: set[str] = set()  # peers crashed (the ticks say so)

    def listen(self) -> None:
        """Subscribe to the peers' states and to the ticks (before the process says it is ready)."""
        self.arrivals.listen(self.zenoh, {p: keys.state(self.run_id, p) for p in roster.AGENTS if p != self.role})
        self.zenoh.subscribe(keys.clock_tick(self.run_id), self._on_tick)
        self.zenoh.declare_publisher(keys.clock_done(self.run_id, self.role))

    def _on_tick(self, _key: str, payload: bytes) -> None:
        try:
            tick = messages.decode(payload)
        except messages.MessageError:
            return  # not a tick: nothing to do with it (the coordinator's are well formed)
        if isinstance(tick, messages.Tick):
            self.ticks.put(tick)

    def _publish(self, key: str, payload: bytes) -> None:
        if key == self._state_key:
            self.sent += 1
        self.zenoh.publish(key, payload)

    @property
    def paused(self) -> bool:
        return self.mailbox.paused

    def _answer(self, op):
        def ask(payload: bytes, _t_arr: float) -> bytes:
            # In virtual time the field service answers whenever it can: a query that finds no
            # field service (its links were down: a process stopped for longer than the links'
            # patience) is asked again until QUERY_TIMEOUT_S of wall time have passed. Retrying
            # changes no result -- the answer is the field at the query's position -- only
            # whether the run can go on.
            t0 = time.monotonic()
            while True:
                remaining = QUERY_TIMEOUT_S - (time.monotonic() - t0)
                reply = self.zenoh.query(op.key, payload, max(remaining, 0.1))
                if reply is not None:
                    return reply
                if self.stop.is_set():
                    raise Interrupted()
                if time.monotonic() - t0 >= QUERY_TIMEOUT_S:
                    raise LockstepError(f"no answer from the field service to a query for {QUERY_TIMEOUT_S:.0f} s "
                                        "(is it running, and linked to this agent?)")
                self.stop.wait(QUERY_RETRY_S)

        return self.layer.answer(self.role, op.payload, self.clock.now(), op.deadline, ask)

    def _next_tick(self) -> messages.Tick:
        while True:
            try:
                return self.ticks.get(timeout=STOP_POLL_S)
            except queue.Empty:
                if self.stop.is_set():
                    raise Interrupted() from None

    def _run_ahead(self, runner: Runner) -> None:
        """Publish the next step's state now if that cannot change what it is (module docstring)."""
        op, now = runner.op, self.clock.now()
        if not (self._runs_ahead and type(op) is StepStart and op.t > now):
            return
        if self.layer.schedule.next_start(now) <= op.t:
            return  # a crash or pause in between: the step runs in its time
        sent = self.sent
        with self.clock.showing(op.t):  # what the agent reads meanwhile (its state's stamp) is the step's time
            runner.run_ahead()
        self._ahead = [op.t, self.sent - sent]

    def _instant(self, runner: Runner, early: dict | None) -> None:
        """Run the agent at the clock's instant, its deliveries taken (the body of a tick)."""
        now = self.clock.now()
        if self._ahead is not None and self._ahead[0] <= now:
            self._ahead = None  # what was sent ahead is for now: taken as published now
        if not self.paused and not runner.finished:
            runner.run(now)
        if early is not None:  # where the superstep that published them would have ended
            self.arrivals.take({r: n for r, n in early.items() if r != self.role})
            if not self.paused and not runner.finished:
                runner.run(now)
        if not self.paused and not runner.finished:
            self._run_ahead(runner)

    def _run_free(self, runner: Runner, until: float) -> int:
        """Go on through the instants before ``until`` on our own (module docstring); how many.

        Each is the early tick the coordinator would have sent: every live peer has published
        one state ahead for it, as this agent has; the counts follow from the last ones taken."""
        n = 0
        while self._ahead is not None and self._ahead[0] < until and not runner.finished:
            t, count = self._ahead
            if count != 1 or self.paused:  # cannot happen in a window the coordinator frees
                raise LockstepError(f"running free at t={t:g} s: {count} states published ahead "
                                    f"({'paused' if self.paused else 'not one'}), the peers wait for one")
            self.clock.run_events(t)
            self.clock.advance_to(t)
            self._instant(runner, {r: self.arrivals.taken[r] + 1 for r in roster.AGENTS
                                   if r != self.role and r not in self._gone})
            n += 1
        return n

    def run(self) -> None:
        """Supersteps until the final tick; raises :class:`~common.io.clock.Interrupted` on stop."""
        try:
            self._supersteps()
        finally:
            self.arrivals.close()

    def _supersteps(self) -> None:
        runner = Runner(self.agent, self._answer)
        epoch = 0
        while True:
            tick = self._next_tick()
            if tick.seq <= epoch:
                continue  # a repeat: already answered
            if tick.seq != epoch + 1:
                raise LockstepError(f"tick {tick.seq} after tick {epoch}: the coordinator skipped one")
            epoch = tick.seq
            if self.role in tick.crashed:
                os._exit(137)  # started by hand, it crashes itself (the launcher's children are SIGKILLed)
            # what came before the tick's instant first (deliveries wake no one: they may be due
            # since the last tick), then the notices at it, then what is due at it
            self.clock.run_events(tick.stamp, inclusive=False)
            self.clock.advance_to(tick.stamp)
            for r in tick.crashed:
                if roster.is_agent(r):
                    self._gone.add(r)
                    self.agent.peer_gone(r)
            for r, until in tick.paused:
                if r == self.role and self.mailbox.pause():
                    self.clock.at(until, self.mailbox.resume)
            self.clock.run_events(tick.stamp)
            self.clock.advance_to(tick.stamp)
            self.arrivals.take({r: n for r, n in tick.sent.items() if r != self.role})
            if tick.final:
                return
            self._instant(runner, tick.early)
            free = self._run_free(runner, tick.free_until) if tick.free_until is not None else 0
            now = self.clock.now()
            active = not (self.paused or runner.finished)
            wake = min(runner.wake_time(now) if active else math.inf,
                       self.clock.next_wake([self.role] if active and runner.waiting else []))
            done = messages.Done(self.role, epoch, now, self.sent, None if math.isinf(wake) else wake,
                                 runner.finished, self._ahead, free)
            self.zenoh.publish(keys.clock_done(self.run_id, self.role), messages.encode(done))
