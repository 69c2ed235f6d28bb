"""Where a run's processes listen and whom they connect to: the Zenoh topology of one machine.

:func:`plan` gives each role (:mod:`common.roster`) an :class:`Endpoint`: a peer mesh on
loopback (the default) or a router with clients. The packet-level emulator's network namespaces
plug in here: a topology is the one place that knows addresses.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import socket
import stat
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from common import roster
from deploy.catalog import ZENOH_DIR

LAYOUTS = ("peer", "router")

#: Listen ports are drawn below the kernel's ephemeral range (Linux's default 32768-60999): a
#: port bind(0) hands out is also what outgoing connections get as their source port, which a
#: launch opens a dozen of, and successive bind(0) calls can return the same port
#: (docs/robustness.md, *Concurrent runs choose different ports*).
_PORTS = (20000, 32000)
_random = random.Random()
#: A port this process chose is locked (``flock`` on ``<port>`` in :func:`lock_dir`) until it
#: exits -- the kernel lets go of the lock even on SIGKILL --, so two triseek processes of one
#: user choosing ports at the same moment (a sweep's parallel points, the tests' concurrent runs)
#: never choose the same one; "free now" alone cannot promise that. The directory is the user's
#: own and private, so another local user can neither hold these locks nor redirect the files.
_held: dict[int, int] = {}  # port -> the descriptor holding its lock
_lock_dir_fd: int | None = None  # the open lock directory, once per process (-1: none to be had)


class TopologyError(RuntimeError):
    """No topology could be set up (no free ports, an unsafe port-lock directory, a router that does not listen)."""


@dataclass(frozen=True)
class Endpoint:
    """One process's Zenoh session: config file, mode, listen and connect endpoints."""

    zenoh_config: Path
    mode: str
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    keystore: Path | None = None  # the run's keys and ACL (secure runs): mutual TLS as the role
    auth: str = "tls"  # or "password" (the fallback: the role's password over TCP, router layout)

    def flags(self) -> list[str]:
        """The process's command-line flags (:func:`common.io.proc.add_zenoh_arguments`)."""
        out = ["--zenoh-config", str(self.zenoh_config), "--mode", self.mode]
        if self.keystore is not None:
            out += ["--keystore", str(self.keystore), "--auth", self.auth]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        return out


@dataclass(frozen=True)
class Topology:
    layout: str
    endpoints: dict[str, Endpoint]
    router_listen: str | None = None

    @property
    def router_port(self) -> int | None:  # (past the address: ``?metadata`` of the endpoint)
        return None if self.router_listen is None else int(self.router_listen.split("?", 1)[0].rsplit(":", 1)[1])

    @property
    def router_over_udp(self) -> bool:
        """Whether the router listens on UDP (QUIC or plain): no TCP connect tells it is up."""
        return self.router_listen is not None and self.router_listen.startswith(("quic/", "udp/"))

    @property
    def router_host(self) -> str:
        return "127.0.0.1" if self.router_listen is None else self.router_listen.split("/", 1)[1].rsplit(":", 1)[0]


def plan(layout: str, roles: tuple[str, ...] = (roster.LAUNCHER,) + roster.CHILDREN,
         keystore: Path | None = None, auth: str = "tls") -> Topology:
    """Endpoints for ``roles`` (in start order) in ``layout``, on fresh loopback ports.

    Peer mesh: every process listens on its own port and connects to every process started
    before it (the launcher first, which listens before any child starts), so each pair is
    linked by one explicit connect -- the mesh does not depend on gossip alone -- and no pair
    dials each other at once, which can leave the link never established (docs/robustness.md).
    Connections to processes not listening yet are retried every 20-200 ms (``peer.json5``).
    With ``keystore`` the links are mutual TLS (``tls/``), else plain TCP."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    proto = "tls" if keystore is not None and auth == "tls" else "tcp"
    if layout == "router":
        return _wire(layout, roles, {}, f"{proto}/127.0.0.1:{free_port()}", keystore, auth)
    return _wire(layout, roles, {r: f"{proto}/127.0.0.1:{port}" for r, port in zip(roles, free_ports(len(roles)))},
                 keystore=keystore, auth=auth)


def _wire(layout: str, roles: tuple[str, ...], listen: dict[str, str], router: str | None = None,
          keystore: Path | None = None, auth: str = "tls") -> Topology:
    """Clients of ``router``, or a peer mesh where each role listens on ``listen[role]`` and
    connects to the roles before it."""
    if router is not None:
        client = Endpoint(ZENOH_DIR / "client.json5", "client", (), (router,), keystore, auth)
        return Topology(layout, {r: client for r in roles}, router)
    return Topology(layout, {r: Endpoint(ZENOH_DIR / "peer.json5", "peer", (listen[r],),
                                         tuple(listen[o] for o in roles[:n]), keystore, auth) for n, r in enumerate(roles)})


#: The Zenoh port every process listens on in packet mode (each has an address of its own).
PACKET_PORT = 7447


def plan_packet(layout: str, addresses: dict[str, str], transport: str = "tcp",
                roles: tuple[str, ...] = (roster.LAUNCHER,) + roster.CHILDREN, keystore: Path | None = None) -> Topology:
    """Like :func:`plan`, on the emulated network (:mod:`deploy.netem.netns`): each role listens on
    its own address (``addresses``), over ``transport``: ``"tcp"`` (TLS with ``keystore``),
    ``"udp"`` (best effort: with ``keystore``, the states as QUIC datagrams and the rest on its
    stream, TLS 1.3; without, plain UDP) or
    ``"quic"`` (reliable, TLS 1.3 over UDP; ``keystore`` needed).

    Parameters
    ----------
    layout : str
        ``"peer"`` or ``"router"`` (:data:`LAYOUTS`).
    addresses : dict
        Role -> its IPv4 address inside its namespace.
    transport : str
        ``"tcp"``, ``"udp"`` or ``"quic"``.
    roles : tuple of str
        The roles that take part (the launcher and the children, by default).
    keystore : Path, optional
        The run's keystore (mutual TLS over TCP); ``None``: plain.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if transport == "quic" and keystore is None:
        raise ValueError("QUIC is TLS: a QUIC topology needs the run's keystore")
    # secured, UDP is QUIC with a datagram link beside its stream on each connection
    # (``?mixed_rel=1`` on every endpoint: the ends must agree): best-effort publications
    # (the agents' states) go as datagrams, the rest reliably, all of it under TLS 1.3
    proto, tail = {("tcp", True): ("tls", ""), ("udp", True): ("quic", "?mixed_rel=1")}.get(
        (transport, keystore is not None), (transport, ""))
    if layout == "router":
        return _wire(layout, roles, {}, f"{proto}/{addresses[roster.ROUTER]}:{PACKET_PORT}{tail}", keystore)
    return _wire(layout, roles, {r: f"{proto}/{addresses[r]}:{PACKET_PORT}{tail}" for r in roles}, keystore=keystore)


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine's loopback (``localhost``, 127.0.0.0/8, ``::1``)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now, outside the ephemeral range."""
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports on 127.0.0.1, each free (bindable) now, outside the ephemeral range."""
    chosen: list[int] = []
    for _ in range(200 * n):
        port = _random.randrange(*_PORTS)
        if port in chosen or port in _held:
            continue
        if not _lock_port(port):
            continue  # another triseek process has it
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue  # (kept locked: in use by someone else, no use to us either)
        chosen.append(port)
        if len(chosen) == n:
            return chosen
    raise TopologyError(f"no {n} free TCP ports in {_PORTS[0]}-{_PORTS[1]} on 127.0.0.1")


def lock_dir() -> Path:
    """This user's port-lock directory: ``$XDG_RUNTIME_DIR/triseek-ports`` when that runtime
    directory is ours and writable by nobody else, else ``<temp dir>/triseek-ports-<uid>``
    (``TMPDIR`` chooses the temp dir)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        try:
            st = os.stat(runtime)
        except OSError:
            st = None
        if st is not None and stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and not st.st_mode & 0o022:
            return Path(runtime) / "triseek-ports"
    return Path(tempfile.gettempdir()) / f"triseek-ports-{os.geteuid()}"


def open_private_dir(path: Path) -> int | None:
    """A descriptor of directory ``path``, made 0700 when missing; ``None`` when it cannot be made.

    Raises :class:`TopologyError` when ``path`` is there but is a link, no directory, another
    user's, or writable by group or others: whoever else can write it could plant links or
    hold locks in it. The checks are on the opened descriptor, so the path cannot be swapped
    between the check and the use."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError:
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    except OSError as err:
        link = False
        with contextlib.suppress(OSError):
            link = stat.S_ISLNK(os.lstat(path).st_mode)
        why = "a symbolic link" if link else {errno.ENOTDIR: "not a directory",
                                              errno.EACCES: "not this user's"}.get(err.errno, err.strerror)
        raise TopologyError(f"{path}: refusing this port-lock directory: {why}; remove it, or set TMPDIR to "
                            "a folder of your own") from None
    st = os.fstat(fd)
    why = (f"owned by uid {st.st_uid}, not this user (uid {os.geteuid()})" if st.st_uid != os.geteuid() else
           f"writable by group or others (mode {stat.S_IMODE(st.st_mode):o})" if st.st_mode & 0o022 else None)
    if why:
        os.close(fd)
        raise TopologyError(f"{path}: refusing this port-lock directory: {why}; remove it, or set TMPDIR to "
                            "a folder of your own")
    return fd


def _lock_port(port: int) -> bool:
    """Lock ``port`` for this process (in :func:`lock_dir`); whether it got the lock."""
    import fcntl

    global _lock_dir_fd
    if _lock_dir_fd is None:
        fd = open_private_dir(lock_dir())
        _lock_dir_fd = -1 if fd is None else fd
    if _lock_dir_fd < 0:  # no lock directory to be had: fall back to "free now"
        return True
    try:  # never through a link, even in our own directory
        fd = os.open(str(port), os.O_CREAT | os.O_RDWR | os.O_NOFOLLOW, 0o600, dir_fd=_lock_dir_fd)
    except OSError as err:
        return err.errno != errno.ELOOP  # a link: not this port; else "free now"
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    _held[port] = fd
    return True

def wait_listening(port: int, timeout: float, proc: subprocess.Popen, host: str = "127.0.0.1",
                   udp: bool = False) -> None:
    """Block until ``proc`` (a router) accepts TCP connections on ``host:port``, or with ``udp``
    (QUIC) holds a UDP socket bound to ``port`` -- as its own network namespace sees it
    (``/proc/<pid>/net/udp``): a UDP port answers no probe that is not QUIC."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise TopologyError(f"router exited with code {proc.returncode} before listening")
        if udp:
            if _udp_bound(proc.pid, port):
                return
            time.sleep(0.02)
            continue
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.02)
    raise TopologyError(f"router not listening on port {port} after {timeout:.0f} s")


def _udp_bound(pid: int, port: int) -> bool:
    """Whether a UDP socket in ``pid``'s network namespace is bound to ``port`` (IPv4)."""
    try:
        rows = Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]
    except OSError:
        return False
    return any(int(row.split()[1].rsplit(":", 1)[1], 16) == port for row in rows if len(row.split()) > 1)
