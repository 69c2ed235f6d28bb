"""Fault models: what the network and the processes do wrong, and the decision for each message.

This module only models and decides; the one network layer (:mod:`common.io.netem`) applies the
link decisions in every world, and the process faults have their one schedule in
:mod:`common.process_faults`, which every world executes.

A scenario's ``[faults]`` section (docs/scenarios.md, *Faults*) becomes a :class:`FaultPlan`:

- ``[[faults.links]]``: on the directed links ``from -> to`` (roles ``"0" "1" "2" "field"``
  or ``"*"``): a constant ``delay`` and a random ``jitter`` (simulated seconds; the delay of a
  message is ``delay + U(-jitter, +jitter)``, at least 0, so messages reorder), Bernoulli
  ``loss`` or a bursty ``[faults.links.burst]`` (Gilbert-Elliott: good/bad states switching per
  message with ``p_enter``/``p_exit``, losing with ``loss_good``/``loss_bad``), and
  ``duplicate`` (probability that a second copy arrives, with its own jitter); with packet
  emulation only, ``rate_kbit`` (a rate limit) and ``queue`` (its queue in packets). The link
  ``i -> field`` carries agent i's queries, ``field -> i`` the replies. Where several entries
  match a link, the last one wins.
- ``[[faults.partitions]]``: the listed links are cut for messages sent in ``[start, end)``.
- ``[[faults.processes]]``: ``crash`` (SIGKILL) or ``pause`` (SIGSTOP, SIGCONT after
  ``duration``) of a role at simulated time ``at``.

Every decision about a message is a pure function of (scenario seed, link, the message's
sequence number, its send time): :meth:`LinkFaults.decide`. Both worlds therefore inject the
same faults into the same messages, whatever order they arrive in, and a run repeats exactly
in-process.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from common.roster import FIELD, LINK_ENDS, name

ACTIONS = ("crash", "pause")
#: Sequence numbers per block of pre-drawn random numbers.
BLOCK = 4096
#: Packets a rate-limited link queues when the scenario does not say (tail drop beyond).
DEFAULT_QUEUE = 64


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott loss: per message, good -> bad with ``p_enter``, bad -> good with ``p_exit``."""

    p_enter: float
    p_exit: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def mean_loss(self) -> float:
        """The stationary loss rate: ``pi_bad = p_enter / (p_enter + p_exit)``."""
        pi_bad = self.p_enter / (self.p_enter + self.p_exit)
        return (1 - pi_bad) * self.loss_good + pi_bad * self.loss_bad


@dataclass(frozen=True)
class LinkSpec:
    src: str
    dst: str
    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    burst: Burst | None = None
    duplicate: float = 0.0
    rate_kbit: float = 0.0  # packet emulation only: a rate limit (kbit/s; 0: none) ...
    queue: int = 0  # ... with a queue of this many packets (tail drop)

    def matches(self, src: str, dst: str) -> bool:
        return self.src in ("*", src) and self.dst in ("*", dst)


@dataclass(frozen=True)
class Partition:
    links: tuple[tuple[str, str], ...]
    start: float
    end: float

    def cuts(self, src: str, dst: str, t: float) -> bool:
        return self.start <= t < self.end and any(a in ("*", src) and b in ("*", dst) for a, b in self.links)


@dataclass(frozen=True)
class ProcessFault:
    role: str
    action: str
    at: float
    duration: float = 0.0

    @property
    def end(self) -> float:
        return math.inf if self.action == "crash" else self.at + self.duration

    def describe(self) -> str:
        who = "the field service" if self.role == FIELD else name(self.role)
        if self.action == "crash":
            return f"{who} crashed at t={self.at:g} s (injected)"
        return f"{who} paused for {self.duration:g} s at t={self.at:g} s (injected)"


@dataclass(frozen=True)
class FaultPlan:
    links: tuple[LinkSpec, ...] = ()
    partitions: tuple[Partition, ...] = ()
    processes: tuple[ProcessFault, ...] = ()

    @property
    def empty(self) -> bool:
        return not (self.links or self.partitions or self.processes)

    def spec(self, src: str, dst: str) -> LinkSpec | None:
        found = None
        for s in self.links:
            if s.matches(src, dst):
                found = s
        return found

    def link(self, src: str, dst: str, seed: int) -> "LinkFaults | None":
        """The faults of link ``src -> dst``, or ``None`` when nothing ever happens on it."""
        spec = self.spec(src, dst)
        parts = tuple(p for p in self.partitions if any(a in ("*", src) and b in ("*", dst) for a, b in p.links))
        if not parts and (spec is None or _inert(spec)):
            return None
        return LinkFaults(src, dst, seed, spec or LinkSpec(src, dst), parts)

    @property
    def crashed(self) -> set[str]:
        """The roles this plan crashes (they send no final report)."""
        return {p.role for p in self.processes if p.action == "crash"}

    def to_doc(self) -> dict:
        """The ``[faults]`` section as TOML-shaped data (for the resolved scenario)."""
        doc: dict = {}
        if self.links:
            rows = []
            for s in self.links:
                row = {"from": s.src, "to": s.dst, "delay": s.delay, "jitter": s.jitter, "duplicate": s.duplicate}
                if s.rate_kbit:
                    row.update(rate_kbit=s.rate_kbit, queue=s.queue)
                if s.burst is not None:
                    row["burst"] = {"p_enter": s.burst.p_enter, "p_exit": s.burst.p_exit,
                                    "loss_good": s.burst.loss_good, "loss_bad": s.burst.loss_bad}
                else:
                    row["loss"] = s.loss
                rows.append(row)
            doc["links"] = rows
        if self.partitions:
            doc["partitions"] = [{"links": [list(l) for l in p.links], "start": p.start, "end": p.end}
                                 for p in self.partitions]
        if self.processes:
            doc["processes"] = [{"role": p.role, "action": p.action, "at": p.at,
                                 **({"duration": p.duration} if p.action == "pause" else {})} for p in self.processes]
        return doc


def _inert(spec: LinkSpec) -> bool:
    return (spec.delay == 0 and spec.jitter == 0 and spec.loss == 0 and spec.duplicate == 0
            and (spec.burst is None or spec.burst.mean_loss == 0 and spec.burst.loss_good == 0))


class LinkFaults:
    """What happens to each message on one directed link: :meth:`decide`.

    Parameters
    ----------
    src, dst : str
        The link's ends (roles of :data:`common.roster.LINK_ENDS`).
    seed : int
        The scenario's seed; with the link's ends it seeds every decision.
    spec : LinkSpec
        Delay, jitter, loss (Bernoulli or bursty) and duplication of the link.
    partitions : tuple of Partition
        The partitions that cut this link.
    """

    def __init__(self, src: str, dst: str, seed: int, spec: LinkSpec, partitions: tuple[Partition, ...] = ()):
        self.src, self.dst, self.seed, self.spec, self.partitions = src, dst, seed, spec, partitions
        self._key = [int(seed), zlib.crc32(src.encode()), zlib.crc32(dst.encode())]
        self._blocks: dict[int, np.ndarray] = {}
        self._bad: list[bool] = []  # Gilbert-Elliott state per sequence number (burst links)

    @property
    def least_delay(self) -> float:
        """The least delay (simulated s) a copy of a message that arrives can have."""
        return max(0.0, self.spec.delay - self.spec.jitter)

    def _uniforms(self, seq: int) -> np.ndarray:
        b, i = divmod(seq, BLOCK)
        block = self._blocks.get(b)
        if block is None:
            block = self._blocks[b] = np.random.default_rng(self._key + [b]).random((BLOCK, 5))
        return block[i]

    def _burst_bad(self, seq: int) -> bool:
        burst = self.spec.burst
        while len(self._bad) <= seq:  # the chain over sequence numbers, from seq 0 in the good state
            n = len(self._bad)
            prev = self._bad[-1] if self._bad else False
            u = self._uniforms(n)[4]
            self._bad.append((u >= burst.p_exit) if prev else (u < burst.p_enter))
        return self._bad[seq]

    def decide(self, seq: int, t_send: float) -> list[float]:
        """Delays (simulated s) of the copies of message ``seq`` sent at ``t_send`` that arrive:
        ``[]`` lost, one delay normally, two when duplicated."""
        s = self.spec
        for p in self.partitions:
            if p.start <= t_send < p.end:
                return []
        u = self._uniforms(seq)
        if s.burst is not None:
            p_loss = s.burst.loss_bad if self._burst_bad(seq) else s.burst.loss_good
        else:
            p_loss = s.loss
        if u[0] < p_loss:
            return []
        out = [max(0.0, s.delay + s.jitter * (2.0 * u[1] - 1.0))]
        if u[2] < s.duplicate:
            out.append(max(0.0, s.delay + s.jitter * (2.0 * u[3] - 1.0)))
        return out


@dataclass
class Links:
    """The :class:`LinkFaults` of every directed link of a run (``None``-free lookups)."""

    plan: FaultPlan
    seed: int
    _links: dict = field(default_factory=dict)

    def __post_init__(self):
        for a in LINK_ENDS:
            for b in LINK_ENDS:
                if a != b:
                    self._links[(a, b)] = self.plan.link(a, b, self.seed)

    def get(self, src: str, dst: str) -> LinkFaults | None:
        return self._links.get((src, dst))


# -- parsing (called by common.scenario with its reader) ------------------------------------------


def parse_faults(r, data: dict, duration: float) -> FaultPlan:
    """Validate a ``[faults]`` table; ``r`` is :class:`common.scenario._Reader` (errors name file and key)."""
    r.keys(data, "faults", required=set(), optional={"links", "partitions", "processes"})
    links = []
    for k, t in enumerate(_tables(r, data, "links")):
        key = f"faults.links[{k}]"
        r.keys(t, key, required={"from", "to"},
               optional={"delay", "jitter", "loss", "burst", "duplicate", "rate_kbit", "queue"})
        src, dst = _role(r, t, "from", key, star=True), _role(r, t, "to", key, star=True)
        if src == dst and src != "*":
            r.fail(f"{key}.to", f"a link goes between two different roles, got from = to = {src!r}")
        delay = _nonneg(r, t, "delay", key)
        jitter = _nonneg(r, t, "jitter", key)
        dup = _prob(r, t, "duplicate", key)
        burst = None
        if "burst" in t and "loss" in t:
            r.fail(f"{key}.burst", "give either loss (Bernoulli) or a burst table, not both")
        if "loss" in t and isinstance(t["loss"], dict):
            r.fail(f"{key}.loss", "expected a probability; a Gilbert-Elliott model goes in [faults.links.burst]")
        loss = _prob(r, t, "loss", key)
        if "burst" in t:
            b = r.table(t, "burst", f"{key}.burst")
            bkey = f"{key}.burst"
            r.keys(b, bkey, required={"p_enter", "p_exit"}, optional={"loss_good", "loss_bad"})
            p_enter, p_exit = _prob(r, b, "p_enter", bkey), _prob(r, b, "p_exit", bkey)
            if p_enter + p_exit == 0:
                r.fail(f"{bkey}.p_exit", "p_enter and p_exit cannot both be 0")
            burst = Burst(p_enter, p_exit, _prob(r, b, "loss_good", bkey, 0.0), _prob(r, b, "loss_bad", bkey, 1.0))
        rate = _nonneg(r, t, "rate_kbit", key)
        if "queue" in t and not rate:
            r.fail(f"{key}.queue", "a queue goes with a rate limit (rate_kbit > 0)")
        queue = r.integer(t, "queue", key, 1) if "queue" in t else (DEFAULT_QUEUE if rate else 0)
        if queue > 1_000_000:
            r.fail(f"{key}.queue", f"expected at most 1000000 packets, got {queue}")
        links.append(LinkSpec(src, dst, delay, jitter, loss, burst, dup, rate, queue))
    partitions = []
    for k, t in enumerate(_tables(r, data, "partitions")):
        key = f"faults.partitions[{k}]"
        r.keys(t, key, required={"links", "start", "end"})
        pairs = t["links"]
        if not (isinstance(pairs, list) and pairs and all(isinstance(p, list) and len(p) == 2 for p in pairs)):
            r.fail(f"{key}.links", f"expected a list of [from, to] pairs, got {pairs!r}")
        for n, (a, b) in enumerate(pairs):
            for v in (a, b):
                if v not in LINK_ENDS + ("*",):
                    r.fail(f"{key}.links[{n}]", f"unknown role {v!r} (expected one of {', '.join(LINK_ENDS)} or *)")
            if a == b and a != "*":
                r.fail(f"{key}.links[{n}]", f"a link goes between two different roles, got [{a!r}, {b!r}]")
        start, end = _nonneg(r, t, "start", key), _nonneg(r, t, "end", key)
        if end <= start:
            r.fail(f"{key}.end", f"the window must end after it starts ({start:g}), got {end:g}")
        partitions.append(Partition(tuple((a, b) for a, b in pairs), start, end))
    processes = []
    for k, t in enumerate(_tables(r, data, "processes")):
        key = f"faults.processes[{k}]"
        r.keys(t, key, required={"role", "action", "at"}, optional={"duration"})
        role = _role(r, t, "role", key, star=False)
        action = t["action"]
        if action not in ACTIONS:
            r.fail(f"{key}.action", f"expected one of {', '.join(map(repr, ACTIONS))}, got {action!r}")
        at = _nonneg(r, t, "at", key)
        if at >= duration:
            r.fail(f"{key}.at", f"expected a time before the end of the run ({duration:g} s), got {at:g}")
        dur = 0.0
        if action == "pause":
            if "duration" not in t:
                r.fail(f"{key}.duration", "a pause needs a duration (simulated s)")
            dur = r.positive(t, "duration", key)
        elif "duration" in t:
            r.fail(f"{key}.duration", "only a pause has a duration")
        processes.append(ProcessFault(role, action, at, dur))
    crashed = [p.role for p in processes if p.action == "crash"]
    if len(crashed) != len(set(crashed)):
        r.fail("faults.processes", "a role can crash only once")
    for k, p in enumerate(processes):
        if p.action != "pause":
            continue
        crash = min((q.at for q in processes if q.role == p.role and q.action == "crash"), default=math.inf)
        if p.at >= crash:
            r.fail(f"faults.processes[{k}].at", f"role {p.role!r} has crashed at {crash:g} s before this pause")
        for m, q in enumerate(processes[:k]):
            if q.role == p.role and q.action == "pause" and p.at <= q.end and q.at <= p.end:
                r.fail(f"faults.processes[{k}]",
                       f"overlaps or touches the pause faults.processes[{m}] of role {p.role!r} (make it one pause)")
    return FaultPlan(tuple(links), tuple(partitions), tuple(processes))


def _tables(r, data: dict, key: str) -> list:
    v = data.get(key, [])
    if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
        r.fail(f"faults.{key}", f"expected [[faults.{key}]] tables")
    return v


def _role(r, t: dict, key: str, where: str, star: bool) -> str:
    v = t[key]
    allowed = LINK_ENDS + (("*",) if star else ())
    if v not in allowed:
        r.fail(f"{where}.{key}", f"unknown role {v!r} (expected one of {', '.join(map(repr, allowed))})")
    return v


def _nonneg(r, t: dict, key: str, where: str, default: float = 0.0) -> float:
    if key not in t:
        return default
    v = r.number(t, key, where)
    if v < 0:
        r.fail(f"{where}.{key}", f"expected a number >= 0 (simulated seconds), got {v:g}")
    return v


def _prob(r, t: dict, key: str, where: str, default: float = 0.0) -> float:
    if key not in t:
        return default
    v = r.number(t, key, where)
    if not 0.0 <= v <= 1.0:
        r.fail(f"{where}.{key}", f"expected a probability in [0, 1], got {v:g}")
    return v
