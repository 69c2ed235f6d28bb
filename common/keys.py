"""Zenoh key expressions of a run. Nothing else in triseek spells a key.

``triseek/<run>/agent/<i>/state``, ``.../agent/<i>/diag``, ``.../field/sample`` (queryable), ``.../field/diag``,
``.../control``, ``.../log/<role>``, ``.../report/<role>``, liveliness ``triseek/<run>/alive/<role>`` and
``triseek/<run>/ready/<role>``; the lockstep clock's ``.../@clock/tick`` and ``.../@clock/done/<role>``.
"""

from __future__ import annotations

import functools
import re

PREFIX = "triseek"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_run_id(run: str) -> str:
    """A run id is one key chunk: letters, digits, ``_ . -`` (no ``/``, ``*``, ``$``, ``?``, ``#``),
    not starting with ``.`` or ``-`` (it also names a folder and a command-line value: never
    ``..``, never an option)."""
    if not _RUN_ID.match(run or "") or run.startswith((".", "-")):
        raise ValueError(f"run id must match [A-Za-z0-9_][A-Za-z0-9_.-]*, got {run!r}")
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
