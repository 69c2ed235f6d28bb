"""What the host does to a run, measured beside it: stalled sleeps, the CPU cost of waking,
stolen CPU time, and the CPU of every thread of a run's processes."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np

from common import roster


def sleep_stalls(seconds: float = 10.0) -> dict:
    """How often this machine stalls a plain 1 ms sleep by more than 10 ms (a property of the VM)."""
    over = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t0 = time.perf_counter()
        time.sleep(0.001)
        over.append(time.perf_counter() - t0 - 0.001)
    over = np.array(over)
    return {"seconds": seconds, "stalls_over_10ms": int((over > 0.01).sum()), "max_stall_s": float(over.max())}


def wake_penalty(samples: int = 500) -> dict:
    """What this host does to code that has just woken: thread CPU of one small call, hot (back to
    back) and right after a 1 ms and a 3 ms sleep, for pure Python and for a tiny numpy call. On
    a VM whose idle CPU halts, code woken from a sleep runs far slower than hot code -- every
    message of a wall run wakes a sleeping process, so this is the host's share of its CPU."""
    x = np.array((90.0, 95.0))
    calls = {"python": lambda: sum(range(50)), "numpy": lambda: np.exp(-x * x)}
    out = {}
    for name, fn in calls.items():
        row = {}
        for label, pause in (("hot_us", 0.0), ("after_1ms_us", 0.001), ("after_3ms_us", 0.003)):
            total = 0.0
            for _ in range(samples):
                if pause:
                    time.sleep(pause)
                t0 = time.thread_time()
                fn()
                total += time.thread_time() - t0
            row[label] = 1e6 * total / samples
        out[name] = row
    return out


class ThreadCPU:
    """Samples the CPU time of every thread of a run's children (``processes.json`` in
    ``out``) twice a second while the run goes, keeping each thread's last reading: where an
    agent's CPU goes -- its Python main thread, its other Python threads (zenoh-python's callback
    dispatch, ours) and Zenoh's own Rust threads (named ``rx-*``, ``net-*``, ``acc-*``, ``tx-*``)."""

    def __init__(self, out):
        self.out = out
        self.last: dict[tuple[str, int], tuple[str, bool, float]] = {}  # (role, tid) -> (name, main, cpu s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="thread-cpu")

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5.0)

    def _loop(self) -> None:
        tick = os.sysconf("SC_CLK_TCK")
        while not self._stop.wait(0.5):
            try:
                children = json.loads((self.out / "processes.json").read_text())
            except (OSError, ValueError):
                continue
            for c in children:
                pid = c["pid"]
                try:
                    tids = os.listdir(f"/proc/{pid}/task")
                except OSError:
                    continue
                for tid in tids:
                    try:
                        stat = open(f"/proc/{pid}/task/{tid}/stat").read()
                    except OSError:
                        continue
                    name = stat[stat.index("(") + 1:stat.rindex(")")]
                    fields = stat[stat.rindex(")") + 2:].split()
                    self.last[(c["role"], int(tid))] = (name, int(tid) == pid, (int(fields[11]) + int(fields[12])) / tick)

    def by_role(self, steps: int) -> dict:
        """Per agent, ms of CPU per step in each group of threads."""
        out: dict = {}
        for (role, _tid), (name, main, cpu) in self.last.items():
            if not roster.is_agent(role):
                continue
            group = "main" if main else ("python" if name.startswith("python") else "zenoh")
            row = out.setdefault(role, {"main": 0.0, "python": 0.0, "zenoh": 0.0})
            row[group] += 1e3 * cpu / steps
        return {r: {k: round(v, 3) for k, v in row.items()} for r, row in sorted(out.items())}


def host_steal(since: tuple[int, int] | None = None):
    """The hypervisor's share of this VM's CPU time (``steal`` in ``/proc/stat``): with no
    argument, the counters now; with the counters of an earlier call, the fraction of CPU time
    stolen since then (the host, measured beside a run: stolen time slows every process of it)."""
    fields = [int(v) for v in open("/proc/stat").readline().split()[1:]]
    now = (fields[7] if len(fields) > 7 else 0, sum(fields[:8]))
    if since is None:
        return now
    total = now[1] - since[1]
    return (now[0] - since[0]) / total if total > 0 else 0.0
