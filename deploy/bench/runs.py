"""The benchmarks' entry points under their old module name, kept only until ``deploy/cli``
imports them from :mod:`deploy.bench`."""

from deploy.bench.core import run_core
from deploy.bench.sweeps import run_sweeps
from deploy.bench.system import run_distributed, run_lockstep, run_security
from deploy.bench.trace import run_trace

__all__ = ["run_core", "run_distributed", "run_lockstep", "run_security", "run_sweeps", "run_trace"]
