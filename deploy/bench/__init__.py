"""Benchmarks, each against a baseline measured in the same run (``triseek bench``).

- :mod:`~deploy.bench.core` -- in-process: the ideal solve, the batch RK4, the LMI solve;
- :mod:`~deploy.bench.trace` -- the recorder and ``review --json`` on a whole trace;
- :mod:`~deploy.bench.reading` -- the summary's and the review's memory and time per simulated hour;
- :mod:`~deploy.bench.bare` -- bare Zenoh, the baseline of the distributed figures: a ping-pong
  between two processes and a run's traffic at a run's pace;
- :mod:`~deploy.bench.host` -- what the host does to a run: stalled sleeps, waking, stolen CPU,
  the CPU of each thread;
- :mod:`~deploy.bench.system` -- the whole system as real processes: lockstep, wall clock by
  time_scale, secured against ``--insecure``;
- :mod:`~deploy.bench.sweeps` -- the degradation sweep's speed;
- :mod:`~deploy.bench.netem` -- the packet emulator against a veth pair (root).

Each name below is imported from its module on first use, so that the benchmarks' helper
processes (``python -m deploy.bench.netem`` in a namespace, ``-m deploy.bench.bare``) import only
their own module before they answer.
"""

import importlib

#: Every public name of the benchmarks, by the module that defines it.
_HOMES = {
    "SIZES": "core", "median_time": "core", "pings": "core", "run_core": "core", "run_seconds": "core", "sized": "core",
    "run_trace": "trace",
    "run_reading": "reading",
    "RAW_ROLES": "bare", "RAW_RUN_ID": "bare", "ping_pong": "bare", "raw_run": "bare",
    "ThreadCPU": "host", "host_steal": "host", "sleep_stalls": "host", "wake_penalty": "host",
    "run_distributed": "system", "run_lockstep": "system", "run_security": "system",
    "run_sweeps": "sweeps",
    "run_netem": "netem",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
