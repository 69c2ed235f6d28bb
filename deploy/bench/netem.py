"""``triseek bench netem``: the link emulator's floor, capacity and delay accuracy, against a
plain veth pair measured in the same run (root).

Two namespaces linked by a veth pair (the baseline) and two more linked through the emulator
(:mod:`deploy.netem.emulator`, one TUN device each); a UDP echo measures the round trip on each, a
UDP flood the packets per second each carries and the emulator's CPU per packet (with and without
its capture, ``packets.pcapng``), and a link with a 50 ms delay how close the emulated delay is to
what was asked.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ECHO_PORT = 9999


def _echo(addr: str, seconds: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((addr, ECHO_PORT))
    s.settimeout(0.5)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, peer = s.recvfrom(2048)
        except socket.timeout:
            continue
        if data == b"bye":
            break
        s.sendto(data, peer)
    return 0


def _ping(addr: str, samples: int) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(1.0)
    rtts, lost = [], 0
    for i in range(samples):
        tag = str(i).encode().ljust(64, b".")  # about a state's size
        t0 = time.perf_counter()
        s.sendto(tag, (addr, ECHO_PORT))
        try:
            while s.recvfrom(2048)[0] != tag:
                pass
            rtts.append(time.perf_counter() - t0)
        except socket.timeout:
            lost += 1
    s.sendto(b"bye", (addr, ECHO_PORT))
    print(json.dumps({"rtts": rtts, "lost": lost}))
    return 0


def _sink(addr: str, seconds: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.bind((addr, ECHO_PORT + 1))
    s.settimeout(0.5)
    n, first, last = 0, None, None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            s.recv(2048)
        except socket.timeout:
            if n:
                break
            continue
        now = time.perf_counter()
        first = first or now
        last = now
        n += 1
    print(json.dumps({"received": n, "seconds": (last - first) if n > 1 else None}))
    return 0


def _flood(addr: str, seconds: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    payload = b"x" * 64
    n = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(100):
            try:
                s.sendto(payload, (addr, ECHO_PORT + 1))
                n += 1
            except OSError:  # a full queue: the flood is faster than the link
                pass
    print(json.dumps({"sent": n}))
    return 0


def _in(ns: str, *args: str) -> list[str]:
    return ["ip", "netns", "exec", ns, sys.executable, "-m", "deploy.bench.netem", *args]


def _measure(ns_a: str, ns_b: str, addr_b: str, samples: int, flood_s: float, cpu_pid: int | None = None) -> dict:
    """Round trip a -> b -> a (UDP echo) and a flood a -> b."""
    echo = subprocess.Popen(_in(ns_b, "--echo", addr_b, "60"))
    try:
        time.sleep(0.3)
        out = subprocess.run(_in(ns_a, "--ping", addr_b, str(samples)), capture_output=True, text=True, timeout=120)
        ping = json.loads(out.stdout)
    finally:
        echo.kill()
        echo.wait(10)
    rtts = sorted(ping["rtts"])
    sink = subprocess.Popen(_in(ns_b, "--sink", addr_b, str(flood_s + 5)), stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.3)
        cpu0 = _cpu(cpu_pid)
        flood = json.loads(subprocess.run(_in(ns_a, "--flood", addr_b, str(flood_s)), capture_output=True, text=True,
                                          timeout=60).stdout)
        got = json.loads(sink.communicate(timeout=30)[0])
        cpu = _cpu(cpu_pid) - cpu0 if cpu_pid else None
    finally:
        if sink.poll() is None:
            sink.kill()
            sink.wait(10)
    rate = got["received"] / got["seconds"] if got["seconds"] else None
    return {"rtt_p50_ms": 1e3 * rtts[len(rtts) // 2], "rtt_p99_ms": 1e3 * rtts[int(0.99 * len(rtts))],
            "rtt_max_ms": 1e3 * rtts[-1], "echo_lost": ping["lost"], "flood_sent": flood["sent"],
            "flood_received": got["received"], "flood_packets_per_s": rate,
            **({"emulator_cpu_us_per_packet": 1e6 * cpu / max(1, got["received"])} if cpu is not None else {})}


def _cpu(pid: int | None) -> float:
    """Process ``pid``'s CPU time so far (s), to the nanosecond (``schedstat``; ``stat`` counts
    10 ms ticks, too coarse for a short flood)."""
    if not pid:
        return 0.0
    ns = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            ns += int(Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()[0])
        except FileNotFoundError:  # a thread that ended meanwhile (the emulator's live as long as it)
            pass
    return ns / 1e9


def run_netem(size: str = "full") -> dict:
    from common.scenario import to_toml
    from deploy.bench.core import sized
    from deploy.netem import netns
    from deploy.catalog import load
    from deploy.netem.control import EmulatorProcess
    from deploy.netem.pcap import DEFAULT_SNAPLEN, PCAP_FILE

    missing = netns.missing_privilege()
    if missing:
        return {"skipped": missing}
    samples, flood_s = sized(size, (3000, 3.0), (500, 1.0), (100, 0.5))
    pid = os.getpid()
    veth = {"a": f"{netns.PREFIX}{pid}-va", "b": f"{netns.PREFIX}{pid}-vb"}
    out: dict = {}
    netns.cleanup()
    try:
        netns.ip_batch([f"netns add {veth['a']}", f"netns add {veth['b']}",
                         f"link add tskva{pid % 10000} netns {veth['a']} type veth peer name tskvb{pid % 10000} "
                         f"netns {veth['b']}"], "making the veth baseline")
        for side, host in (("a", 1), ("b", 2)):
            dev = f"tskv{side}{pid % 10000}"
            netns.ip_batch(["link set lo up", f"addr add 10.199.0.{host}/24 dev {dev}", f"link set {dev} up"],
                            "configuring the veth baseline", veth[side])
        out["veth"] = _measure(veth["a"], veth["b"], "10.199.0.2", samples, flood_s)
        base = load("paper-field1").raw
        cases = (("emulator", None, False), ("emulator_pcap", None, True),
                 ("emulator_50ms", {"links": [{"from": "0", "to": "1", "delay": 0.05}]}, False))
        for label, faults, capture in cases:
            with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
                doc = json.loads(json.dumps(base))
                doc["run"].update(clock="wall", time_scale=1.0)
                doc.setdefault("network", {})["emulation"] = "packet"
                if faults:
                    doc["faults"] = faults
                (Path(tmp) / "scenario.toml").write_text(to_toml(doc))
                net = netns.choose_subnet(pid)
                nodes = netns.plan_nodes(["launcher", "0", "1"], pid, net)
                nodes.pop("launcher")
                netns.create(nodes)
                emu = None
                try:
                    pcap = {"path": str(Path(tmp) / PCAP_FILE), "snaplen": DEFAULT_SNAPLEN} if capture else None
                    emu = EmulatorProcess({"scenario": str(Path(tmp) / "scenario.toml"), "prefix_len": net.prefixlen,
                                           "nodes": [vars(n) for n in nodes.values()], "pcap": pcap}, tmp)
                    emu.wait_ready(30)
                    emu.start_at(time.time())
                    out[label] = _measure(nodes["0"].netns, nodes["1"].netns, nodes["1"].address,
                                          samples if not faults else min(samples, 400), flood_s if not faults else 0.5,
                                          emu.proc.pid)
                finally:
                    if emu is not None:
                        final = emu.stop()
                        if capture and final and final.get("pcap") and label in out:
                            out[label]["pcap_bytes_per_packet"] = final["pcap"]["bytes"] / max(1, final["pcap"]["packets"])
                    netns.remove(nodes)
    finally:
        netns.remove({k: netns.Node(k, v, "", "") for k, v in veth.items()})
    e, v = out["emulator"], out["veth"]
    out["floor_rtt_p50_over_veth"] = e["rtt_p50_ms"] / v["rtt_p50_ms"]
    out["floor_added_per_hop_us"] = 1e3 * (e["rtt_p50_ms"] - v["rtt_p50_ms"]) / 2
    if e["flood_packets_per_s"] and v["flood_packets_per_s"]:
        out["capacity_over_veth"] = e["flood_packets_per_s"] / v["flood_packets_per_s"]
    c = out["emulator_pcap"]
    if c.get("emulator_cpu_us_per_packet") and e.get("emulator_cpu_us_per_packet"):
        # packets.pcapng: what writing each packet with its fate costs the emulator, beside it without
        out["capture_cpu_us_per_packet"] = c["emulator_cpu_us_per_packet"] - e["emulator_cpu_us_per_packet"]
        out["capture_cpu_over_plain"] = c["emulator_cpu_us_per_packet"] / e["emulator_cpu_us_per_packet"]
    d = out["emulator_50ms"]
    out["delay_50ms_error_p50_ms"] = d["rtt_p50_ms"] - 50.0 - e["rtt_p50_ms"]
    return out


if __name__ == "__main__":
    mode, addr, arg = sys.argv[1], sys.argv[2], sys.argv[3]
    fn = {"--echo": lambda: _echo(addr, float(arg)), "--ping": lambda: _ping(addr, int(arg)),
          "--sink": lambda: _sink(addr, float(arg)), "--flood": lambda: _flood(addr, float(arg))}[mode]
    sys.exit(fn())
