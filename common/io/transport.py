"""Transports: publish / subscribe / query, in memory or over Zenoh.

The agent step and the field service only see :class:`Transport`; the in-process world plugs in
:class:`InMemoryTransport` (synchronous, deterministic delivery through an
:class:`InMemoryBus`), the distributed world :class:`ZenohTransport`.
"""

from __future__ import annotations

import functools

import json
import threading
from pathlib import Path
from typing import Callable, Protocol

Callback = Callable[[str, bytes], None]
Handler = Callable[[bytes], bytes]


class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        """Call ``callback(key, payload)`` for every sample on keys matching ``key_expr``."""

    def serve(self, key: str, handler: Handler) -> None:
        """Answer queries on ``key`` with ``handler(query_payload) -> reply_payload``."""

    def query(self, key: str, payload: bytes, timeout: float) -> bytes | None:
        """The first reply to a query, or ``None`` if none came within ``timeout`` wall seconds."""


@functools.lru_cache(maxsize=4096)
def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style match of a concrete ``key`` against ``expr`` with ``*`` (one chunk) and ``**``."""
    e, k = expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and (e[i] == "*" or e[i] == k[j]) and match(i + 1, j + 1)

    return match(0, 0)


class InMemoryBus:
    """Shared by the in-memory transports of one in-process run. :meth:`route` hands a
    publication to a subscriber -- at once, or, between :meth:`hold` and :meth:`release`, when
    the superstep ends (:mod:`agents.drive.superstep`)."""

    def __init__(self) -> None:
        self.subscribers: list[tuple[str, Callback, str]] = []  # (key expr, callback, subscriber's name)
        self.servers: dict[str, Handler] = {}
        self._held: list[tuple[Callback, str, bytes]] | None = None

    def route(self, sender: str, receiver: str, key: str, payload: bytes, callback: Callback) -> None:
        """Hand one publication to one subscriber: at once, or at the end of the superstep.

        Parameters
        ----------
        sender, receiver : str
            The link's ends: the publishing and the subscribing role (not used by the bus itself).
        key : str
            The key it was published on.
        payload : bytes
            The message.
        callback : callable
            The subscriber's ``callback(key, payload)``.
        """
        if self._held is not None:
            self._held.append((callback, key, payload))
        else:
            callback(key, payload)

    def hold(self) -> None:
        """From now on keep publications, in order, until :meth:`release`."""
        self._held = []

    def release(self) -> int:
        """Deliver what was kept since :meth:`hold`, in publication order; how many deliveries."""
        held, self._held = self._held or [], None
        for callback, key, payload in held:
            callback(key, payload)
        return len(held)


class InMemoryTransport:
    """Delivers synchronously, in subscription order: deterministic, and no wall time passes."""

    def __init__(self, bus: InMemoryBus, name: str = ""):
        self.bus, self.name = bus, name

    def publish(self, key: str, payload: bytes) -> None:
        for expr, callback, receiver in list(self.bus.subscribers):
            if key_matches(expr, key):
                self.bus.route(self.name, receiver, key, payload, callback)

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        self.bus.subscribers.append((key_expr, callback, self.name))

    def serve(self, key: str, handler: Handler) -> None:
        self.bus.servers[key] = handler

    def query(self, key: str, payload: bytes, timeout: float) -> bytes | None:
        handler = self.bus.servers.get(key)
        return None if handler is None else handler(payload)


# -- Zenoh ------------------------------------------------------------------------------------------


#: On the lockstep clock, how long (s) a process may be stopped -- SIGSTOP, a debugger, a host
#: swapping -- and only delay the run: its links stay up that long. Zenoh's defaults (a 10 s
#: lease; a put blocked on a full queue closes the link after 5 s) would tear a stalled
#: process's links down and lose the messages in flight, which on virtual time means a run that
#: cannot go on. On the wall clock the defaults stay: there the lease is how a peer's crash or
#: partition is seen (docs/step-semantics.md).
LOCKSTEP_PATIENCE_S = 60.0


#: Zenoh's tokio runtimes (``ZENOH_RUNTIME``, RON): every one handed over to ``app``, one worker
#: thread. By default a process runs five runtimes on six threads (``rx`` two, ``tx``, ``net``,
#: ``acc``, ``app``) and a message crosses two or three of them; where every process sleeps
#: between a few messages a step, each crossing is a thread wake-up, so one runtime costs less
#: CPU and delay per message (docs/benchmarks.md, *One Zenoh runtime thread a process*). It
#: relies on zenoh-python's default callbacks (``indirect=True``: each runs on a Python thread
#: of its own): a callback on Zenoh's one thread that blocked -- a put waiting on a full queue --
#: would stop every link of the process. Each process logs the value it runs with
#: (:func:`common.io.proc.start`); the router layout's router runs with it too.
ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))"


def use_one_runtime() -> None:
    """Set :data:`ZENOH_RUNTIME` for this process unless the environment already sets it. Read
    once, when Zenoh first starts a runtime (the first session opened): so before that."""
    import os

    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)


#: Environment variable: wall seconds of the link lease of every session that asks for no
#: patience, instead of Zenoh's default (10 s). A run's children inherit the launcher's
#: environment, so one setting reaches every process of the run, the launcher's own session
#: included; a fault test can then outlast the lease in seconds.
LEASE_ENV = "TRISEEK_ZENOH_LEASE_S"
#: The leases :data:`LEASE_ENV` may ask for (s): Zenoh sends keep-alives every quarter lease.
LEASE_RANGE_S = (0.2, 3600.0)


def base_lease_s(environ=None) -> float | None:
    """The lease (s) :data:`LEASE_ENV` asks for in ``environ`` (default ``os.environ``), or
    ``None``: Zenoh's default. Raises ``ValueError`` naming the variable for a value that is
    not a number in :data:`LEASE_RANGE_S`."""
    import math
    import os

    text = (os.environ if environ is None else environ).get(LEASE_ENV, "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    lo, hi = LEASE_RANGE_S
    if not lo <= value <= hi:
        raise ValueError(f"{LEASE_ENV}={text!r}: expected wall seconds in [{lo:g}, {hi:g}]")
    return value


def zenoh_config(config_file: str | Path | None = None, mode: str | None = None,
                 connect: list[str] | None = None, listen: list[str] | None = None,
                 keystore: str | Path | None = None, role: str | None = None, auth: str = "tls",
                 patience_s: float | None = None):
    """A ``zenoh.Config`` from an optional JSON5 file plus flags; multicast scouting and shared
    memory are always off.

    Parameters
    ----------
    config_file : str or Path, optional
        A Zenoh JSON5 configuration file to start from.
    mode : str, optional
        ``"peer"``, ``"client"`` or ``"router"``.
    connect, listen : list of str, optional
        Endpoints to connect to and to listen on.
    keystore : str or Path, optional
        The run's keystore: mutual TLS (or a password) as ``role`` and the run's ACL
        (:mod:`common.io.security`; clients of a router leave the ACL to the router).
    role : str, optional
        The process's role, whose credentials are used (with ``keystore``).
    auth : str
        ``"tls"`` or ``"password"`` (with ``keystore``).
    patience_s : float, optional
        Wall seconds of the link lease and of how long a blocked put waits before the link is
        closed (:data:`LOCKSTEP_PATIENCE_S`); ``None`` keeps Zenoh's defaults, but for the
        lease :data:`LEASE_ENV` may set (:func:`base_lease_s`).
    """
    import zenoh

    use_one_runtime()  # every session is opened from a config made here
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Zenoh 1.x sends a put, query or reply of 3 KB or more between processes on one host
    # through a shared-memory pool (on by default, allocated lazily), past the link and its TLS
    # -- and, in packet mode, past the emulated network, whatever namespace each process is in:
    # a recorder that falls behind loses the large messages (the reports) that go that way, and
    # the first one blocks while the pool is made. Off, whatever a config file says: every
    # message goes through the link (docs/robustness.md).
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if patience_s is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(patience_s * 1000)))
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          str(int(patience_s * 1e6)))
    elif (lease_s := base_lease_s()) is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_s * 1000)))
    if keystore is not None:
        from common.io.security import secure

        if not listen:  # Zenoh's default listens on plain TCP on every interface: not here
            conf.insert_json5("listen/endpoints", "[]")
        quic = any(e.startswith("quic/") for e in list(listen or []) + list(connect or []))
        secure(conf, keystore, role, carries_acl=mode != "client", auth=auth, link="quic" if quic else "tls")
    return conf


class ZenohTransport:
    """:class:`Transport` over an open ``zenoh.Session`` (which the caller owns and closes)."""

    def __init__(self, session, congestion: str = "block", best_effort=None):
        import zenoh

        self._zenoh = zenoh
        self.session = session
        # the keys published best effort (a predicate; None: none): on a link that has a
        # best-effort path (QUIC datagrams, plain UDP) they take it, elsewhere the reliable one
        self._best_effort = best_effort or (lambda key: False)
        # "block": a put waits while the link's queue is full (nothing lost, the publisher
        # stalls); "drop": the put is dropped instead ([network] congestion)
        self._congestion = zenoh.CongestionControl.DROP if congestion == "drop" else zenoh.CongestionControl.BLOCK
        self._publishers: dict[str, object] = {}
        self._entities: list[object] = []
        self._lock = threading.Lock()

    def _publisher(self, key: str):
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                r = self._zenoh.Reliability
                pub = self.session.declare_publisher(
                    key, congestion_control=self._congestion,
                    reliability=r.BEST_EFFORT if self._best_effort(key) else r.RELIABLE)
                self._publishers[key] = pub
            return pub

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key) or self._publisher(key)
        pub.put(payload)

    def declare_publisher(self, key: str) -> None:
        """Declare ahead of use, so subscribers see it before the first sample."""
        self._publisher(key)

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        def on_sample(sample):
            callback(str(sample.key_expr), sample.payload.to_bytes())

        self._entities.append(self.session.declare_subscriber(key_expr, on_sample))

    def channel(self, key_expr: str, capacity: int) -> "SampleChannel":
        """The samples on keys matching ``key_expr``, kept for whoever takes them
        (:class:`SampleChannel`): no callback thread wakes for each."""
        sub = self.session.declare_subscriber(key_expr, self._zenoh.handlers.RingChannel(capacity))
        self._entities.append(sub)
        return SampleChannel(sub, self._zenoh.ZError)

    def serve(self, key: str, handler: Handler) -> None:
        def on_query(query):
            payload = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(query.key_expr, handler(payload))

        self._entities.append(self.session.declare_queryable(key, on_query))

    def serve_deferred(self, key: str, handler) -> None:
        """Like :meth:`serve`, but ``handler(payload, respond)`` may answer later, from any thread:
        ``respond(reply_bytes)`` replies, ``respond(None)`` ends the query without a reply."""
        def on_query(query):
            payload = query.payload.to_bytes() if query.payload is not None else b""

            def respond(reply: bytes | None) -> None:
                try:
                    if reply is not None:
                        query.reply(query.key_expr, reply)
                finally:
                    query.drop()  # the final message: the querier stops waiting for more

            handler(payload, respond)

        self._entities.append(self.session.declare_queryable(key, on_query))

    def query(self, key: str, payload: bytes, timeout: float) -> bytes | None:
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def undeclare_all(self) -> None:
        """Undeclare subscribers, queryables and publishers (before closing the session)."""
        for ent in self._entities + list(self._publishers.values()):
            try:
                ent.undeclare()
            except Exception:  # already undeclared or session closing: nothing left to release
                pass
        self._entities.clear()
        self._publishers.clear()


class ChannelClosed(Exception):
    """The channel was closed (:meth:`SampleChannel.close`): nothing more comes."""


class SampleChannel:
    """A subscriber's samples, ``(key, payload)`` each, in their order, taken on the thread that
    asks (:meth:`ZenohTransport.channel`). It holds at most its capacity: past that the oldest is
    dropped, so a flood on the key can never stall the session's other receipts.
    :meth:`close`, from any thread, ends a :meth:`recv` that waits."""

    def __init__(self, subscriber, zerror):
        self._sub, self._handler, self._zerror = subscriber, subscriber.handler, zerror

    def try_recv(self) -> tuple[str, bytes] | None:
        """The next sample, or ``None`` if none is there."""
        try:
            sample = self._handler.try_recv()
        except self._zerror:
            raise ChannelClosed() from None
        return None if sample is None else (str(sample.key_expr), sample.payload.to_bytes())

    def recv(self) -> tuple[str, bytes]:
        """The next sample, waiting for it (the GIL released) until one comes or :meth:`close`."""
        try:
            sample = self._handler.recv()
        except self._zerror:
            raise ChannelClosed() from None
        return str(sample.key_expr), sample.payload.to_bytes()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except self._zerror:  # already undeclared
            pass
