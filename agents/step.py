r"""One agent's step logic, written once for every world.

An :class:`Agent` is a generator of *operations* (:class:`SleepUntil`, :class:`Query`,
:class:`WaitFor`) that a driver carries out: :func:`agents.drive.wall.drive` with a wall clock and
Zenoh, or the in-process scheduler of :mod:`agents.inproc` with a virtual clock and in-memory
delivery. Messages reach the agent through :meth:`Agent.on_message`. The agent never reads a
clock, a socket or a random generator itself.

Step semantics (docs/step-semantics.md), for step ``k`` at :math:`t_k = k\,dt`:

1. measure at :math:`x_i(k)` (field query, issued as soon as :math:`x_i(k)` is known);
2. publish the step-``k`` state (in ``leader`` mode the leader publishes after step 4, with g);
3. wait until the step-``k`` states it needs are held, or the deadline :math:`t_{k+1}` passes;
4. compute g (eq. g) and :math:`v_i` (eq. vi) from the newest states held;
5. :math:`x_i(k+1) = x_i(k) + dt\, v_i(k)`.

With every state on time this is exactly the forward-Euler discretisation of the ideal closed
loop. What it does when data is missing is a policy, documented on :meth:`Agent.run`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Generator

import math

import numpy as np

from agents.stats import AgentStats
from common import keys, messages, roster
from common.law import (THROTTLE_FREE_STEPS, SingularFormationError, capped, gradient_estimate_3, sine_of,
                        throttle_budget, throttle_cap, tracking_velocity, velocity_of)
from common.scenario import Scenario

#: Steps of each peer's states an agent keeps.
HISTORY_STEPS = 64
#: Metres beyond the farthest field centre or start position from the source where a state is
#: implausible (no robot of the scenario gets there; a forged 1e300 m does).
REACH_M = 10_000.0
#: Steps between an agent's receive reports (at dt = 0.1 s: one every 5 simulated seconds).
REPORT_EVERY_STEPS = 50


@dataclass(frozen=True)
class SleepUntil:
    """Resume at simulated time ``t``."""

    t: float


@dataclass(frozen=True)
class StepStart(SleepUntil):
    """Resume at step time ``t`` and publish the step's state. What the agent does from here to
    the :class:`Published` that follows depends on its own position, measurement and velocity
    only -- nothing delivered meanwhile changes it -- so a process on the lockstep clock may do
    it ahead of ``t`` (:mod:`agents.drive.lockstep`). Every other driver treats it as a SleepUntil."""


@dataclass(frozen=True)
class Published(SleepUntil):
    """The step's publication at ``t`` is done; the agent goes on at the same instant (every
    driver passes it at once: its ``t`` is now)."""


@dataclass(frozen=True)
class Query:
    """Send ``payload`` to the queryable ``key``; resume with the reply bytes or ``None``.

    ``deadline`` is the simulated time after which no reply is useful."""

    key: str
    payload: bytes
    deadline: float


@dataclass(frozen=True)
class WaitFor:
    """Resume with ``True`` once ``ready()`` holds, or ``False`` at simulated time ``deadline``."""

    ready: Callable[[], bool]
    deadline: float


Operation = SleepUntil | Query | WaitFor


class Agent:
    """Agent ``role`` of ``scenario`` in run ``run_id``.

    Parameters
    ----------
    role : str
        ``"0"`` (the leader), ``"1"`` or ``"2"`` (:mod:`common.roster`); ``ValueError`` for
        any other role.
    scenario : Scenario
        The run's scenario: initial position, formation, gains, ``dt``, duration and the
        ``[network]`` policy (estimator, staleness, compensation, gate).
    run_id : str
        The run id its keys are spelled with.
    publish : callable or None
        ``publish(key, payload)`` sends on the bus (a :class:`~common.io.transport.Transport`'s
        ``publish``); a driver may set it later.
    clock : Clock, optional
        Gives simulated time (to count late steps and stamp receive reports) and the ``wall``
        stamp of outgoing messages (:class:`~common.io.clock.Clock`). Settable later: the
        distributed agent only has one once the start time is known.
    """

    def __init__(self, role: str, scenario: Scenario, run_id: str,
                 publish: Callable[[str, bytes], None] | None, clock=None):
        self.id = agent_id = roster.index(role)  # raises ValueError for a role that is no agent
        self.role = role
        self.publish = publish
        self.scenario = scenario
        self.run_id = run_id
        self.mode = scenario.gradient_mode
        self.dt = scenario.run.dt
        self.n_steps = int(round(scenario.run.duration / self.dt))
        self.position = np.array(scenario.initial[agent_id], dtype=float)
        #: row k: where the robot is from t_k until its move of step k, for every step it has
        #: reached (0 .. _reached); a row is written before _reached names it and never again,
        #: so a receiving thread on the wall clock reads only finished rows
        self._xy = np.full((self.n_steps + 2, 2), np.nan)
        self._xy[0] = self.position
        self._reached = 0
        # Per sender, the states held by step (a bounded window): a fast peer's step k+1 must
        # not leak into our step k, and time-aligned estimators need the history.
        self.history: dict[int, dict[int, messages.State]] = {j: {} for j in range(len(roster.AGENTS))}
        self.estimator = scenario.estimator
        self.staleness = scenario.staleness
        self.min_sine = scenario.min_sine
        self.throttle = scenario.compensation == "throttle"
        self.predict = scenario.compensation in ("predict", "throttle")
        # throttle (common.law): the leader's path and the finite caps it applied, by step; a
        # follower's planned aim p(k), the stamp of the leader state it is based on (its state's
        # leader_stamp), the paper's feed-forward of its last step, whether it left the paper's law
        self._path = np.zeros((self.n_steps + 1, 2)) if self.throttle and agent_id == 0 else None
        self.speed_caps: dict[int, float] = {}
        self._budget = throttle_budget(scenario.formation) if self.throttle else None
        self._plan: tuple[float, float] | None = None
        self._plan_base: float | None = None
        self._paper_ff: tuple[float, float] | None = None
        self.tracking = False
        #: the velocity of our last move (sent with our next state; None before the first)
        self.last_velocity: tuple[float, float] | None = None
        # steps kept per peer: enough for the aligned estimator to look back `staleness` s
        self.window = max(HISTORY_STEPS, int(math.ceil(self.staleness / self.dt)) + 2)
        # where no robot of this scenario can be: farther from the source than every field
        # centre and start position by REACH_M (a state there is implausible, not data)
        far = max(float(np.linalg.norm(p - scenario.source))
                  for p in [*scenario.initial, *(np.asarray(t.center) for t in scenario.field.terms)])
        self.reach_m = far + REACH_M
        self.gone: set[int] = set()  # peers whose liveliness ended (crashed, or cut off)
        self._newest: dict[int, int] = {}  # per peer: the newest step held
        self._formation = tuple((float(r[0]), float(r[1])) for r in scenario.formation)
        self.stats = AgentStats()
        self.trajectory: list[tuple[int, float, float]] = []  # (step, x, y) at each measurement
        self.clock = clock
        self._query_seq = 0
        self._report_seq = 0
        self._received: list[messages.ReceivedRow] = []  # not yet published
        self._steps: list[messages.StepRow] = []  # not yet published
        self.errors: list[str] = []

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else 0.0

    def _wall(self) -> float:
        return self.clock.wall() if self.clock is not None else 0.0

    def _sim_of_wall(self, wall: float) -> float:
        return self.clock.sim_of_wall(wall) if self.clock is not None else 0.0

    # -- inputs ----------------------------------------------------------------------------
    def subscriptions(self) -> list[str]:
        """Key expressions this agent listens to: the other agents' states."""
        return [keys.state(self.run_id, j) for j in roster.AGENTS if j != self.role]

    def on_message(self, key: str, payload: bytes, recv_wall: float = 0.0) -> None:
        """Take a state from the bus: decode, validate, keep the newest per sender."""
        try:
            msg = keys.state_on(self.run_id, key, payload)
        except messages.MessageError as err:
            self.stats.bad_messages += 1
            if len(self.errors) < 20:
                self.errors.append(f"dropped message on {key}: {err}")
            return
        if msg.sender == self.role:
            return  # our own publication echoed back
        why = self._implausible(msg)
        if why:
            self.stats.implausible += 1
            if len(self.errors) < 20:
                self.errors.append(f"implausible state from {roster.name(msg.sender)} dropped: {why}")
            return
        j = roster.index(msg.sender)
        self.stats.received += 1
        if recv_wall and msg.wall:
            self.stats.latencies_s.append(recv_wall - msg.wall)
        recv_s = self._sim_of_wall(recv_wall) if recv_wall else self._now()
        self._received.append(messages.ReceivedRow(msg.sender, msg.seq, self._sim_of_wall(msg.wall), recv_s))
        self._hold(j, msg)

    def _implausible(self, msg: messages.State) -> str | None:
        """Why a well-formed state cannot be a peer's (``None``: plausible)."""
        if msg.step > self.n_steps:
            return f"step {msg.step} beyond the run's last ({self.n_steps})"
        dist = math.hypot(msg.position[0] - self.scenario.source[0], msg.position[1] - self.scenario.source[1])
        if not dist <= self.reach_m:
            return f"position {msg.position} is {dist:.3g} m from the source (reach {self.reach_m:.3g} m)"
        if msg.velocity is not None and not math.hypot(*msg.velocity) * self.dt <= self.reach_m:
            return f"velocity {msg.velocity} moves it beyond reach ({self.reach_m:.3g} m) in one step"
        return None

    def _hold(self, j: int, msg: messages.State) -> None:
        hist = self.history[j]
        old = hist.get(msg.step)
        if old is not None and (old.position != msg.position or old.measurement != msg.measurement
                                or (old.gradient is not None and old.gradient != msg.gradient)
                                or old.velocity != msg.velocity):
            self.stats.conflicts += 1  # never silently preferred to the first
            if len(self.errors) < 20:
                self.errors.append(f"conflicting states from {roster.name(msg.sender)} for step {msg.step}: "
                                   "the first kept")
            return
        if old is None or (old.gradient is None and msg.gradient is not None):
            hist[msg.step] = msg
            if msg.step > self._newest.get(j, -1):
                self._newest[j] = msg.step
        if len(hist) > self.window + 32:  # prune in batches: drop what is older than the window
            newest = max(hist)
            for step in [s for s in hist if s < newest - self.window]:
                del hist[step]

    def peer_gone(self, role: str) -> bool:
        """Agent ``role``'s liveliness ended: stop waiting for it and stop using its data.
        Returns whether that is a failure.

        From the last step but one on, a peer's token going is a peer that finished, not one
        that failed (agents finish a few milliseconds apart): ignored, ``False``."""
        if self._now() >= (self.n_steps - 1) * self.dt - 1e-9 or role == self.role:
            return False
        j = roster.index(role)
        if j not in self.gone:
            self.gone.add(j)
            self.stats.peers_gone += 1
            if len(self.errors) < 20:
                self.errors.append(f"{roster.name(role)} gone at t={self._now():.1f} s")
        return True

    def peer_back(self, role: str) -> None:
        self.gone.discard(roster.index(role))

    def state_at(self, j: int, k: int) -> messages.State | None:
        """Agent ``j``'s state for our step ``k``: its step-``k`` state if held, else the newest
        older one, else (a peer running ahead of a late agent) the oldest newer one; ``None``
        only if nothing at all is held from ``j``."""
        hist = self.history[j]
        if k in hist:
            return hist[k]
        newest = self._newest.get(j)
        if newest is not None and newest <= k:  # the usual case under delay: all held are older
            return hist[newest]
        older = [s for s in hist if s <= k]
        if older:
            return hist[max(older)]
        return hist[min(hist)] if hist else None

    def position_at(self, t: float) -> tuple[float, float]:
        """Where this robot was at simulated time ``t``: x_i(k) from t_k on (k = floor(t / dt)),
        or, for a step it has not reached (paused, behind), where it is now."""
        k = min(max(int(math.floor(t / self.dt + 1e-9)), 0), self._reached)
        return float(self._xy[k, 0]), float(self._xy[k, 1])

    # -- what a step needs -----------------------------------------------------------------
    def needed(self) -> tuple[int, ...]:
        """Indices of the agents whose step states this one needs (:func:`common.roster.needs`)."""
        return tuple(roster.index(r) for r in roster.needs(self.role, self.mode))

    def _waits_for(self, k: int) -> list[int]:
        """Peers worth waiting for at step ``k``: needed, not gone, and on time last step (a
        peer behind -- delayed, partitioned, paused -- is not waited for; its newest state is
        used)."""
        return [j for j in self.needed() if j not in self.gone and (k == 0 or (k - 1) in self.history[j])]

    def _have_step(self, k: int, peers: list[int]) -> bool:
        for j in peers:
            s = self.history[j].get(k)
            if s is None or (self.mode == "leader" and j == 0 and s.gradient is None):
                return False
        return True

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> Generator[Operation, object, None]:
        """The agent's life: steps ``0 .. N`` (``N = duration/dt``); the last only measures and publishes.

        Policy when data is missing (docs/step-semantics.md, *Agents under faults*): a step waits for the
        step-``k`` states of the peers that were on time at step ``k - 1`` until the deadline
        (``wait_timeouts``), then uses what is usable (:meth:`_velocity`); a failed field query
        leaves the step unpublished, and g is formed from the last whole samples held
        (``field_failures``).
        """
        # The field is static, so x_i(k) is measured as soon as it is known -- right after the
        # move of step k-1 -- and the reply is in hand at t_k: the query's round trip is taken
        # off the step's critical path. The sample is still the one at x_i(k).
        yield SleepUntil(0.0)  # a distributed agent is started ahead of t = 0: measure from t = 0 on
        measurement = yield from self._measure(0, self.dt)
        for k in range(self.n_steps + 1):
            t_k = k * self.dt
            yield StepStart(t_k) if k < self.n_steps else SleepUntil(t_k)
            deadline = t_k + self.dt
            own = None
            if measurement is not None:
                own = messages.State(self.role, k, k, t_k, (float(self.position[0]), float(self.position[1])),
                                     measurement, None, self._wall(), self.last_velocity, self._plan_base)
                self._hold(self.id, own)
                self.trajectory.append((k, own.position[0], own.position[1]))
                if not (self.mode == "leader" and self.id == 0):
                    self._publish(own)
            if k == self.n_steps:
                if own is not None and self.mode == "leader" and self.id == 0:
                    self._publish(own)
                self._steps.append(messages.StepRow(k, float(self.position[0]), float(self.position[1]), None, None,
                                                    None, int(own is not None), self._query_seq))
                self.flush_report(t_k)
                break
            # run ahead of t_k (agents.drive.lockstep) stops here: whom to wait for depends on which
            # step-(k-1) states came before t_k
            yield Published(t_k)
            peers = self._waits_for(k)
            on_time = yield WaitFor(lambda k=k, peers=peers: self._have_step(k, peers), deadline)
            if not on_time:
                self.stats.wait_timeouts += 1
            velocity, gradient, age = self._velocity(k)
            self._steps.append(messages.StepRow(k, float(self.position[0]), float(self.position[1]),
                                                None if gradient is None else float(gradient[0]),
                                                None if gradient is None else float(gradient[1]), age,
                                                int(own is not None), self._query_seq))
            if self.mode == "leader" and self.id == 0 and own is not None:
                g = None if gradient is None else (float(gradient[0]), float(gradient[1]))
                self._publish(messages.State(self.role, k, k, t_k, own.position, own.measurement, g, self._wall(),
                                             own.velocity, own.leader_stamp))
            self.position = self.position + self.dt * velocity
            self._xy[k + 1] = self.position
            self._reached = k + 1
            self.last_velocity = (float(velocity[0]), float(velocity[1]))
            self.stats.steps += 1
            late = self._now() > deadline + 1e-9
            measurement = yield from self._measure(k + 1, deadline + self.dt)
            if (late or not on_time) and len(self.stats.first_misses) < 10:
                self.stats.first_misses.append([k, round(self._now() - deadline, 4), bool(on_time)])
            self.stats.late_steps += int(late)
            self.stats.deadline_misses += int(late or not on_time)
            if len(self._steps) >= REPORT_EVERY_STEPS:
                self.flush_report(t_k)

    def flush_report(self, stamp: float) -> None:
        """Publish what was received and done since the last report (nothing if nothing new)."""
        if not (self._received or self._steps):
            return
        self._report_seq += 1
        self.stats.reports += 1
        self.stats.step_rows += len(self._steps)
        report = messages.Report(self.role, self._report_seq, stamp, self._received, self._steps)
        self._received, self._steps = [], []
        self.publish(keys.report(self.run_id, self.role), messages.encode(report))

    def _measure(self, k: int, deadline: float):
        """Query the field at the current position (for step ``k``); the value, or ``None``."""
        self._query_seq += 1
        query = messages.FieldQuery(self.role, self._query_seq, k * self.dt,
                                    (float(self.position[0]), float(self.position[1])), self._wall())
        reply = yield Query(keys.field_sample(self.run_id), messages.encode(query), deadline)
        return self._measurement(reply)

    def _publish(self, state: messages.State) -> None:
        self.stats.states_published += 1
        self.publish(keys.state(self.run_id, self.role), messages.encode(state))

    def _measurement(self, reply: bytes | None) -> float | None:
        if reply is None:
            self.stats.field_failures += 1
            return None
        try:
            sample = messages.decode(reply)
            if not isinstance(sample, messages.FieldSample):
                raise messages.MessageError("expected a field sample")
        except messages.MessageError as err:
            self.stats.field_failures += 1
            if len(self.errors) < 20:
                self.errors.append(f"field query failed: {err}")
            return None
        self._received.append(messages.ReceivedRow(roster.FIELD, sample.seq, self._sim_of_wall(sample.wall), self._now()))
        return sample.value

    def _fresh(self, j: int, k: int) -> messages.State | None:
        """Peer ``j``'s state for step ``k`` (:meth:`state_at`) if usable: not gone, and at most
        ``staleness`` simulated seconds older than step ``k``."""
        if j in self.gone:
            return None
        st = self.state_at(j, k)
        return st if st is not None and k * self.dt - st.stamp <= self.staleness + 1e-9 else None

    def _aim(self, leader: messages.State, k: int) -> tuple[float, float]:
        """Where a follower takes the leader to be at step ``k``: the position of ``leader`` (a
        state of step ``k`` or older), or with ``[network] compensation = "predict"`` that
        position carried forward over its age ``a``: ``x0(t_s) + v0 a``, the same on time.

        ``v0`` is the leader's mean velocity over the ``a`` seconds before ``t_s``, from the
        states held (:meth:`_trend`); where none is held that far back (early on, after a loss
        gap), the velocity the leader sent (that of its last move). Not the instantaneous velocity:
        times ``a`` it amplifies every jump of the leader's g by ``a``, whereas the mean velocity
        is the displacement over the same span, as smooth as the motion itself."""
        if not self.predict:
            return leader.position
        age = k * self.dt - leader.stamp
        if age <= 0.0:
            return leader.position
        v = self._trend(leader, age) or leader.velocity
        if v is None:
            return leader.position
        return (leader.position[0] + v[0] * age, leader.position[1] + v[1] * age)

    def _trend(self, leader: messages.State, span: float) -> tuple[float, float] | None:
        """The leader's mean velocity over about ``span`` s before ``leader``: its displacement
        from the newest held state at least ``span`` older (looking back at most ``2 span``)."""
        hist, n = self.history[0], max(1, int(round(span / self.dt)))
        for m in range(leader.step - n, max(leader.step - 2 * n, -1), -1):
            old = hist.get(m)
            if old is not None and leader.stamp > old.stamp:
                dt = leader.stamp - old.stamp
                return ((leader.position[0] - old.position[0]) / dt, (leader.position[1] - old.position[1]) / dt)
        return None

    def _estimate(self, k: int) -> tuple[dict | None, float | None]:
        """The three samples g is formed from, per the estimator, and their age; ``(None, None)``
        when there are not three usable ones.

        ``latest``: each agent's newest usable sample (our own: the newest whole one, i.e. with
        its measurement). ``aligned``: the samples of the newest step ``m <= k`` for which all
        three are held (our own from our history), so the triangle in R is one instant's."""
        if self.estimator == "latest":
            held = {j: (self.state_at(j, k) if j == self.id else self._fresh(j, k)) for j in self.history}
            if any(v is None for v in held.values()):
                return None, None
            return held, max(k * self.dt - held[j].stamp for j in self.history if j != self.id)
        if self.gone:
            return None, None
        h = self.history
        oldest = k - int(self.staleness / self.dt + 1e-9)
        for m in range(k, max(oldest, min(h[0], default=k), min(h[1], default=k), min(h[2], default=k)) - 1, -1):
            if m in h[0] and m in h[1] and m in h[2]:
                return {j: h[j][m] for j in h}, (k - m) * self.dt
        return None, None

    def _velocity(self, k: int) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """``(v_i, g, age)`` for step ``k`` (:meth:`_law`); with ``throttle`` (common.law), the leader's
        speed capped, and a follower's the paper's law only while every step so far had the step's
        states it needs and the leader's moves were those it fed forward, else, from then on,
        :func:`~common.law.tracking_velocity` onto the leader predicted (:meth:`_predicted`)."""
        if not self.throttle:
            return self._law(k)
        v, g, age = self._law(k)
        if self.id == 0:
            self._path[k] = self.position
            if g is not None:  # without g the leader holds still: nothing to cap
                held = [self.history[j][self._newest[j]] for j in (1, 2) if j in self._newest]
                stamps = [s.leader_stamp or 0.0 for s in held] + [0.0] * (2 - len(held))
                stamps += ([self.state_at(j, k).stamp for j in (1, 2)] if self.estimator == "latest"
                           else [k * self.dt - age])  # and the samples g was formed from
                first = int(round(min(stamps) / self.dt))
                cap = throttle_cap(self._path, self.position, first, k - THROTTLE_FREE_STEPS, self._budget, self.dt)
                if cap < math.inf:
                    self.speed_caps[k] = cap
                    v = np.array(capped((float(v[0]), float(v[1])), cap))
            return v, g, age
        leader, k0 = self.history[0].get(k), self.scenario.gains.k0
        needs = (0,) if self.mode == "leader" else (0, 1, 2)
        self.tracking |= not (all(k in self.history[j] for j in needs) and not self.gone
                              and (k == 0 or leader.velocity == self._paper_ff))
        if not self.tracking:
            self._paper_ff = (0.0, 0.0) if g is None else (k0 * float(g[0]), k0 * float(g[1]))
            self._plan = (leader.position[0] + self.dt * self._paper_ff[0],
                          leader.position[1] + self.dt * self._paper_ff[1])
            self._plan_base = leader.stamp
            return v, g, age
        base = self._fresh(0, k)
        if base is None:  # the paper's law stopped it (no usable leader state): plan afresh later
            self._plan = None
            return v, g, age
        aim = self._plan or self._predicted(base, k)
        self._plan, self._plan_base = self._predicted(base, k + 1), base.stamp
        me = (float(self.position[0]), float(self.position[1]))
        return np.array(tracking_velocity(self.id, aim, self._plan, me, self._formation, self.scenario.gains,
                                          self.dt)), g, age

    def _predicted(self, leader: messages.State, k: int) -> tuple[float, float]:
        """:meth:`_aim`'s prediction at step ``k``, over at most :data:`~common.law.THROTTLE_FREE_STEPS` steps."""
        age = k * self.dt - leader.stamp
        v = (self._trend(leader, age) or leader.velocity) if age > 0.0 else None
        ahead = min(age, THROTTLE_FREE_STEPS * self.dt)
        return leader.position if v is None else (leader.position[0] + v[0] * ahead, leader.position[1] + v[1] * ahead)

    def _law(self, k: int) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """``(v_i, g, age)`` of the paper's law (with ``predict``, the followers' aim predicted)
        for step ``k``; ``age``: simulated seconds between step ``k`` and the
        oldest neighbour sample g was formed from.

        Policy: g only from usable samples (:meth:`_estimate`); without g the law runs with
        g = 0 -- the leader holds its position, followers keep the formation
        (``no_gradient_steps``); a follower without a usable leader state stops
        (``no_data_steps``); a singular R counts as no g (``singular_steps``), and so does, with
        ``[network] min_sine`` > 0, a sample triangle with ``|sin θ12|`` below it
        (``ill_conditioned_steps``)."""
        gains, formation = self.scenario.gains, self._formation
        me = (float(self.position[0]), float(self.position[1]))
        if self.mode == "leader" and self.id != 0:
            leader = self._fresh(0, k)
            if leader is None or self.state_at(self.id, k) is None:
                self.stats.no_data_steps += 1
                return np.zeros(2), None, None
            x0 = self._aim(leader, k)
            if leader.gradient is None:
                self.stats.no_gradient_steps += 1
                return np.array(velocity_of(self.id, x0, me, (0.0, 0.0), formation, gains)), None, None
            v = velocity_of(self.id, x0, me, leader.gradient, formation, gains)
            return np.array(v), np.array(leader.gradient), k * self.dt - leader.stamp
        leader = None if self.id == 0 else self._fresh(0, k)
        if self.id != 0 and leader is None:
            self.stats.no_data_steps += 1
            return np.zeros(2), None, None
        samples, age = self._estimate(k)
        g = None
        if samples is not None:
            # g from whole samples only (each position with the measurement taken there, our
            # own included): after a failed field query our current position has no
            # measurement, and pairing it with an old one would corrupt R and eq. (g).
            s0, s1, s2 = samples[0], samples[1], samples[2]
            if self.min_sine and abs(sine_of(s0.position, s1.position, s2.position)) < self.min_sine:
                self.stats.ill_conditioned_steps += 1  # the gate: a thin triangle's g is not trusted
            else:
                try:
                    g = gradient_estimate_3(s0.position, s1.position, s2.position,
                                            s0.measurement, s1.measurement, s2.measurement)
                except SingularFormationError:
                    self.stats.singular_steps += 1
        if g is None:
            self.stats.no_gradient_steps += 1
        # the formation term: where we are now, relative to the leader's position -- the
        # sample's under `latest` (eq. vi on the same states as eq. g), else the newest usable;
        # predicted to now with compensation (g keeps the measured positions: a predicted
        # position paired with a measurement taken elsewhere would corrupt eq. g)
        x0 = me if self.id == 0 else self._aim(samples[0] if samples is not None and self.estimator == "latest"
                                               else leader, k)
        v = velocity_of(self.id, x0, me, (0.0, 0.0) if g is None else g, formation, gains)
        return np.array(v), (None if g is None else np.array(g)), (age if g is not None else None)

    def diag(self, status: str, stamp: float) -> messages.Diag:
        return messages.Diag(self.role, 1, stamp, {**self.stats.as_dict(), "status": status,
                                                    "errors": "; ".join(self.errors[:5])})
