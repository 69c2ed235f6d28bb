"""Helpers for tests of the wire: real Zenoh sessions on loopback, random free ports."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from common.io.transport import zenoh_config
from deploy.run.topology import free_port


def loopback_pair():
    """Two peer sessions on 127.0.0.1 (multicast scouting off), the second connected to the first."""
    import zenoh

    port = free_port()
    a = zenoh.open(zenoh_config(None, "peer", [], [f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(zenoh_config(None, "peer", [f"tcp/127.0.0.1:{port}"], []))
    return a, b


def kill_run(proc: subprocess.Popen | None, out: Path | None) -> None:
    """Stop a ``triseek run`` and every child it recorded in processes.json, by PID."""
    pids = []
    if out is not None and (out / "processes.json").exists():
        try:
            pids = [p["pid"] for p in json.loads((out / "processes.json").read_text())]
        except (ValueError, KeyError):
            pids = []
    if out is not None and (out / "netem.pid").exists():  # the packet-level link emulator
        pids += [int(p) for p in (out / "netem.pid").read_text().split() if p.isdigit()]
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(10)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def still_running(pids) -> list[int]:
    """Those of ``pids`` that still run (a zombie does not: its parent is gone, init reaps it)."""
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(")")[1].split()[0] != "Z":
                    alive.append(pid)
        except (FileNotFoundError, ProcessLookupError):
            continue
    return alive


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
