"""What an agent counts over a run: :class:`AgentStats`, reported in its diag message."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AgentStats:
    """Counters an agent reports at the end of a run (all also in its diag message)."""

    steps: int = 0
    deadline_misses: int = 0
    wait_timeouts: int = 0
    late_steps: int = 0
    field_failures: int = 0
    no_data_steps: int = 0
    no_gradient_steps: int = 0
    singular_steps: int = 0
    ill_conditioned_steps: int = 0
    peers_gone: int = 0
    bad_messages: int = 0
    #: well-formed states that cannot be true (defence in depth: even an authorised peer may be
    #: buggy): a step beyond the run's last, a position out of reach ...
    implausible: int = 0
    #: ... or a second, different state for a (sender, step) already held (the first is kept)
    conflicts: int = 0
    received: int = 0
    #: what it sent, so a reader of the trace can tell a complete record from a partial one:
    #: states published, step rows and reports sent (:mod:`common.io.audit`)
    states_published: int = 0
    step_rows: int = 0
    reports: int = 0
    unfaulted: int = 0  # messages taken before the run's clock existed: no link fault applied
    realtime: str = "-"  # the scheduling the wall driver got (common.io.proc.ask_realtime)
    cpu_s: float = 0.0  # the process's CPU time (all threads) from the start to its last step
    latencies_s: list = field(default_factory=list)
    #: wall seconds each wake-up came after the time it was due (the wall driver's; the host's
    #: scheduling, measured in the run itself)
    wake_lateness_s: list = field(default_factory=list)
    first_misses: list = field(default_factory=list)  # [step, seconds late, data complete]

    def as_dict(self) -> dict:
        lat = np.array(self.latencies_s) if self.latencies_s else np.zeros(0)
        wake = np.array(self.wake_lateness_s) * 1e3 if self.wake_lateness_s else np.zeros(0)
        out = {k: v for k, v in self.__dict__.items() if k not in ("latencies_s", "wake_lateness_s")}
        out["latency_p50_s"] = float(np.percentile(lat, 50)) if lat.size else None
        out["latency_p99_s"] = float(np.percentile(lat, 99)) if lat.size else None
        out["latency_max_s"] = float(lat.max()) if lat.size else None
        out["wake_lateness_p50_ms"] = float(np.percentile(wake, 50)) if wake.size else None
        out["wake_lateness_p99_ms"] = float(np.percentile(wake, 99)) if wake.size else None
        out["wake_lateness_max_ms"] = float(wake.max()) if wake.size else None
        return out
