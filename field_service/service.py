"""The field service's logic: answer a query for f(x) at a position, with seeded sensor noise.

:class:`FieldService` is transport-free: the process (:mod:`field_service.__main__`) serves it
over Zenoh, the in-process world over the in-memory bus, and both give the same answers. Noise
for a query is drawn from a generator seeded by (scenario seed, sender, query seq), so it does
not depend on the order in which queries arrive.
"""

from __future__ import annotations

import zlib

import numpy as np

from common import messages
from common.scenario import Scenario


class FieldService:
    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.answered = 0
        self.rejected = 0
        self.errors: list[str] = []

    def reply(self, payload: bytes) -> bytes:
        """Reply bytes for a query payload: a field sample, or a field error naming the problem."""
        try:
            query = messages.decode(payload)
            if not isinstance(query, messages.FieldQuery):
                raise messages.MessageError(f"expected a {messages.FIELD_QUERY} message")
        except messages.MessageError as err:
            self.rejected += 1
            if len(self.errors) < 20:
                self.errors.append(str(err))
            return messages.encode_field_error(self.rejected, 0.0, f"bad query: {err}")
        value = float(self.scenario.field.value(np.array(query.position)))
        std = self.scenario.noise_std
        if std > 0:
            rng = np.random.default_rng([self.scenario.run.seed, zlib.crc32(query.sender.encode()), query.seq])
            value += std * float(rng.standard_normal())
        self.answered += 1
        return messages.encode(messages.FieldSample("field", self.answered, query.stamp, query.position, value))
