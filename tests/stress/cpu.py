"""``pytest -p tests.stress.cpu``: each test's CPU seconds (its process's and its waited-for
children's, from ``getrusage``; setup, call and teardown together) appended to
``runs/suite/cpu-<worker>.tsv`` (the test process's own, and its children's); ``python -m tests.stress.cpu`` sums them per module and lists
the costliest tests. A child still running when its test ends is counted in a later test."""

from __future__ import annotations

import os
import resource
import sys
from collections import defaultdict
from pathlib import Path

import pytest

OUT = Path(__file__).resolve().parents[2] / "runs" / "suite"


def _cpu() -> tuple[float, float]:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    s0, c0 = _cpu()
    yield
    OUT.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(OUT / f"cpu-{worker}.tsv", "a") as f:
        s1, c1 = _cpu()
        f.write(f"{item.nodeid}\t{s1 - s0:.2f}\t{c1 - c0:.2f}\n")


def main() -> int:
    per_test: dict[str, float] = {}
    own: dict[str, float] = {}
    for path in OUT.glob("cpu-*.tsv"):
        for line in path.read_text().splitlines():
            node, s, c = line.rsplit("\t", 2)
            per_test[node], own[node] = float(s) + float(c), float(s)
    per_module: dict[str, float] = defaultdict(float)
    for node, s in per_test.items():
        per_module[node.split("::")[0]] += s
    print(f"{sum(per_test.values()):.1f} CPU s in {len(per_test)} tests, {sum(own.values()):.1f} of them "
          "in the test processes themselves")
    for mod, s in sorted(per_module.items(), key=lambda kv: -kv[1])[:25]:
        print(f"{s:7.1f}  {mod}")
    print()
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    print("\n  total    own  test")
    for node, s in sorted(per_test.items(), key=lambda kv: -kv[1])[:n]:
        print(f"{s:7.2f} {own[node]:6.2f}  {node}")
    print("\n  own: the tests' own process")
    for node, s in sorted(own.items(), key=lambda kv: -kv[1])[:n]:
        print(f"{s:7.2f}  {node}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
