"""``python -m tests.stress.step_profile [SCENARIO] [--role R] [--duration S] [run flags]``: where
one agent's main thread spends a lockstep step.

Runs ``triseek run SCENARIO --duration S --json`` with a ``sitecustomize`` on the children's path
that, in agent ``R``'s process alone, wraps the functions of :data:`WRAPPED` to add up their
main-thread CPU (``time.thread_time``, inclusive: a row contains the rows it calls), then prints
each as microseconds per step. A developer's tool (docs/benchmarks.md), not part of the suite.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: ``(module, attribute path, label)``: what is timed.
WRAPPED = (
    ("agents.drive.lockstep", "LockstepAgent.run", "run (all)"),
    ("agents.drive.lockstep", "LockstepAgent._instant", "instants"),
    ("agents.drive.lockstep", "Arrivals.take", "taking the peers' states"),
    ("agents.step", "Agent.on_message", "  their decode and checks"),
    ("common.keys", "state_on", "    keys.state_on"),
    ("common.io.netem", "LinkLayer.answer", "the field query's rule"),
    ("common.io.transport", "ZenohTransport.query", "  Zenoh get"),
    ("agents.drive.lockstep", "LockstepAgent._run_ahead", "publishing ahead"),
    ("common.messages", "encode", "  encode (every message)"),
    ("common.io.transport", "ZenohTransport.publish", "  Zenoh put (every message)"),
    ("agents.step", "Agent._velocity", "the law"),
    ("agents.step", "Agent._measurement", "the sample's decode"),
    ("agents.step", "Agent.flush_report", "reports"),
)
_ENV = "TRISEEK_STEP_PROFILE"  # "<role>:<output file>", set for the run's processes


def install() -> None:
    """Called by the ``sitecustomize`` in every process of the run: in agent ``role`` only, wrap
    :data:`WRAPPED` once its driver is imported, and write the sums at exit."""
    role, out = os.environ[_ENV].split(":", 1)
    argv = sys.orig_argv
    if not ("agents" in argv and "--id" in argv and argv[argv.index("--id") + 1] == role):
        return
    sums: dict[str, list] = {}
    main = threading.main_thread()

    def wrap(owner, name: str, label: str) -> None:
        fn = getattr(owner, name)

        def timed(*a, **kw):
            if threading.current_thread() is not main:
                return fn(*a, **kw)
            t0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                s = sums.setdefault(label, [0, 0.0])
                s[0] += 1
                s[1] += time.thread_time() - t0

        setattr(owner, name, timed)

    def wrap_all() -> None:
        for module, path, label in WRAPPED:
            owner = importlib.import_module(module)
            *outer, name = path.split(".")
            for part in outer:
                owner = getattr(owner, part)
            wrap(owner, name, label)

    import builtins
    real_import = builtins.__import__

    def hook(name, *args, **kwargs):
        module = real_import(name, *args, **kwargs)
        if name == "agents.drive.lockstep" and hasattr(sys.modules.get(name), "LockstepAgent"):
            builtins.__import__ = real_import
            wrap_all()
        return module

    builtins.__import__ = hook
    atexit.register(lambda: Path(out).write_text(json.dumps(sums)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.stress.step_profile", description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="paper-field1")
    parser.add_argument("--role", default="1", help="the agent profiled")
    parser.add_argument("--duration", type=float, default=500.0)
    args, extra = parser.parse_known_args(argv)
    root = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="triseek-step-profile-") as tmp:
        tmp = Path(tmp)
        (tmp / "sitecustomize.py").write_text(
            "import os\nif os.environ.get(%r):\n    from tests.stress.step_profile import install\n    install()\n" % _ENV)
        out = tmp / "sums.json"
        env = {**os.environ, _ENV: f"{args.role}:{out}",
               "PYTHONPATH": os.pathsep.join([str(tmp), str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
        run = subprocess.run([sys.executable, "-m", "deploy.cli", "run", args.scenario, "--duration", str(args.duration),
                              "--json", "--out", str(tmp / "run"), *extra], env=env, cwd=root, capture_output=True,
                             text=True, timeout=1800)
        if run.returncode != 0 or not out.exists():
            print(f"the run failed (exit {run.returncode}): {run.stderr.strip()[-2000:]}", file=sys.stderr)
            return 1
        summary, sums = json.loads(run.stdout), json.loads(out.read_text())
    if not sums:
        print(f"agent {args.role} ran none of the functions timed (not on the lockstep clock?)", file=sys.stderr)
        return 1
    steps = summary["steps"] or 1
    print(f"{args.scenario}, {args.duration:g} s, agent {args.role}: {summary['status']}, {steps} steps, "
          f"lockstep wall {summary.get('lockstep', {}).get('lockstep_wall_s', float('nan')):.2f} s")
    print(f"{'main-thread CPU, inclusive':34s} {'us/step':>8s} {'calls':>8s} {'us/call':>8s}")
    for _module, _path, label in WRAPPED:
        if label in sums:
            n, s = sums[label]
            print(f"{label:34s} {s / steps * 1e6:8.1f} {n:8d} {s / n * 1e6:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
