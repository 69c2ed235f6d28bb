"""The packet-level link emulator: one TUN device per node, faults on real packets.

``triseek netem serve SPEC`` (started and stopped by the launcher in a packet-mode run) opens a
TUN device in each node's network namespace (:mod:`deploy.netem.netns`), gives it its address, and
forwards every IPv4 packet to the node that owns its destination address, through the directed
link ``src -> dst`` of the scenario's ``[faults]`` (:mod:`common.faults`): partitions, Bernoulli
or Gilbert-Elliott loss, a rate limit with a bounded queue (``rate_kbit``, ``queue``), delay and
jitter (packets reorder, as with netem), duplication. The k-th packet after the run's start on a
directed link meets the fate :meth:`~common.faults.LinkFaults.decide` gives sequence number k,
so a seed fixes every packet's fate; packets before the start (the sessions' handshakes) pass
unfaulted and uncounted in k. Times in the plan are simulated seconds; the run's
:class:`~common.io.clock.WallClock` turns them into wall seconds (packet mode runs in real time by
default).

With ``[network.radio]`` the links between two agents also lose packets by the robots'
positions (:meth:`Emulator._radio_lost`, docs/radio.md), and with a capture every packet a link
takes goes into ``packets.pcapng`` with its fate (:mod:`deploy.netem.pcap`).

Protocol with the launcher, over pipes: the emulator prints one JSON line ``{"ready": true}``
once every device is up, then one stats line a second (``{"stats": {...}}``: per directed link
packets, bytes, delivered, lost, partitioned, queue drops, duplicated, queued now, emulated delay
p50/p99/max in ms, and on a radio link the ``radio_*`` counters of :meth:`LinkState.stats`; the
capture's packets and bytes) and a last one with ``"final": true`` when stdin says ``stop`` or
closes, or on SIGTERM. The launcher sends ``start <unix wall time of t=0>`` when the run starts
and, with a radio, ``pos <agent> <simulated time> <x> <y>`` for each state an agent publishes.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import heapq
import json
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field

from common import roster
from common.faults import LinkFaults
from common.io.clock import WallClock

TUNSETIFF = 0x400454CA
IFF_TUN, IFF_NO_PI = 0x0001, 0x1000
CLONE_NEWNET = 0x40000000
#: Packets read from one device before looking at the others and the timers.
READ_BURST = 64
STATS_EVERY_S = 1.0
MTU = 65535
#: How far (simulated s) a relayed position's stamp may be ahead of the emulator's clock: the
#: two clocks are one host's, or hosts' whose offset this covers.
LEARN_AHEAD_S = 0.5


class DelayHistogram:
    """Emulated delays in logarithmic bins (1 us to ~100 s, 1 % wide): quantiles to within 1 %
    in constant memory and time, however long the run (the maximum is exact)."""

    FLOOR_S, RATIO = 1e-6, 1.01

    def __init__(self):
        self.counts: dict[int, int] = {}
        self.zero = 0  # delays below the floor (an unfaulted link forwards at once)
        self.n = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        self.n += 1
        self.max_s = max(self.max_s, seconds)
        if seconds < self.FLOOR_S:
            self.zero += 1
            return
        b = int(math.log(seconds / self.FLOOR_S, self.RATIO))
        self.counts[b] = self.counts.get(b, 0) + 1

    def quantile_ms(self, q: float) -> float | None:
        if self.n == 0:
            return None
        rank = q * (self.n - 1)
        seen = self.zero
        if rank < seen:
            return 0.0
        for b in sorted(self.counts):
            seen += self.counts[b]
            if rank < seen:  # the bin's geometric middle
                return round(1e3 * self.FLOOR_S * self.RATIO ** (b + 0.5), 3)
        return round(self.max_s * 1e3, 3)


@dataclass
class LinkState:
    """One directed link's faults, queue and counters."""

    name: str
    faults: LinkFaults | None
    rate_bytes_s: float = 0.0  # 0: no rate limit
    queue_limit: int = 0
    k: int = 0  # packets seen since the start (the fate's sequence number)
    packets: int = 0
    bytes: int = 0
    delivered: int = 0
    lost: int = 0
    partitioned: int = 0
    queue_drops: int = 0
    duplicated: int = 0
    unfaulted: int = 0  # before the start
    write_drops: int = 0  # the destination device's queue was full
    radio: bool = False  # a radio link (between two agents, with [network.radio])
    radio_lost: int = 0
    radio_per_sum: float = 0.0  # the model's PER summed over the packets it decided
    radio_var_sum: float = 0.0  # and PER (1 - PER): the variance of the count it loses
    radio_age: "DelayHistogram" = field(default_factory=lambda: DelayHistogram())  # of the positions used, s
    busy_until: float = 0.0
    in_queue: deque = field(default_factory=deque)  # transmission finish times not yet passed
    delays: "DelayHistogram" = field(default_factory=lambda: DelayHistogram())

    def stats(self, now: float) -> dict:
        while self.in_queue and self.in_queue[0] <= now:
            self.in_queue.popleft()
        d = self.delays
        out = {"packets": self.packets, "bytes": self.bytes, "delivered": self.delivered, "lost": self.lost,
               "partitioned": self.partitioned, "queue_drops": self.queue_drops, "duplicated": self.duplicated,
               "unfaulted": self.unfaulted, "write_drops": self.write_drops, "queued": len(self.in_queue),
               "delay_p50_ms": d.quantile_ms(0.5), "delay_p99_ms": d.quantile_ms(0.99),
               "delay_max_ms": None if d.n == 0 else round(d.max_s * 1e3, 3)}
        if self.radio:
            age = self.radio_age
            out.update({"radio_packets": age.n, "radio_lost": self.radio_lost,
                        "radio_per": self.radio_per_sum / age.n if age.n else None,
                        "radio_lost_expected": self.radio_per_sum, "radio_lost_sd": math.sqrt(self.radio_var_sum),
                        "radio_age_p50_ms": age.quantile_ms(0.5),
                        "radio_age_max_ms": None if age.n == 0 else round(age.max_s * 1e3, 3)})
        return out


class Emulator:
    """Forwards packets between ``devices`` (role -> open TUN fd) by destination address.

    Parameters
    ----------
    devices : dict
        Role -> the file descriptor of its open TUN device.
    addresses : dict
        Role -> its IPv4 address (dotted): where a packet is forwarded.
    links : dict
        ``(from, to)`` -> :class:`LinkState`, the directed link's faults and queue.
    time_scale : float
        The run's; the emulator's times come from a :class:`~common.io.clock.WallClock`.
    out : file
        Where its counters are written, one JSON line each.
    radio : RadioLinks, optional
        The run's radio (:mod:`common.radio`): it loses packets on the links marked ``radio``,
        by the robots' positions (:meth:`learn`, from ``positions`` at the start).
    positions : dict, optional
        Agent role -> its position at t = 0 (the scenario's start).
    pcap : PcapWriter, optional
        Where every packet a link takes is written with its fate (:mod:`deploy.netem.pcap`).
    """

    def __init__(self, devices: dict[str, int], addresses: dict[str, str], links: dict[tuple[str, str], LinkState],
                 time_scale: float, out=sys.stdout, radio=None, positions: dict | None = None, pcap=None):
        self.devices, self.time_scale, self.out = devices, time_scale, out
        self.radio = radio
        self.pcap = pcap
        # role -> (the simulated time of the position, (x, y)): replaced whole, so a reader on
        # another thread sees one position or the next, never half of each
        self.positions = {role: (0.0, tuple(xy)) for role, xy in (positions or {}).items()}
        self.by_fd = {fd: role for role, fd in devices.items()}
        self.by_addr = {socket.inet_aton(a): role for role, a in addresses.items()}
        self.links = links
        self.clock: WallClock | None = None  # the run's time, from its start on (None before)
        self.other_packets = 0  # not IPv4, or to no node
        self.positions_refused = 0  # :meth:`learn`
        self.realtime = "SCHED_OTHER"  # what :func:`common.io.proc.ask_realtime` granted, if asked
        self._timers: list = []  # (due monotonic, n, fd, packet, link)
        self._n = 0
        self.want_stats = False
        # a plain flag and a self-pipe, not a threading.Event: the SIGTERM handler sets it, and
        # an Event's lock taken in a handler that interrupted Event.set deadlocks
        self.stopping = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)

    def start_at(self, start_wall: float) -> None:
        self.clock = WallClock(start_wall, self.time_scale, "netem-clock")

    def stop(self) -> None:
        """Stop forwarding (safe from a signal handler and from any thread)."""
        self.stopping = True
        self.wake()

    def wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def learn(self, role: str, stamp: float, xy) -> None:
        """Agent ``role`` was at ``xy`` at simulated time ``stamp`` (its state, relayed by the
        launcher). A state is stamped at its step and published after it, so a stamp ahead of
        this clock by more than :data:`LEARN_AHEAD_S` (or any before the start) is refused and
        counted: it would hold a robot where it says until the run's time caught up with it."""
        held = self.positions.get(role)
        clock = self.clock
        if clock is None or stamp > clock.sim_of_mono(time.monotonic()) + LEARN_AHEAD_S:
            self.positions_refused += 1
            return
        if held is None or stamp >= held[0]:
            self.positions[role] = (float(stamp), (float(xy[0]), float(xy[1])))

    def link(self, src: str, dst: str) -> LinkState:
        ls = self.links.get((src, dst))
        if ls is None:
            ls = self.links[(src, dst)] = LinkState(f"{src}->{dst}", None)
        return ls

    # -- the packet path ---------------------------------------------------------------------
    def _forward(self, src: str, pkt: bytes, now: float) -> None:
        if len(pkt) < 20 or pkt[0] >> 4 != 4:
            self.other_packets += 1
            return
        dst = self.by_addr.get(pkt[16:20])
        if dst is None or dst == src:
            self.other_packets += 1
            return
        ls = self.link(src, dst)
        ls.packets += 1
        ls.bytes += len(pkt)
        clock = self.clock  # once: the control thread may start it between the decision and the capture
        fate, dues = self._fate(ls, src, dst, pkt, now, clock)
        if self.pcap is not None:
            self._capture(ls, pkt, now, fate, dues, clock)
        fd = self.devices[dst]
        for due in dues:
            if due <= now:
                self._send(fd, pkt, ls, now, now)
            else:
                self._n += 1
                heapq.heappush(self._timers, (due, self._n, fd, pkt, ls, now))

    def _fate(self, ls: LinkState, src: str, dst: str, pkt: bytes, now: float, clock) -> tuple[str, list[float]]:
        """What link ``ls`` does with ``pkt``, taken at monotonic time ``now`` on the run's
        ``clock`` (``None`` before the start): its fate (a word of :mod:`deploy.netem.pcap`'s) and
        the monotonic times its copies are due (none: dropped); the link's counters of the
        decision are kept here."""
        if clock is None:
            ls.unfaulted += 1
            return "unfaulted", [now]
        if ls.faults is None and not ls.rate_bytes_s and not ls.radio:
            return "delivered", [now]
        t_sim = clock.sim_of_mono(now)
        k = ls.k
        ls.k += 1
        delays = [0.0]
        if ls.faults is not None:
            if any(p.start <= t_sim < p.end for p in ls.faults.partitions):
                ls.partitioned += 1
                return "partitioned", []
            delays = ls.faults.decide(k, t_sim)
            if not delays:
                ls.lost += 1
                return "lost", []
        depart = now
        if ls.rate_bytes_s:
            while ls.in_queue and ls.in_queue[0] <= now:
                ls.in_queue.popleft()
            if len(ls.in_queue) >= ls.queue_limit:
                ls.queue_drops += 1
                return "queue-drop", []
            depart = max(now, ls.busy_until) + len(pkt) / ls.rate_bytes_s
            ls.busy_until = depart
            ls.in_queue.append(depart)
        if ls.radio and self._radio_lost(ls, src, dst, k, len(pkt), t_sim):
            return "radio-lost", []
        if len(delays) > 1:
            ls.duplicated += 1
        return ("duplicated" if len(delays) > 1 else "delivered"), [depart + clock.wall_span(d) for d in delays]

    def _capture(self, ls: LinkState, pkt: bytes, now: float, fate: str, dues: list[float], clock) -> None:
        """``pkt`` into the capture, stamped on the run's ``clock``, its fate and emulated delays as its comment."""
        stamp = time.time() if clock is None else clock.start_wall + clock.sim_of_mono(now)
        if dues:
            fate += " delay_ms=" + ",".join(f"{max(0.0, due - now) * 1e3:.3f}" for due in dues)
        self.pcap.packet(ls.name, stamp, pkt, fate)

    def _radio_lost(self, ls: LinkState, src: str, dst: str, k: int, nbytes: int, t_sim: float) -> bool:
        """Whether the radio loses packet ``k`` of link ``ls`` (``nbytes`` long, at ``t_sim``):
        its own uniform against the PER of where the two robots were last heard to be."""
        (t_a, a), (t_b, b) = self.positions[src], self.positions[dst]
        per = self.radio.packet_per(a, b, nbytes)
        ls.radio_per_sum += per
        ls.radio_var_sum += per * (1.0 - per)
        ls.radio_age.add(max(0.0, t_sim - min(t_a, t_b)))
        if self.radio.uniform(src, dst, k) < per:
            ls.radio_lost += 1
            return True
        return False

    def _send(self, fd: int, pkt: bytes, ls: LinkState, sent: float, now: float) -> None:
        try:
            os.write(fd, pkt)
        except (BlockingIOError, OSError):
            ls.write_drops += 1
            return
        ls.delivered += 1
        if self.clock is not None:
            ls.delays.add(now - sent)

    def _due(self, now: float) -> None:
        while self._timers and self._timers[0][0] <= now:
            _due, _n, fd, pkt, ls, sent = heapq.heappop(self._timers)
            self._send(fd, pkt, ls, sent, now)

    def stats(self, final: bool = False) -> dict:
        now = time.monotonic()
        out = {"wall": time.time(), "links": {ls.name: ls.stats(now) for ls in self.links.values() if ls.packets},
               "other_packets": self.other_packets, "in_flight": len(self._timers)}
        if self.radio is not None:
            out["positions_refused"] = self.positions_refused
        if self.clock is not None:
            out["sim"] = self.clock.sim_of_mono(now)
        if self.pcap is not None:
            out["pcap"] = {"packets": self.pcap.packets, "bytes": self.pcap.bytes, "snaplen": self.pcap.snaplen,
                           **({"error": self.pcap.error} if self.pcap.error else {})}
        if final:
            out["final"] = True
            out["realtime"] = self.realtime
        return out

    def _emit(self, obj: dict) -> None:
        try:
            self.out.write(json.dumps(obj) + "\n")
            self.out.flush()
        except (BrokenPipeError, ValueError):
            self.stopping = True  # the launcher is gone

    def run(self) -> None:
        """Forward until :meth:`stop`; prints stats every second and a final line."""
        fds = list(self.by_fd) + [self._wake_r]
        next_stats = time.monotonic() + STATS_EVERY_S
        while not self.stopping:
            now = time.monotonic()
            timeout = min(next_stats, self._timers[0][0] if self._timers else next_stats) - now
            readable, _, _ = select.select(fds, [], [], max(0.0, timeout))
            now = time.monotonic()
            for fd in readable:
                if fd == self._wake_r:
                    try:
                        os.read(fd, 4096)
                    except BlockingIOError:
                        pass
                    continue
                src = self.by_fd[fd]
                for _ in range(READ_BURST):
                    try:
                        pkt = os.read(fd, MTU)
                    except BlockingIOError:
                        break
                    self._forward(src, pkt, now)
            self._due(time.monotonic())
            if now >= next_stats or self.want_stats:
                self.want_stats = False
                self._emit({"stats": self.stats()})
                next_stats = now + STATS_EVERY_S
        if self.pcap is not None:
            self.pcap.close()
        self._emit({"stats": self.stats(final=True)})


# -- devices ----------------------------------------------------------------------------------


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"setns: {os.strerror(err)}")


def open_tun(name: str, netns: str | None) -> int:
    """Create TUN device ``name`` in namespace ``netns`` (``None``: this one); its fd, non-blocking.
    The device lives as long as the fd (and so as long as this process)."""
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        if netns is not None:
            target = os.open(f"/run/netns/{netns}", os.O_RDONLY)
            try:
                _setns(target)
            finally:
                os.close(target)
        try:
            fd = os.open("/dev/net/tun", os.O_RDWR | os.O_CLOEXEC)
            fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
        finally:
            if netns is not None:
                _setns(home)
    finally:
        os.close(home)
    os.set_blocking(fd, False)
    return fd


def open_devices(nodes, prefix_len: int) -> dict[str, int]:
    """Each node's TUN device (:func:`open_tun`), given its address and up: role -> fd."""
    from deploy.netem import netns

    devices = {}
    for n in nodes:
        devices[n.role] = open_tun(n.dev, n.netns)
        netns.configure(n, prefix_len)
    return devices


def plan_links(scenario, roles) -> dict[tuple[str, str], LinkState]:
    """Every directed link between ``roles``, with the scenario's faults and rate limit where
    the plan has them, and the radio between two agents where the scenario has one; the
    launcher's and the recorder's links are never faulted."""
    from common.faults import Links
    from common.radio import RadioLinks

    plan = Links(scenario.faults, scenario.run.seed)
    links = {}
    for a in roles:
        for b in roles:
            if a == b:
                continue
            planned = a in roster.LINK_ENDS and b in roster.LINK_ENDS  # the launcher's and recorder's: never
            faults = plan.get(a, b) if planned else None
            spec_ab = scenario.faults.spec(a, b) if planned else None
            rate, queue = (spec_ab.rate_kbit, spec_ab.queue) if spec_ab is not None else (0.0, 0)
            links[(a, b)] = LinkState(f"{a}->{b}", faults, rate * 1000 / 8, queue,
                                      radio=scenario.radio is not None and RadioLinks.covers(a, b))
    return links


def serve(spec_path: str) -> int:
    """``triseek netem serve SPEC``: the launcher's emulator process."""
    from common.io.proc import WALL_PRIORITY, ask_realtime
    from common.scenario import ScenarioError, load_scenario
    from deploy.netem import netns

    spec = json.loads(open(spec_path).read())
    try:
        scenario = load_scenario(spec["scenario"])
    except ScenarioError as err:
        print(f"triseek netem: {err}", file=sys.stderr)
        return 2
    nodes = [netns.Node(**n) for n in spec["nodes"]]
    devices = open_devices(nodes, spec["prefix_len"])
    radio = None
    if scenario.radio is not None:
        from common.radio import RadioLinks

        radio = RadioLinks(scenario.radio, scenario.run.seed)
    pcap = None
    if spec.get("pcap"):
        from deploy.netem.pcap import PcapWriter

        pcap = PcapWriter(spec["pcap"]["path"], spec["pcap"]["snaplen"])
    emu = Emulator(devices, {n.role: n.address for n in nodes}, plan_links(scenario, devices), scenario.run.time_scale,
                   radio=radio, positions={roster.agent(i): scenario.initial[i] for i in range(len(roster.AGENTS))},
                   pcap=pcap)

    def on_signal(_sig, _frame):
        emu.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # the network's delays are the plan's, not the host's: like the agents and the field service
    # on the wall clock, the emulator asks not to wait behind the host's other work
    emu.realtime = ask_realtime(WALL_PRIORITY)
    from deploy.netem.control import follow_launcher

    told_to_stop = follow_launcher(emu)
    emu._emit({"ready": True, "devices": {n.role: n.address for n in nodes}})
    emu.run()
    if not told_to_stop.is_set():
        # a signal (the launcher's death signal) or the launcher's end of the pipe closing: it
        # is gone, nobody else cleans up (getppid() may not have changed yet when the signal comes)
        print("triseek netem: the launcher is gone; removing the run's namespaces", file=sys.stderr, flush=True)
        errors = _remove_orphaned(nodes)
        print("triseek netem: " + ("; ".join(errors) if errors else "namespaces removed"), file=sys.stderr, flush=True)
    return 0


def _remove_orphaned(nodes) -> list[str]:
    """After a killed launcher: wait (bounded) for the processes in the run's namespaces, which
    got the same death signal, then remove the namespaces."""
    from deploy.netem import netns

    deadline = time.monotonic() + 15.0
    named = {n.role: n for n in nodes if n.netns}
    while time.monotonic() < deadline and any(netns.pids(n.netns) for n in named.values()):
        time.sleep(0.2)
    return netns.remove(named)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m deploy.netem.emulator")
    parser.add_argument("spec")
    return parser


def main(argv: list[str] | None = None) -> int:
    from common.io.proc import die_with_parent

    die_with_parent()  # its death signal is how it learns of a killed launcher (then it cleans up)
    return serve(build_parser().parse_args(argv).spec)


if __name__ == "__main__":
    sys.exit(main())
