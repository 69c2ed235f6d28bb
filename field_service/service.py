"""The field service's logic: answer a query for f(x) at a position, with seeded sensor noise.

:class:`FieldService` is transport-free: the process (:mod:`field_service.__main__`) serves it
over Zenoh, the in-process world over the in-memory bus, and both give the same answers. Noise
for a query is drawn from a generator seeded by (scenario seed, sender, query seq), so it does
not depend on the order in which queries arrive.

Each query taken is also noted as a receive-report row (requester, query seq, sent and received
in simulated seconds), published in batches on ``report/field``: the agent -> field links as the
field service saw them.
"""

from __future__ import annotations

import zlib

import numpy as np

from common import keys, messages, roster
from common.scenario import Scenario

#: Queries between the field service's receive reports.
REPORT_EVERY_QUERIES = 150


class FieldService:
    """The field service of one run: answers queries and notes what it took.

    Parameters
    ----------
    scenario : Scenario
        The field, the sensor noise's standard deviation and the seed.
    run_id : str
        The run id the report key is spelled with.
    publish : callable, optional
        ``publish(key, payload)`` sends the receive reports (none without it).
    clock : Clock, optional
        Stamps receipts and replies in simulated time; settable later, as
        :class:`agents.step.Agent`'s.
    wall : callable, optional
        ``wall() -> float``: the Unix time (s) replies are stamped with, even before the run's
        clock is known (a query can beat the start message); by default the clock's.
    """

    def __init__(self, scenario: Scenario, run_id: str = "", publish=None, clock=None, wall=None):
        self.scenario = scenario
        self.run_id, self.publish, self.clock = run_id, publish, clock
        self._wall_fn = wall  # the wall stamp of replies (see ``wall`` above)
        self.answered = 0
        self.rejected = 0
        self.errors: list[str] = []
        self._replies: dict[str, int] = {}  # per requester: replies sent
        self._received: list[list] = []
        self._report_seq = 0

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else 0.0

    def reply(self, payload: bytes, at: float | None = None) -> bytes:
        """Reply bytes for a query payload: a field sample, or a field error naming the problem.

        ``at``: the simulated time the query reached the service (default: the clock's now)."""
        try:
            query = messages.decode(payload)
            if not isinstance(query, messages.FieldQuery):
                raise messages.MessageError(f"expected a {messages.FIELD_QUERY} message")
        except messages.MessageError as err:
            self.rejected += 1
            if len(self.errors) < 20:
                self.errors.append(str(err))
            return messages.encode_field_error(self.rejected, 0.0, f"bad query: {err}")
        if at is not None:  # the in-process world: simulated time is the wall stamp
            wall = at
        elif self._wall_fn is not None:
            wall = self._wall_fn()
        else:
            wall = self.clock.wall() if self.clock is not None else 0.0
        self._received.append([query.sender, query.seq, query.wall, wall])  # walls; simulated at flush
        value = self.scenario.field.value_at(*query.position)  # bit for bit field.value's
        std = self.scenario.noise_std
        if std > 0:
            rng = np.random.default_rng([self.scenario.run.seed, zlib.crc32(query.sender.encode()), query.seq])
            value += std * float(rng.standard_normal())
        self.answered += 1
        seq = self._replies[query.sender] = self._replies.get(query.sender, 0) + 1
        if len(self._received) >= REPORT_EVERY_QUERIES:
            self.flush_report()
        return messages.encode(messages.FieldSample(roster.FIELD, seq, query.stamp, query.position, value, wall))

    def flush_report(self) -> None:
        """Publish the receipts since the last report (nothing if none, or nowhere to send)."""
        if not self._received or self.publish is None:
            return
        if self.clock is None:
            return  # no run clock yet (no start message): nothing can be stamped in simulated time
        self._report_seq += 1
        rows, self._received = self._received, []
        sim = self.clock.sim_of_wall
        rows = [messages.ReceivedRow(frm, seq, sim(sent), sim(recv)) for frm, seq, sent, recv in rows]
        report = messages.Report(roster.FIELD, self._report_seq, self._now(), rows, [])
        self.publish(keys.report(self.run_id, roster.FIELD), messages.encode(report))
