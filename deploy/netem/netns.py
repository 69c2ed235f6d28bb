"""Network namespaces for packet-level emulation: one per process, named per run, always removed.

A packet-mode run (``[network] emulation = "packet"``) puts every child process in a namespace
of its own, ``tsk<launcher pid>-<role>``, whose only link is a TUN device ``tsk0`` owned by the
emulator (:mod:`deploy.netem.emulator`): every packet between two processes crosses it, where the
scenario's link faults are applied. The launcher itself stays in the host's namespace and is
reached through one more TUN there, ``tsk<launcher pid>`` (its links are never faulted).

Names carry the launcher's PID, so :func:`cleanup` can tell a live run's namespaces from those
a killed launcher left behind (``triseek netem cleanup``; every packet-mode launch runs it first).
"""

from __future__ import annotations

import ipaddress
import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

from common import roster

PREFIX = "tsk"
NETNS_DIR = Path("/run/netns")
#: The TUN device inside each node's namespace.
NODE_DEV = "tsk0"
#: Host numbers in the run's /24: the launcher (host side) is .1.
HOSTS = {roster.LAUNCHER: 1, roster.RECORDER: 2, roster.FIELD: 3, roster.ROUTER: 4, "0": 10, "1": 11, "2": 12}
_NAME = re.compile(rf"^{PREFIX}(\d+)-([A-Za-z0-9]+)$")
#: Capabilities needed: CAP_NET_ADMIN (12) for links and addresses, CAP_SYS_ADMIN (21) for namespaces.
_CAPS = {"CAP_NET_ADMIN": 12, "CAP_SYS_ADMIN": 21}


class NetnsError(RuntimeError):
    """The namespaces could not be made (no privilege, no ``ip``, no free subnet)."""


@dataclass(frozen=True)
class Node:
    """One process's place on the emulated network: its namespace (``None``: the host's), the
    TUN device the emulator opens there, and its address."""

    role: str
    netns: str | None
    dev: str
    address: str

    def exec_prefix(self) -> list[str]:
        """The command prefix that runs a program inside this node's namespace."""
        return [] if self.netns is None else ["ip", "netns", "exec", self.netns]


def missing_privilege() -> str | None:
    """What this process lacks to build namespaces, in words; ``None`` when it has it all."""
    try:
        status = Path("/proc/self/status").read_text()
        eff = int(next(line.split()[1] for line in status.splitlines() if line.startswith("CapEff:")), 16)
    except (OSError, StopIteration, ValueError) as err:
        return f"cannot read this process's capabilities ({err})"
    missing = [name for name, bit in _CAPS.items() if not eff >> bit & 1]
    if missing:
        return ("packet emulation needs root (" + " and ".join(missing) + " missing): it makes a network "
                "namespace per process; run as root or use --emulation app")
    if not Path("/dev/net/tun").exists():
        return "packet emulation needs /dev/net/tun (TUN devices): modprobe tun, or use --emulation app"
    return None


def ip_batch(commands: list[str], what: str, netns: str | None = None) -> None:
    """Run ``ip`` commands (one ``ip -batch``), inside ``netns`` when given."""
    if not commands:
        return
    where = ["-n", netns] if netns else []
    try:
        done = subprocess.run(["ip", "-force", *where, "-batch", "-"], input="\n".join(commands) + "\n", text=True,
                              capture_output=True, timeout=30)
    except FileNotFoundError:
        raise NetnsError("packet emulation needs the ip command (iproute2)") from None
    if done.returncode != 0:
        raise NetnsError(f"{what} failed: {done.stderr.strip() or done.stdout.strip()}")


def _subnet_in_use(net: ipaddress.IPv4Network) -> bool:
    out = subprocess.run(["ip", "-4", "route", "show"], capture_output=True, text=True, timeout=10).stdout
    for line in out.splitlines():
        dest = line.split()[0] if line.split() else ""
        try:
            if dest != "default" and ipaddress.ip_network(dest, strict=False).overlaps(net):
                return True
        except ValueError:
            continue
    return False


def choose_subnet(owner: int) -> ipaddress.IPv4Network:
    """A /24 in 10.200.0.0/13 that no route of the host touches, starting from one the owner's
    PID picks (so concurrent runs rarely even try the same one)."""
    for k in range(2048):
        n = (owner + k * 7919) % 2048
        net = ipaddress.ip_network(f"10.{200 + n // 256}.{n % 256}.0/24")
        if not _subnet_in_use(net):
            return net
    raise NetnsError("no free /24 in 10.200.0.0/13 for the emulated network")


def plan_nodes(roles: list[str], owner: int, net: ipaddress.IPv4Network) -> dict[str, Node]:
    """The nodes of a run: the launcher on the host side, every other role in a namespace."""
    hosts = list(net.hosts())
    nodes = {roster.LAUNCHER: Node(roster.LAUNCHER, None, f"{PREFIX}{owner}", str(hosts[HOSTS[roster.LAUNCHER] - 1]))}
    for r in roles:
        if r != roster.LAUNCHER:
            nodes[r] = Node(r, f"{PREFIX}{owner}-{r}", NODE_DEV, str(hosts[HOSTS[r] - 1]))
    return nodes


def create(nodes: dict[str, Node]) -> None:
    """Make the namespaces (loopback up); the emulator adds the TUN devices and addresses."""
    inside = [n.netns for n in nodes.values() if n.netns is not None]
    ip_batch([f"netns add {ns}" for ns in inside], "making the network namespaces")
    for ns in inside:
        ip_batch(["link set lo up"], f"bringing up loopback in {ns}", ns)


def configure(node: Node, prefix_len: int) -> None:
    """Give ``node``'s TUN device (opened by the emulator) its address and bring it up."""
    ip_batch([f"addr add {node.address}/{prefix_len} dev {node.dev}", f"link set {node.dev} up"],
              f"configuring {node.dev} of {node.netns or 'the host'}", node.netns)


def remove(nodes: dict[str, Node]) -> list[str]:
    """Delete the run's namespaces (their processes must be gone); returns the errors."""
    errors = []
    for n in nodes.values():
        if n.netns is not None and (NETNS_DIR / n.netns).exists():
            done = subprocess.run(["ip", "netns", "del", n.netns], capture_output=True, text=True, timeout=30)
            if done.returncode != 0:
                errors.append(f"{n.netns}: {done.stderr.strip()}")
    return errors


def pids(name: str) -> list[int]:
    """The processes inside namespace ``name``."""
    out = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True, timeout=10).stdout
    return [int(p) for p in out.split() if p.isdigit()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale(everything: bool = False) -> list[str]:
    """Namespaces with our prefix whose launcher is gone (all of ours with ``everything``)."""
    if not NETNS_DIR.is_dir():
        return []
    out = []
    for p in sorted(NETNS_DIR.iterdir()):
        m = _NAME.match(p.name)
        if m and (everything or not _alive(int(m.group(1)))):
            out.append(p.name)
    return out


def cleanup(everything: bool = False) -> tuple[list[str], list[str]]:
    """Remove stale namespaces (killing what still runs in them first); ``(removed, errors)``."""
    removed, errors = [], []
    for name in stale(everything):
        for pid in pids(name):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
        done = subprocess.run(["ip", "netns", "del", name], capture_output=True, text=True, timeout=30)
        (removed if done.returncode == 0 else errors).append(name if done.returncode == 0
                                                             else f"{name}: {done.stderr.strip()}")
    return removed, errors
