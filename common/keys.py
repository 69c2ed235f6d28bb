"""Zenoh key expressions of a run. Nothing else in triseek spells a key.

``triseek/<run>/agent/<i>/state``, ``.../agent/<i>/diag``, ``.../field/sample`` (queryable), ``.../field/diag``,
``.../control``, ``.../log/<role>``, ``.../report/<role>``, liveliness ``triseek/<run>/alive/<role>`` and
``triseek/<run>/ready/<role>``; the lockstep clock's ``.../@clock/tick`` and ``.../@clock/done/<role>``.

:data:`PUBLICATIONS` says which role alone publishes on which of these keys; the run's access
control (:mod:`common.io.security`) and the review's check of who sent what read it.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Callable

from common import messages, roster

PREFIX = "triseek"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]+$")
#: The longest run id: it names a folder (a file name is at most 255 bytes) with room to spare.
MAX_RUN_ID = 200


def check_run_id(run: str) -> str:
    """A run id is one key chunk: letters, digits, ``_ . -`` (no ``/``, ``*``, ``$``, ``?``, ``#``),
    not starting with ``.`` or ``-``, at most :data:`MAX_RUN_ID` characters (it also names a
    folder and a command-line value: never ``..``, never an option)."""
    if not isinstance(run, str) or not _RUN_ID.match(run) or run.startswith((".", "-")) or len(run) > MAX_RUN_ID:
        shown = run if not isinstance(run, str) or len(run) <= 60 else run[:60] + "..."
        raise ValueError(f"run id must match [A-Za-z0-9_][A-Za-z0-9_.-]* (at most {MAX_RUN_ID} characters), "
                         f"got {shown!r}")
    return run


@functools.lru_cache(maxsize=1024)
def run_root(run: str) -> str:
    return f"{PREFIX}/{check_run_id(run)}"


@functools.lru_cache(maxsize=1024)
def everything(run: str) -> str:
    """All of a run's data keys (what the recorder subscribes to)."""
    return f"{run_root(run)}/**"


@functools.lru_cache(maxsize=1024)
def state(run: str, agent: int | str) -> str:
    return f"{run_root(run)}/agent/{agent}/state"


def is_state(key: str) -> bool:
    """Whether ``key`` is an agent's state key (:func:`state`) of some run."""
    parts = key.split("/")
    return len(parts) == 5 and parts[0] == PREFIX and parts[2] == "agent" and parts[4] == "state"


@functools.lru_cache(maxsize=1024)
def all_states(run: str) -> str:
    return f"{run_root(run)}/agent/*/state"


@functools.lru_cache(maxsize=1024)
def diag(run: str, role: int | str) -> str:
    """A process's end-of-run :class:`common.messages.Diag`: an agent's, the field service's, or
    the launcher's outcome of the run (:func:`common.io.judge.launch_outcome`)."""
    if str(role) == "field":
        return f"{run_root(run)}/field/diag"
    if str(role) == "launcher":
        return f"{run_root(run)}/launcher/diag"
    return f"{run_root(run)}/agent/{role}/diag"


@functools.lru_cache(maxsize=1024)
def report(run: str, role: str) -> str:
    """A process's receive/step reports (:class:`common.messages.Report`)."""
    return f"{run_root(run)}/report/{role}"


@functools.lru_cache(maxsize=1024)
def field_sample(run: str) -> str:
    return f"{run_root(run)}/field/sample"


@functools.lru_cache(maxsize=1024)
def control(run: str) -> str:
    return f"{run_root(run)}/control"


@functools.lru_cache(maxsize=1024)
def netem(run: str) -> str:
    """The packet-level emulator's counters (:class:`common.messages.Netem`)."""
    return f"{run_root(run)}/netem/stats"


@functools.lru_cache(maxsize=1024)
def log(run: str, role: str) -> str:
    return f"{run_root(run)}/log/{role}"


def alive(run: str, role: str) -> str:
    return f"{run_root(run)}/alive/{role}"


def all_alive(run: str) -> str:
    return f"{run_root(run)}/alive/*"


def ready(run: str, role: str) -> str:
    """Declared by a process once it sees the ``alive`` tokens of everyone it talks to: in a peer
    mesh tokens travel only over direct links, so this proves its links are up."""
    return f"{run_root(run)}/ready/{role}"


def all_ready(run: str) -> str:
    return f"{run_root(run)}/ready/*"


def recorded(run: str, role: str) -> str:
    """Declared by the recorder once it holds ``role``'s final diag -- and so, one session's
    messages arriving in order, everything of ``role``'s that reached it (with congestion
    ``drop`` or over UDP some may not have): the sender may close its session."""
    return f"{run_root(run)}/recorded/{role}"


def all_recorded(run: str) -> str:
    return f"{run_root(run)}/recorded/*"


# The lockstep clock's keys sit in a verbatim chunk (``@clock``): Zenoh's ``**`` does not match
# it, so the recorder's ``triseek/<run>/**`` never records the protocol, only the run.


@functools.lru_cache(maxsize=1024)
def clock_tick(run: str) -> str:
    """The lockstep coordinator's ticks (:class:`common.messages.Tick`)."""
    return f"{run_root(run)}/@clock/tick"


@functools.lru_cache(maxsize=1024)
def clock_done(run: str, role: str) -> str:
    """A process's answers to the ticks (:class:`common.messages.Done`)."""
    return f"{run_root(run)}/@clock/done/{role}"


def all_clock_done(run: str) -> str:
    return f"{run_root(run)}/@clock/done/*"


def role_of(key: str) -> str:
    """The last chunk of a key: the role of an ``alive/<role>`` or ``log/<role>`` key."""
    return key.rsplit("/", 1)[-1]


def bench(name: str) -> str:
    """Keys of ``triseek bench``'s ping-pong, outside any run: ``triseek/bench/<name>``."""
    return f"{PREFIX}/bench/{name}"


# -- who publishes what --------------------------------------------------------------------------


@dataclass(frozen=True)
class Publication:
    """A family of a run's keys that one role alone publishes on.

    ``key``: the builder, ``key(run)`` for one key of the run, ``key(run, role)`` for one key per
    role of ``roles``; ``owner``: the role publishing on every key of the family (``None``: each
    key's own role); ``how``: the Zenoh message that publishes it (``put``, ``liveliness_token``,
    or ``declare_queryable``: answering queries on it); ``carries``: the message schemas sent on
    it (the queries an agent sends on the field's key too)."""

    key: Callable[..., str]
    roles: tuple[str, ...] = ()
    owner: str | None = None
    how: str = "put"
    carries: tuple[str, ...] = ()


_AGENTS_AND_FIELD = (*roster.AGENTS, roster.FIELD)

#: Every key of a run one role alone publishes on.
PUBLICATIONS = (
    Publication(state, roster.AGENTS, carries=(messages.STATE,)),
    Publication(diag, (*_AGENTS_AND_FIELD, roster.LAUNCHER), carries=(messages.DIAG,)),
    Publication(report, _AGENTS_AND_FIELD, carries=(messages.REPORT,)),
    Publication(log, (*_AGENTS_AND_FIELD, roster.RECORDER, roster.LAUNCHER), carries=(messages.LOG,)),
    Publication(clock_done, roster.AGENTS, carries=(messages.DONE,)),
    Publication(control, owner=roster.LAUNCHER, carries=(messages.CONTROL,)),
    # the emulator's counters, relayed by the launcher
    Publication(netem, owner=roster.LAUNCHER, carries=(messages.NETEM,)),
    Publication(clock_tick, owner=roster.LAUNCHER, carries=(messages.TICK,)),
    Publication(field_sample, owner=roster.FIELD, how="declare_queryable",
                carries=(messages.FIELD_QUERY, messages.FIELD_SAMPLE, messages.FIELD_ERROR)),
    Publication(alive, (*_AGENTS_AND_FIELD, roster.RECORDER), how="liveliness_token"),
    Publication(ready, (*roster.AGENTS, roster.RECORDER), how="liveliness_token"),
    Publication(recorded, (*_AGENTS_AND_FIELD, roster.LAUNCHER), owner=roster.RECORDER, how="liveliness_token"),
)


def publications(run: str) -> dict[str, tuple[str, str]]:
    """Every key of run ``run`` one role alone publishes on: key -> ``(role, how)``, in the order
    of :data:`PUBLICATIONS`."""
    out = {}
    for p in PUBLICATIONS:
        for role in p.roles or (None,):
            out[p.key(run) if role is None else p.key(run, role)] = (p.owner or role, p.how)
    return out


def expected_key(schema: str, sender: str) -> str | None:
    """The key, after ``triseek/<run>/``, that a message of ``schema`` from role ``sender`` is
    published on (``None``: no key of a run carries it from that sender)."""
    cut = len(run_root(_PLACE)) + 1
    for p in PUBLICATIONS:
        if schema in p.carries:
            if not p.roles:
                return p.key(_PLACE)[cut:]
            return p.key(_PLACE, sender)[cut:] if sender in p.roles else None
    return None


def state_on(run: str, key: str, payload: bytes) -> messages.State:
    """The state ``payload`` carries on ``key``, if it is one an agent of run ``run`` sent there:
    at most :data:`~common.messages.STATE_MAX_BYTES`, a :class:`~common.messages.State` of an
    agent, on that agent's state key. Else :class:`~common.messages.MessageError` saying which."""
    if len(payload) > messages.STATE_MAX_BYTES:
        raise messages.MessageError(f"{len(payload)} bytes, more than a state's {messages.STATE_MAX_BYTES}")
    msg = messages.decode(payload)
    if not isinstance(msg, messages.State) or msg.sender not in roster.AGENTS:
        raise messages.MessageError(f"expected a state from an agent on {key}")
    if state(run, msg.sender) != key:
        raise messages.MessageError(f"state from {msg.sender} arrived on {key}")
    return msg


_PLACE = "x"  # a run id, only to spell the part of a key after ``triseek/<run>/``
_ANY = "\0"  # a role chunk no role has: marks where a family's keys name their role


@functools.cache
def _owners() -> tuple[dict[str, str], tuple[tuple[str, str, str | None], ...]]:
    """The run-relative keys of :func:`publications` -> owner, and per family of one key per
    role, ``(before, after, owner)`` around its role chunk (``None``: the role named)."""
    cut = len(run_root(_PLACE)) + 1
    exact = {key[cut:]: role for key, (role, _how) in publications(_PLACE).items()}
    shapes = []
    for p in PUBLICATIONS:
        if p.roles:
            before, _, after = p.key(_PLACE, _ANY)[cut:].partition(_ANY)
            shapes.append((before, after, p.owner))
    return exact, tuple(shapes)


def owner(topic: str) -> str | None:
    """The role that alone publishes on ``topic``, a key ``triseek/<run>/...`` of any run
    (``None``: no one role's); a key of a per-role family names its owner whatever role it names
    (``agent/7/state`` is agent 7's), so a stray role's key is still someone's."""
    parts = topic.split("/", 2)
    if len(parts) < 3:
        return None
    exact, shapes = _owners()
    rel = parts[2]
    if rel in exact:
        return exact[rel]
    for before, after, fixed in shapes:
        if rel.startswith(before) and rel.endswith(after) and len(rel) > len(before) + len(after):
            named = rel[len(before):len(rel) - len(after)]
            if "/" not in named:
                return fixed or named
    return None
