"""The one network layer: where the scenario's link faults are applied, in every world.

:class:`LinkLayer` holds a run's link decisions (:mod:`common.faults`, pure functions of seed,
link, sequence number and send time; the radio's, of seed, link, sequence number, the two robots'
positions and the message's size: :mod:`common.radio`) and the one switch for *who* applies them:

- ``"app"`` -- the application: receivers delay, drop and duplicate what they take off the
  transport (this module);
- ``"packet"`` -- the network underneath (a packet-level emulator between network
  namespaces): this layer then applies nothing, so a fault is never applied twice.

:class:`FaultyTransport` wraps any :class:`~common.io.transport.Transport` of one role and a
:class:`~common.io.clock.Clock`: what it receives is delivered through the layer's decisions
on that clock (virtual in-process, wall in a process), its field queries follow the one rule of
both worlds (:meth:`LinkLayer.query_arrival`, :meth:`LinkLayer.reply_arrival`), and the field
service's queryable applies the query links' faults where the queries arrive. Process faults
(crash, pause) are not links: they have their own schedule (:mod:`common.process_faults`),
which the field query's rule here reads for the field service's pauses and crash.
"""

from __future__ import annotations

import threading
from typing import Callable

from common import messages
from common.faults import FaultPlan, LinkFaults, Links
from common.process_faults import ProcessSchedule
from common.radio import Radio, RadioLinks
from common.roster import FIELD, LINK_ENDS

APPLIERS = ("app", "packet")

Deliver = Callable[[Callable[[str, bytes], None], str, bytes], None]


def _call(callback, key: str, payload: bytes) -> None:
    callback(key, payload)


class LinkLayer:
    """The link faults of one run (``plan`` with ``seed``; ``radio``: the scenario's
    ``[network.radio]``, on the links between agents), applied by ``applies``."""

    def __init__(self, plan: FaultPlan, seed: int, applies: str = "app", radio: Radio | None = None):
        if applies not in APPLIERS:
            raise ValueError(f"link faults are applied by one of {APPLIERS}, got {applies!r}")
        self.plan, self.applies = plan, applies
        self.schedule = ProcessSchedule(plan)  # the process faults, whoever applies the link faults
        self._links = Links(plan, seed) if applies == "app" else None
        self.radio = RadioLinks(radio, seed) if radio is not None and applies == "app" else None
        self._touched: dict[str, bool] = {}  # touches_queries, by agent (the plan is fixed)

    def link(self, src: str, dst: str) -> LinkFaults | None:
        """The faults this layer applies on ``src -> dst`` (``None``: it passes messages as they are)."""
        return self._links.get(src, dst) if self._links is not None else None

    def faulted(self, src: str, dst: str) -> bool:
        """Whether this layer may delay, drop or duplicate what goes ``src -> dst``."""
        return self.link(src, dst) is not None or (self.radio is not None and self.radio.covers(src, dst))

    def fates(self, src: str, dst: str, seq: int, t_send: float) -> list[float]:
        """Delays (simulated s) of the copies of message ``seq`` sent at ``t_send`` that arrive."""
        link = self.link(src, dst)
        return [0.0] if link is None else link.decide(seq, t_send)

    def radio_lost(self, src: str, dst: str, seq: int, payload: bytes, receiver_at) -> bool:
        """Whether the radio loses message ``seq`` (``payload``) from ``src`` to ``dst``: decided
        from where the two robots were at the state's step -- the sender's position in it, the
        receiver's ``receiver_at(stamp)`` (its own then) -- and the message's size. Only states
        cross a radio link; anything else is passed on, to be counted and dropped by the receiver."""
        if (self.radio is None or receiver_at is None or not self.radio.covers(src, dst)
                or len(payload) > messages.STATE_MAX_BYTES):
            return False
        try:
            msg = messages.decode(payload)
        except messages.MessageError:
            return False
        if not isinstance(msg, messages.State):
            return False
        return self.radio.lost(src, dst, seq, msg.position, receiver_at(msg.stamp), len(payload))

    # -- the field query's rule, the same in both worlds -------------------------------------
    def touches_queries(self, agent: str) -> bool:
        """Whether anything can delay or lose agent ``agent``'s field queries or their replies."""
        touched = self._touched.get(agent)
        if touched is None:
            touched = self._touched[agent] = (self.link(agent, FIELD) is not None or self.link(FIELD, agent) is not None
                                              or self.schedule.concerns(FIELD))
        return touched

    def query_arrival(self, agent: str, seq: int, t_send: float, now: float) -> float | None:
        """Simulated time agent ``agent``'s query ``seq`` (sent at ``t_send``, handled from ``now``)
        is taken by the field service: after the query link's delay and any pause of the service;
        ``None`` if it is lost, or the service has crashed by then."""
        delays = self.fates(agent, FIELD, seq, t_send)
        if not delays:
            return None
        return self.schedule.taken_at(FIELD, now + min(delays))

    def reply_delay(self, agent: str, seq: int, t_send: float) -> float | None:
        """Delay (simulated s) of the field's reply ``seq`` to ``agent``, sent at ``t_send``; ``None`` if lost."""
        delays = self.fates(FIELD, agent, seq, t_send)
        return min(delays) if delays else None

    def answer(self, agent: str, payload: bytes, now: float, deadline: float,
               ask: Callable[[bytes, float], bytes | None]) -> tuple[float, bytes | None]:
        """``(t, reply)`` for a query agent ``agent`` issues at ``now`` in virtual time: when the
        reply is in hand, or ``(deadline, None)`` when it gives up.

        The rule of both worlds: a reply counts if the injected delays (both links, a pause of
        the field service) end by the step's deadline -- for a query issued after its deadline
        (an agent catching up), only a reply without injected delay counts.

        Parameters
        ----------
        agent : str
            The querying agent's role.
        payload : bytes
            The encoded :class:`~common.messages.FieldQuery`.
        now : float
            Simulated time the query is issued, s.
        deadline : float
            Simulated time after which the reply cannot count, s.
        ask : callable
            ``ask(payload, t_arr) -> reply or None``: the field service answering, having taken
            the query at simulated time ``t_arr``.
        """
        deadline = max(deadline, now)
        if not self.touches_queries(agent):  # the rule below, where nothing can delay or lose
            reply = ask(payload, now)
            return (now, reply) if reply is not None else (deadline, None)
        t_arr = self.query_arrival(agent, messages.peek(payload)[1], now, now)
        if t_arr is None:
            return deadline, None
        reply = ask(payload, t_arr)
        if reply is None:
            return deadline, None
        back = self.reply_delay(agent, messages.peek(reply)[1], t_arr)
        if back is None or t_arr + back > deadline + 1e-12:
            return deadline, None
        return t_arr + back, reply

    def faults_into(self, dst: str) -> bool:
        """Whether this layer applies a fault on any link into ``dst``."""
        return any(self.faulted(src, dst) for src in LINK_ENDS if src != dst)


class FaultyTransport:
    """Role ``role``'s view of the network: ``inner`` with the layer's link faults applied on ``clock``.

    Parameters
    ----------
    inner : Transport
        The transport underneath (in memory, Zenoh, or the lockstep agent's arrivals).
    role : str
        The role whose receiving ends of the links are faulted here.
    layer : LinkLayer
        The run's link decisions and who applies them.
    clock : Clock, optional
        The run's clock the delays are waited on. May be set later (a process only has its run
        clock once the start message has come); until then messages pass unfaulted and are
        counted in :attr:`unfaulted`.
    deliver : callable, optional
        ``deliver(callback, key, payload)`` hands a message that survived the link to its
        receiver (by default it calls ``callback``; the in-process world holds messages for a
        paused or crashed receiver).
    stop : threading.Event, optional
        Ends the waits of :meth:`query`.
    position : callable, optional
        ``position(t)``: where this role's robot was at simulated time ``t`` (an agent's
        :meth:`~agents.step.Agent.position_at`): the receiving end of its radio links. May be set
        later; until then the radio loses nothing.
    """

    def __init__(self, inner, role: str, layer: LinkLayer, clock=None, deliver: Deliver | None = None,
                 stop: threading.Event | None = None, position=None):
        self.inner, self.role, self.layer, self.clock = inner, role, layer, clock
        self.deliver = deliver or _call
        self.stop = stop
        self.position = position
        self.unfaulted = 0

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, payload)

    def declare_publisher(self, key: str) -> None:
        declare = getattr(self.inner, "declare_publisher", None)
        if declare is not None:
            declare(key)

    def subscribe(self, key_expr: str, callback) -> None:
        if not self.layer.faults_into(self.role):  # the fault-free default: no peek per message
            self.inner.subscribe(key_expr, lambda key, payload: self.deliver(callback, key, payload))
            return

        def on_message(key: str, payload: bytes) -> None:
            sender, seq, wall = messages.peek(payload)
            clock = self.clock
            if not sender or not self.layer.faulted(sender, self.role):
                self.deliver(callback, key, payload)
                return
            if clock is None:
                self.unfaulted += 1
                self.deliver(callback, key, payload)
                return
            now, t_send = clock.now(), clock.sim_of_wall(wall)
            if self.layer.radio_lost(sender, self.role, seq, payload, self.position):
                return
            for delay in self.layer.fates(sender, self.role, seq, t_send):
                if delay == 0.0:
                    self.deliver(callback, key, payload)
                else:
                    clock.deliver_at(now + delay, self.role, self.deliver, callback, key, payload)

        self.inner.subscribe(key_expr, on_message)

    # -- the field service's side: the query links' faults where the queries arrive ------------
    def serve(self, key: str, handler, lost_after_s: float = 0.0) -> None:
        """Answer queries on ``key`` with ``handler``, each after its query link's delay; a lost
        query is ended without a reply ``lost_after_s`` simulated seconds later (the querier has
        given up by then)."""
        if not self.layer.faults_into(self.role):
            self.inner.serve(key, handler)
            return

        def on_query(payload: bytes, respond) -> None:
            sender, seq, wall = messages.peek(payload)
            clock = self.clock
            if not sender or self.layer.link(sender, self.role) is None or clock is None:
                self.unfaulted += int(clock is None and bool(sender))
                respond(handler(payload))
                return
            now = clock.now()
            delays = self.layer.fates(sender, self.role, seq, clock.sim_of_wall(wall))
            if not delays:
                clock.at(now + lost_after_s, respond, None)
            elif min(delays) == 0.0:
                respond(handler(payload))
            else:
                clock.at(now + min(delays), lambda: respond(handler(payload)))

        self.inner.serve_deferred(key, on_query)

    # -- an agent's side -----------------------------------------------------------------------
    def query(self, key: str, payload: bytes, timeout: float, deadline: float | None = None) -> bytes | None:
        """The field query under the layer's faults (``deadline``: simulated time after which the
        reply cannot count; ``timeout``: wall seconds to wait for the real reply).

        The rule of both worlds (:meth:`LinkLayer.query_arrival`): the reply counts if the
        injected delays -- query link, a pause of the field service, reply link -- end by the
        deadline (for a late agent: only without injected delay). The field service applies the
        query link's delay (a pause is a real SIGSTOP); the same decisions, made here, tell the
        agent when the reply would count, so it never waits for one that cannot."""
        clock = self.clock
        if deadline is None or clock is None or not self.layer.touches_queries(self.role):
            return self.inner.query(key, payload, timeout)
        now = clock.now()
        budget = max(deadline - now, 0.0)  # simulated seconds of injected delay allowed

        def give_up():  # the agent waits in vain until its deadline, as in-process
            clock.wait(None, max(deadline, now), self.stop)
            return None

        _me, qseq, qwall = messages.peek(payload)
        t_arr = self.layer.query_arrival(self.role, qseq, clock.sim_of_wall(qwall), now)
        if t_arr is None:
            return give_up()  # lost on the way, or the service is gone by then
        if t_arr - now > budget + 1e-9:
            # the field service still takes and answers it (its reply numbers advance, as
            # in-process), but the answer cannot count: do not wait for it
            threading.Thread(target=self.inner.query, args=(key, payload, timeout), daemon=True).start()
            return give_up()
        reply = self.inner.query(key, payload, timeout)
        if reply is None:
            return give_up()
        _sender, rseq, rwall = messages.peek(reply)
        back = self.layer.reply_delay(self.role, rseq, clock.sim_of_wall(rwall))
        if back is None or t_arr - now + back > budget + 1e-9:
            return give_up()
        if back > 0:
            clock.wait(None, clock.now() + back, self.stop)
        return reply
