"""Who is in a run: the roles, their string form, and who needs whom. Everyone reads this list.

A *role* is always a string on the wire, in keys, in traces and in fault plans: the agents
``"0"`` (the leader), ``"1"``, ``"2"``; the field service ``"field"``; the observers and
coordinators ``"recorder"``, ``"launcher"``, in the router layout ``"router"``, and with a live
view ``"live"``. An agent's
*index* (``0 1 2``) is only used to index arrays (initial positions, formation rows).
"""

from __future__ import annotations

LEADER = "0"
FOLLOWERS = ("1", "2")
AGENTS = (LEADER,) + FOLLOWERS
FIELD = "field"
RECORDER = "recorder"
LAUNCHER = "launcher"
ROUTER = "router"
#: The live view (``triseek run --live``): it only listens, and no run waits for it.
LIVE = "live"

#: Services the agents query.
SERVICES = (FIELD,)
#: Processes that only listen.
OBSERVERS = (RECORDER,)
#: The ends of a directed link that faults can name (``[faults]``): the agents and the field service.
LINK_ENDS = AGENTS + SERVICES
#: The processes the launcher starts, in start order (the recorder first, so that it hears the
#: others from their first line on); a router, when there is one, comes before all of them.
CHILDREN = OBSERVERS + SERVICES + AGENTS
#: The processes that declare a ``ready`` token once linked to everyone they talk to.
LINKED = OBSERVERS + AGENTS
#: Stop order (SIGTERM rank): agents first, so the trace sees the end; the router last.
STOP_RANK = {**{a: 0 for a in AGENTS}, FIELD: 1, RECORDER: 2, LIVE: 2, ROUTER: 3}
#: The processes beside a run, not of it: their exit does not end it.
ASIDE = (LIVE,)
GRADIENT_MODES = ("local", "leader")


def is_agent(role: str) -> bool:
    return role in AGENTS


def index(role: str) -> int:
    """``0 1 2`` of an agent role; ``ValueError`` for any other role."""
    if role not in AGENTS:
        raise ValueError(f"not an agent role: {role!r} (expected one of {', '.join(AGENTS)})")
    return AGENTS.index(role)


def agent(i: int) -> str:
    """The role of agent index ``i``."""
    if not (isinstance(i, int) and 0 <= i < len(AGENTS)):
        raise ValueError(f"agent index must be 0, 1 or 2, got {i!r}")
    return AGENTS[i]


def name(role: str) -> str:
    """How a person reads the role: ``agent 0``, ``field``, ``recorder``."""
    return f"agent {role}" if role in AGENTS else role


def process_name(role: str) -> str:
    """The role as one word (log files, logger names): ``agent0``, ``field``."""
    return f"agent{role}" if role in AGENTS else role


def needs(role: str, mode: str) -> tuple[str, ...]:
    """The agents whose states agent ``role`` needs for a step, in gradient mode ``mode``:
    ``local`` -- both others (each agent forms g itself); ``leader`` -- the leader needs the
    followers, a follower needs only the leader (who sends g)."""
    if mode not in GRADIENT_MODES:
        raise ValueError(f"gradient mode must be one of {GRADIENT_MODES}, got {mode!r}")
    if mode == "local" or role == LEADER:
        return tuple(a for a in AGENTS if a != role)
    return (LEADER,)


def talks_to(role: str) -> frozenset[str]:
    """The roles a process must see alive before it declares itself ready (linked)."""
    if role in AGENTS:
        return frozenset(SERVICES + tuple(a for a in AGENTS if a != role))
    if role in OBSERVERS:
        return frozenset(SERVICES + AGENTS)
    return frozenset()
