"""Packet-level emulation: the link emulator's logic (no privilege needed) and whole packet-mode
runs with every process in a network namespace of its own (root: CI runs as root, so these run
there; elsewhere they are skipped unless CI is set, when they fail)."""

import json
import os
import re
import signal
import socket
import struct
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from common.faults import FaultPlan, LinkSpec, Links, Partition
from common.io.proc import WALL_PRIORITY
from common.io.trace import read_trace
from deploy.netem import netns
from deploy.netem.emulator import Emulator, LinkState
from tests.conftest import PACKET_GROUP, ROOT, TRISEEK
from tests.zenoh_util import kill_run, still_running, wait_for



def _needs_root():
    missing = netns.missing_privilege()
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"CI runs as root: {missing}")
        pytest.skip(missing)


# -- the emulator's logic, on socket pairs in place of TUN devices ---------------------------------


def _ipv4(src: str, dst: str, n: int) -> bytes:
    """A minimal IPv4 packet (the emulator reads only the version and the addresses)."""
    return struct.pack("!BBHHHBBH4s4s", 0x45, 0, 28, n & 0xFFFF, 0, 64, 17, 0,
                       socket.inet_aton(src), socket.inet_aton(dst)) + struct.pack("!Q", n)


def _emulator(spec: LinkSpec, seed: int, time_scale: float = 1.0, partitions=()):
    pairs = {r: socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM) for r in ("0", "1")}
    for a, b in pairs.values():
        b.setblocking(False)
    addrs = {"0": "10.9.9.10", "1": "10.9.9.11"}
    links = Links(FaultPlan(links=(spec,), partitions=tuple(partitions)), seed)
    states = {("0", "1"): LinkState("0->1", links.get("0", "1"), spec.rate_kbit * 125, spec.queue)}
    emu = Emulator({r: p[0].fileno() for r, p in pairs.items()}, addrs, states, time_scale=time_scale,
                   out=open(os.devnull, "w"))
    emu.start_at(time.time())
    return emu, pairs, addrs


def _delivered(pairs, role) -> list[int]:
    got = []
    while True:
        try:
            got.append(struct.unpack("!Q", pairs[role][1].recv(2048)[20:28])[0])
        except BlockingIOError:
            return got


def _close(pairs):
    for a, b in pairs.values():
        a.close()
        b.close()


def test_the_kth_packet_on_a_link_meets_the_same_fate_for_a_seed():
    runs = []
    for seed in (7, 7, 8):
        emu, pairs, addrs = _emulator(LinkSpec("0", "1", loss=0.3), seed)
        try:
            now = time.monotonic()
            for n in range(400):
                emu._forward("0", _ipv4(addrs["0"], addrs["1"], n), now)
            runs.append(_delivered(pairs, "1"))
            assert emu.links[("0", "1")].lost == 400 - len(runs[-1])
        finally:
            _close(pairs)
    assert runs[0] == runs[1] and runs[0] != runs[2]
    assert 0.2 < 1 - len(runs[0]) / 400 < 0.4  # Bernoulli 0.3


def test_a_capture_that_cannot_write_stops_capturing_and_says_why_the_network_goes_on():
    """A full disk (``/dev/full``) ends the capture, not the emulated network: every packet is still
    forwarded, and the emulator's stats say where the capture ended and why."""
    from deploy.netem.pcap import PcapWriter

    emu, pairs, addrs = _emulator(LinkSpec("0", "1", loss=0.0), 1)
    try:
        emu.pcap = PcapWriter("/dev/full", 256)
        got = []
        for n in range(3000):  # well past the writer's 64 kB buffer
            emu._forward("0", _ipv4(addrs["0"], addrs["1"], n) + bytes(100), time.monotonic())
            got += _delivered(pairs, "1")
        emu.pcap.close()
        assert got == list(range(3000))
        capture = emu.stats()["pcap"]
        assert capture["error"] and "capture ends at packet" in capture["error"] and capture["packets"] < 3000, capture
    finally:
        _close(pairs)


def test_the_router_s_port_is_read_past_its_endpoint_s_metadata(tmp_path):
    from common.io.security import make_keystore
    from deploy.run.topology import plan_packet

    ks = make_keystore(tmp_path / "ks", "r", "router", {"router": ["10.9.0.7"]})
    topo = plan_packet("router", {r: "10.9.0.7" for r in ("launcher", "recorder", "field", "0", "1", "2", "router")},
                       "udp", keystore=ks)
    assert topo.router_listen == "quic/10.9.0.7:7447?mixed_rel=1" and topo.router_port == 7447


def test_the_radio_loses_the_kth_packet_by_its_uniform_and_the_positions_it_was_told():
    """On a radio link the k-th packet is lost when the radio's uniform for k is below the PER
    of the two robots' last told positions for a frame of the packet and its link-layer headers;
    the link's other faults still decide first, from their own draws, and the counters carry the
    model's expected count and the positions' age."""
    from common.radio import LINK_LAYER_BYTES, Radio, RadioLinks

    radio = RadioLinks(Radio(tx_power_dbm=-1.0), 5)
    emu, pairs, addrs = _emulator(LinkSpec("0", "1", loss=0.2), 5)
    plain, plain_pairs, _ = _emulator(LinkSpec("0", "1", loss=0.2), 5)
    try:
        emu.radio, emu.links[("0", "1")].radio = radio, True
        emu.start_at(time.time() - 5.0)  # 5 s into the run
        emu.positions = {"0": (0.0, (0.0, 0.0)), "1": (0.0, (30.0, 0.0))}
        emu.learn("1", 1e300, (500.0, 0.0))  # a stamp ahead of the run's time: refused, counted
        assert emu.positions["1"] == (0.0, (30.0, 0.0)) and emu.positions_refused == 1
        expected, pers, got_through, t0 = [], [], [], time.monotonic()
        for n in range(600):
            if n == 300:
                emu.learn("1", 1.0, (28.0, 0.0))  # the robot came nearer: its links lose less
                emu.learn("1", 0.5, (40.0, 0.0))  # an older position than the one held: ignored
            pkt = _ipv4(addrs["0"], addrs["1"], n) + bytes(200)  # a state's size
            emu._forward("0", pkt, t0)
            plain._forward("0", pkt, t0)
            per = radio.packet_per((0.0, 0.0), (30.0 if n < 300 else 28.0, 0.0), len(pkt))
            assert per == Radio(tx_power_dbm=-1.0).per_of_frame(
                radio.radio.snr_db(30.0 if n < 300 else 28.0), len(pkt) + LINK_LAYER_BYTES)
            if n in set(_delivered(plain_pairs, "1")):  # the plan's loss let it through
                pers.append(per)
                if radio.uniform("0", "1", n) >= per:
                    expected.append(n)
            got_through += _delivered(pairs, "1")  # (drained as it goes: a full socket would block)
        assert got_through == expected
        got = emu.links[("0", "1")].stats(time.monotonic())
        assert got["radio_packets"] == len(pers) and got["radio_lost"] == len(pers) - len(expected)
        assert got["radio_lost_expected"] == pytest.approx(sum(pers)) and 0.05 < got["radio_per"] < 0.4, got
        assert got["lost"] == 600 - len(pers)  # the plan's own losses, counted apart
        assert got["radio_age_max_ms"] >= 0.0
    finally:
        _close(pairs)
        _close(plain_pairs)


def test_delayed_packets_wait_and_a_rate_limit_drops_beyond_its_queue():
    emu, pairs, addrs = _emulator(LinkSpec("0", "1", delay=0.2, rate_kbit=80.0, queue=5), 1)
    try:
        now = time.monotonic()
        for n in range(20):  # a burst of 20 x 28 bytes at 10 kB/s: 5 queued, the rest dropped
            emu._forward("0", _ipv4(addrs["0"], addrs["1"], n), now)
        link = emu.links[("0", "1")]
        assert link.queue_drops == 15 and _delivered(pairs, "1") == []
        emu._due(now + 0.19)
        assert _delivered(pairs, "1") == []  # 0.2 s of delay after its transmission time
        emu._due(now + 0.2 + 5 * 28 / 10_000 + 1e-6)
        assert _delivered(pairs, "1") == [0, 1, 2, 3, 4]
        emu._forward("1", _ipv4(addrs["1"], "10.9.9.99", 99), now)  # to no node: counted, not sent
        assert emu.other_packets == 1
    finally:
        _close(pairs)


def test_the_plan_s_simulated_seconds_are_wall_seconds_through_the_run_s_clock():
    # at time_scale 10, 1 simulated s of delay is 0.1 wall s, and a partition over simulated
    # [50, 60) s cuts wall [5, 6) s after the start
    emu, pairs, addrs = _emulator(LinkSpec("0", "1", delay=1.0), 1, time_scale=10.0,
                                  partitions=[Partition((("0", "1"),), 50.0, 60.0)])
    try:
        start = emu.clock.mono_of(0.0)
        emu._forward("0", _ipv4(addrs["0"], addrs["1"], 0), start + 1.0)
        emu._due(start + 1.0 + 0.099)
        assert _delivered(pairs, "1") == []
        emu._due(start + 1.0 + 0.101)
        assert _delivered(pairs, "1") == [0]
        emu._forward("0", _ipv4(addrs["0"], addrs["1"], 1), start + 5.5)
        emu._forward("0", _ipv4(addrs["0"], addrs["1"], 2), start + 6.1)
        emu._due(start + 7.0)
        assert _delivered(pairs, "1") == [2] and emu.links[("0", "1")].partitioned == 1
        assert emu.stats()["sim"] == pytest.approx(emu.clock.now(), abs=1.0)
    finally:
        _close(pairs)


def test_delay_quantiles_are_within_one_percent_in_constant_memory():
    from deploy.netem.emulator import DelayHistogram

    rng = np.random.default_rng(3)
    xs = np.concatenate([0.05 + 0.2 * rng.random(20000) ** 4, np.zeros(500)])
    h = DelayHistogram()
    for x in xs:
        h.add(float(x))
    for q in (0.5, 0.9, 0.99):
        exact = 1e3 * float(np.quantile(xs, q, method="lower"))
        assert abs(h.quantile_ms(q) - exact) <= 0.011 * exact, (q, h.quantile_ms(q), exact)
    assert h.quantile_ms(0.01) == 0.0 and h.max_s == xs.max() and len(h.counts) < 200


# -- whole runs -----------------------------------------------------------------------------------


def _ours(pid: int) -> list[str]:
    return [p.name for p in netns.NETNS_DIR.glob(f"{netns.PREFIX}{pid}-*")] if netns.NETNS_DIR.is_dir() else []


def _run(tmp_path: Path, name: str, *flags: str) -> tuple[dict, Path]:
    out = tmp_path / name
    proc = subprocess.Popen(TRISEEK + ["run", *flags, "--out", str(out), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        kill_run(proc, out)
    assert proc.returncode == 0, stderr[-2000:]
    assert _ours(proc.pid) == [], "a namespace outlived its run"
    return json.loads(stdout), out


#: A capture's fates (the first word of each packet's comment) -> the emulator's counter of it.
_FATE_COUNTERS = {"lost": "lost", "partitioned": "partitioned", "queue-drop": "queue_drops",
                  "duplicated": "duplicated", "radio-lost": "radio_lost", "unfaulted": "unfaulted"}


def _check_capture(out: Path, netem: dict, snaplen: int) -> dict:
    """``packets.pcapng`` read by scapy: each packet on the interface of its directed link (its
    addresses are that link's ends'), at most ``snaplen`` bytes of it, stamped in order within
    its link, and per link as many packets of each fate as the emulator counted. Returns the
    fate counts per link."""
    from collections import Counter

    from scapy.layers.inet import IP
    from scapy.utils import RawPcapNgReader

    address = {n["role"]: n["address"] for n in json.loads((out / "netem-spec.json").read_text())["nodes"]}
    fates: dict[str, Counter] = {}
    last: dict[str, float] = {}
    for data, meta in RawPcapNgReader(str(out / "packets.pcapng")):
        link = meta.ifname.decode()
        src, _, dst = link.partition("->")
        ip = IP(data)
        assert (ip.src, ip.dst) == (address[src], address[dst]) and len(data) <= min(snaplen, meta.wirelen), link
        stamp = ((meta.tshigh << 32) | meta.tslow) / meta.tsresol
        assert stamp >= last.get(link, 0.0), link  # one link's packets in the order the emulator took them
        last[link] = stamp
        (comment,) = meta.comments
        fates.setdefault(link, Counter())[comment.decode().split()[0]] += 1
    assert set(fates) == set(netem["links"]), (set(fates) ^ set(netem["links"]))
    for link, counted in netem["links"].items():
        got = fates[link]
        assert sum(got.values()) == counted["packets"], (link, got, counted)
        assert {f: got[f] for f in _FATE_COUNTERS} == {f: counted.get(c, 0) for f, c in _FATE_COUNTERS.items()}, \
            (link, got, counted)
    assert netem["pcap"]["packets"] == sum(sum(c.values()) for c in fates.values())
    return fates


def _published(tr, sender: str, below: int) -> set[int]:
    """The sequence numbers of the states ``sender`` published before step ``below``, from the
    trace (a state's sequence number is its step's: ``seq = step``)."""
    return {int(k) for k in tr.states[sender].steps if int(k) < below}


def _ok_but_for_the_host(summary: dict) -> bool:
    """``ok``, or ``degraded`` with every reason the host's (the judge says "the run measured the
    host": a wall-clock run's late steps or late field replies that its plan cannot explain)."""
    return summary["status"] == "ok" or (summary["status"] == "degraded" and bool(summary["reasons"])
                                         and all("the run measured the host" in why for why in summary["reasons"]))


def _capture_protocols(out: Path) -> dict[int, int]:
    """IP protocol number -> the packets of that protocol on the agent-to-agent links of a run's capture."""
    from collections import Counter

    from scapy.utils import RawPcapNgReader

    seen = Counter()
    for data, meta in RawPcapNgReader(str(out / "packets.pcapng")):
        src, _, dst = meta.ifname.decode().partition("->")
        if src in "012" and dst in "012":
            seen[data[9]] += 1
    return dict(seen)


def _agent_links(trace_path: Path):
    """Per agent-to-agent link: (sent, received seqs, delays in s) from the trace."""
    tr = read_trace(trace_path)
    out = {}
    for dst, rows in tr.received.items():
        for row in rows:
            if row.sender in "012" and dst in "012" and row.sender != dst:
                out.setdefault((row.sender, dst), []).append(row)
    return tr, out


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_over_tcp_and_quic_packet_loss_becomes_delay_and_over_udp_lost_messages(tmp_path):
    """The issue's check: 50 ms + 10 % packet loss each way on the agents' links, over TCP, UDP
    and QUIC."""
    _needs_root()
    duration, last = 8.0, 80
    with ThreadPoolExecutor(3) as pool:  # side by side: each run has namespaces and a subnet of its own
        tcp_run = pool.submit(_run, tmp_path, "tcp", "packet-lossy", "--duration", str(duration))
        udp_run = pool.submit(_run, tmp_path, "udp", "packet-lossy", "--duration", str(duration),
                              "--transport", "udp", "--insecure", "--no-pcap")
        quic_run = pool.submit(_run, tmp_path, "quic", "packet-lossy", "--duration", str(duration),
                               "--transport", "quic")
        (tcp, tcp_out), (udp, udp_out), (quic, quic_out) = tcp_run.result(), udp_run.result(), quic_run.result()
    # ok, or degraded by the host alone: three packet runs side by side, beside the suite's other
    # workers, once put a field reply of each agent past its deadline (docs/testing.md)
    assert _ok_but_for_the_host(tcp) and tcp["emulation"] == "packet", tcp["reasons"]
    # the capture: every packet of every link with its fate, as the emulator counted them
    fates = _check_capture(tcp_out, tcp["netem"], snaplen=256)
    assert all(fates[f"{a}->{b}"]["lost"] > 0 for a in "012" for b in "012" if a != b)
    assert not (udp_out / "packets.pcapng").exists() and "pcap" not in udp["netem"]
    # the recorder's links are unfaulted, but UDP is best effort: a datagram meeting a full socket
    # buffer or device queue on the way is gone (a report is one datagram of several IP
    # fragments). Then the run says so, and that is all it may say. (The misses once seen here
    # were Zenoh's shared memory, which carried the reports past the links: docs/robustness.md.)
    missed = (udp["reason"] or "").removeprefix("trace incomplete: ").split("; ")
    assert udp["emulation"] == "packet" and (udp["status"] == "ok" or (
        udp["status"] == "degraded" and udp["reason"].startswith("trace incomplete: ")
        and all(re.fullmatch(r"the trace holds \d+ of the \d+ step rows agent [012] sent", m) for m in missed))), \
        udp["reason"]
    for summary in (tcp, udp):
        assert summary["netem"]["realtime"] == f"SCHED_FIFO {WALL_PRIORITY}", summary["netem"]["realtime"]  # as root
        lost_packets = [summary["netem"]["links"][f"{a}->{b}"]["lost"] for a in "012" for b in "012" if a != b]
        assert all(n > 0 for n in lost_packets), lost_packets  # the emulator dropped packets on every agent link
    tr, links = _agent_links(tcp_out / "trace.mcap")
    for (a, b), rows in links.items():
        # over TCP no state is lost, only those still being retransmitted when the run ended (of
        # those its sender published: a step whose measurement failed publishes none)
        missing = _published(tr, a, last - 5) - {r.seq for r in rows}
        assert not missing, (a, b, sorted(missing))
    delays = sorted(r.recv_s - r.sent_s for rows in links.values() for r in rows)
    assert delays[len(delays) // 2] > 0.045 and delays[int(0.99 * len(delays))] > 0.1  # retransmissions: far above 50 ms
    _tr, links = _agent_links(udp_out / "trace.mcap")
    got = sum(len({r.seq for r in rows}) for rows in links.values())
    loss = 1 - got / (6 * (last + 1))
    assert 0.03 < loss < 0.25, loss  # ~10 % of the packets, i.e. of the (one-packet) states
    delays = sorted(r.recv_s - r.sent_s for rows in links.values() for r in rows)
    assert 0.045 < delays[len(delays) // 2] < 0.08  # near 50 ms: nothing retransmitted
    # QUIC: TLS 1.3 over UDP, authenticated as TCP's TLS is, and reliable as TCP is
    assert _ok_but_for_the_host(quic) and quic["security"] == "mutual TLS + ACL", quic["reasons"]
    protocols = _capture_protocols(quic_out)
    assert protocols.get(17, 0) > 500 and 6 not in protocols, protocols  # UDP (and ICMP at the start), no TCP
    tr, links = _agent_links(quic_out / "trace.mcap")
    for (a, b), rows in links.items():
        missing = _published(tr, a, last - 5) - {r.seq for r in rows}
        assert not missing, (a, b, sorted(missing))
    delays = sorted(r.recv_s - r.sent_s for rows in links.values() for r in rows)
    assert delays[len(delays) // 2] > 0.045 and delays[int(0.99 * len(delays))] > 0.1  # retransmissions


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_secured_udp_is_quic_datagrams_best_effort_and_authenticated(tmp_path):
    """``--transport udp`` without ``--insecure``: the states as QUIC's unreliable datagrams (on
    ``?mixed_rel=1`` endpoints, the rest on QUIC's stream), mutual TLS 1.3 and the run's ACL -- and
    the link faults act on the states as over plain UDP: lost, nothing retransmitted."""
    _needs_root()
    duration, last = 8.0, 80
    summary, out = _run(tmp_path, "udp", "packet-lossy", "--duration", str(duration), "--transport", "udp")
    missed = (summary["reason"] or "").removeprefix("trace incomplete: ").split("; ")
    assert summary["security"] == "mutual TLS + ACL" and (summary["status"] == "ok" or (
        summary["status"] == "degraded" and summary["reason"].startswith("trace incomplete: ")
        and all(re.fullmatch(r"the trace holds \d+ of the \d+ step rows agent [012] sent", m) for m in missed))), \
        summary["reason"]
    protocols = _capture_protocols(out)
    assert protocols.get(17, 0) > 500 and 6 not in protocols, protocols
    _tr, links = _agent_links(out / "trace.mcap")
    got = sum(len({r.seq for r in rows}) for rows in links.values())
    assert 0.03 < 1 - got / (6 * (last + 1)) < 0.25, got  # ~10 % of the (one-datagram) states
    delays = sorted(r.recv_s - r.sent_s for rows in links.values() for r in rows)
    assert 0.045 < delays[len(delays) // 2] < 0.08 and delays[int(0.99 * len(delays))] < 0.2  # none retransmitted


def _radio_packet_scenario(tmp_path: Path) -> Path:
    """radio-wide in packet mode, real time, 10 s, its radio a measured-style table (PER 1 at
    5 dB to 0 at 15 dB, 0.5 at 38 m: ~0.19 at the formation's 30 m) -- a PER of the distance
    alone, whatever a packet's size, which this test can then compute from the trace."""
    import tomllib

    from common.scenario import to_toml

    doc = tomllib.loads((ROOT / "deploy" / "scenarios" / "radio-wide.toml").read_text())
    doc["name"], doc["network"]["emulation"] = "radio-packet", "packet"
    doc["network"]["radio"].update({"error_model": "table", "table": [[5.0, 1.0], [15.0, 0.0]], "range_m": 38.0})
    doc["run"].update({"clock": "wall", "time_scale": 1.0, "duration": 10.0})
    path = tmp_path / "radio-packet.toml"
    path.write_text(to_toml(doc))
    return path


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_the_packet_plane_radio_loses_what_the_model_says_of_where_the_robots_are(tmp_path, capsys):
    """The link emulator learns the robots' positions from their states (relayed by the
    launcher) and loses each packet between two agents by the model: on every agent link the
    packets lost are within 4 sd of the model's count (3.3 over the six), the model's mean PER is
    the one this test computes from the trace's positions, and the positions it used were about
    a step old."""
    from common.scenario import load_scenario
    from common.views import RADIO_LINKS
    from tests.conftest import triseek_main

    _needs_root()
    path = _radio_packet_scenario(tmp_path)
    summary, out = _run(tmp_path, "radio", str(path), "--pcap-snaplen", "64")
    assert summary["status"] == "ok" and summary["emulation"] == "packet", summary["reasons"]
    fates = _check_capture(out, summary["netem"], snaplen=64)
    assert all(fates[f"{a}->{b}"]["radio-lost"] > 0 for a, b in RADIO_LINKS)
    scenario, tr = load_scenario(path), read_trace(out / "trace.mcap")
    rows = {r: tr.steps[r].columns() for r in "012"}
    # Which packet meets which of the radio's draws changes from run to run (acknowledgements,
    # retransmissions, keep-alives number them), so unlike the lockstep test's this count is a
    # fresh random draw each time: 4 sd on each link and 3.3 over the six keep a false alarm
    # below ~0.2 % a run (2.576 on each of six links would raise one in ~6 %).
    lost = expected = var = 0.0
    for a, b in RADIO_LINKS:
        got = summary["netem"]["links"][f"{a}->{b}"]
        # enough packets for the counts below to say something (a loaded host's TCP sends the same
        # states in fewer, fuller segments: docs/testing.md, *Failures seen*); the plan faults
        # nothing else
        assert got["radio_packets"] >= 100 and got["lost"] == 0, got
        assert abs(got["radio_lost"] - got["radio_lost_expected"]) <= 4.0 * got["radio_lost_sd"], got
        lost, expected, var = lost + got["radio_lost"], expected + got["radio_lost_expected"], var + got["radio_lost_sd"] ** 2
        n = min(rows[a]["step"].size, rows[b]["step"].size)
        d = np.hypot(rows[a]["x"][:n] - rows[b]["x"][:n], rows[a]["y"][:n] - rows[b]["y"][:n])
        per = np.mean([scenario.radio.per_of_frame(scenario.radio.snr_db(float(x)), 0) for x in d])
        assert 0.1 < per < 0.3 and abs(got["radio_per"] - per) < 0.02, (got, per)
        assert got["radio_age_p50_ms"] <= 2e3 * scenario.run.dt, got  # the last step's position, or the one before
    assert abs(lost - expected) <= 3.3 * var ** 0.5, (lost, expected, var ** 0.5)
    code, text, err = triseek_main(capsys, "review", str(out / "trace.mcap"))
    assert code == 0 and "radio link" in text and "position age" in text, err


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_router_and_clients_each_in_their_own_namespace(tmp_path):
    """The several-hosts layout on emulated links: router, field, recorder and agents each in a
    namespace, every message through the emulator."""
    _needs_root()
    summary, out = _run(tmp_path, "router", "paper-field1", "--emulation", "packet", "--layout", "router",
                        "--duration", "3")
    # ok, or degraded by the host alone: this 3 s wall-clock run has a budget of no deadline miss,
    # and while other tests' lockstep runs keep both cores busy with real-time processes, the
    # kernel gives the starved ordinary ones 50 ms of each second ahead of every SCHED_FIFO
    # process, this run's too (docs/testing.md, *Failures seen*)
    # (or a field reply after its deadline, which the judge likewise lays at the host's door: this
    # plan faults no query)
    assert _ok_but_for_the_host(summary), summary
    # every agent stepped to the run's end and measured most of its steps (a step whose field
    # reply came late is not published: agents.step.Agent.run), so the leader's last state in
    # the trace is its last step, or a step of the end it measured
    diags = read_trace(out / "trace.mcap").diags
    assert all(diags[r]["steps"] == 30 and diags[r]["field_failures"] <= 10 for r in "012"), diags
    assert summary["steps"] == 30 or (summary["status"] == "degraded" and summary["steps"] is not None
                                      and summary["steps"] >= 30 - diags["0"]["field_failures"]), (summary, diags)
    links = summary["netem"]["links"]
    assert {"0->router", "router->1", "field->router"} <= set(links)
    assert not any(a in "012" and b in "012" for a, _, b in (k.partition("->") for k in links))  # all via the router


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_a_sigkilled_packet_mode_launcher_leaves_no_namespace_or_process(tmp_path):
    _needs_root()
    out = tmp_path / "killed"
    proc = subprocess.Popen(TRISEEK + ["run", "packet-lossy", "--duration", "60", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    pids = []
    try:
        wait_for(lambda: (out / "processes.json").exists() and len(json.loads((out / "processes.json").read_text())) == 5
                 and (out / "netem.pid").exists(), 60, "the run's processes")
        wait_for(lambda: len(_ours(proc.pid)) == 5, 30, "the namespaces")
        # stepping (every agent's log says it started), so the trace holds states to finish with
        wait_for(lambda: all((out / f"agent{i}.log").exists() and "started (" in (out / f"agent{i}.log").read_text()
                             for i in "012"), 60, "the agents' start")
        time.sleep(1.5)
        pids = [p["pid"] for p in json.loads((out / "processes.json").read_text())]
        pids.append(int((out / "netem.pid").read_text()))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)

        def gone():
            return not _ours(proc.pid) and not still_running(pids)

        try:
            wait_for(gone, 60, "namespaces and processes of the killed run to go")
        except AssertionError:
            raise AssertionError(f"left after 60 s: namespaces {_ours(proc.pid)}, processes {still_running(pids)} of "
                                 f"{pids}") from None
    finally:
        kill_run(proc, out)
        for name in _ours(proc.pid):
            subprocess.run(["ip", "netns", "del", name], timeout=30)
        from deploy.run.launcher import remove_stale_keystores

        remove_stale_keystores()  # the killed launcher's (a next run would remove it too)
    assert read_trace(out / "trace.mcap").states["0"], "the recorder finished its trace"


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_netem_cleanup_removes_what_a_dead_launcher_left(tmp_path):
    _needs_root()
    dead = subprocess.Popen(["true"])
    dead.wait()
    name = f"{netns.PREFIX}{dead.pid}-0"
    subprocess.run(["ip", "netns", "add", name], check=True, timeout=30)
    try:
        done = subprocess.run(TRISEEK + ["netem", "cleanup"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert f"removed {name}" in done.stdout and not (netns.NETNS_DIR / name).exists()
    finally:
        if (netns.NETNS_DIR / name).exists():
            subprocess.run(["ip", "netns", "del", name], timeout=30)


@pytest.mark.root
@pytest.mark.packet
@pytest.mark.xdist_group(PACKET_GROUP)
def test_without_the_privilege_packet_mode_exits_2_with_one_line(tmp_path):
    _needs_root()  # as root, drop the two capabilities for the child
    done = subprocess.run(["setpriv", "--bounding-set", "-net_admin,-sys_admin", "--inh-caps", "-net_admin,-sys_admin",
                           *TRISEEK, "run", "packet-lossy", "--out", str(tmp_path / "x")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "CAP_NET_ADMIN" in lines[0] and "root" in lines[0], lines
