"""Fuzzed scenario files: every command that reads one exits 0, or 2 with one line naming the file.

A few hundred seeded mutations of ``paper-field1.toml`` -- wrong types, NaN and infinities, extreme
numbers, missing and unknown keys, bad names, stiff gains, bit flips, binary garbage, deep nesting,
files too big or empty, a directory, a FIFO, a symlink loop -- each given to ``triseek ideal``,
``triseek bound`` and ``triseek run``. Two worker processes (started once: importing numpy, scipy
and cvxpy per case would take most of the minute) call :func:`deploy.cli.main` case after case
with stdout and stderr captured, Python's and the C libraries', under a per-case alarm; the test
process kills a worker that does not answer within a hard limit and starts another.

``run`` takes its real path up to the launch: arguments, overrides, the run folder and its
``scenario.toml``, which the worker then runs for one simulated second in the in-process world
(the agents' and field service's own code, on an in-memory bus) instead of starting processes,
so a scenario accepted by validation but fatal to the agents shows. The worker's working
directory is a few folders deep: anything a run writes outside ``runs/`` there is caught.

Each case is judged:

- ``traceback``: an exception escaped ``main`` (a user sees a traceback);
- ``hang``: no answer within the per-case limit;
- ``wrong``: another exit code; not exactly one line on stderr after exit 2, or a line that does
  not name the file; stderr on exit 0 (e.g. a numpy ``RuntimeWarning``); ``--json`` output that
  is not strict JSON (``NaN``); exit 0 for a file that cannot be valid (NaN for a number, a
  missing required key, an unknown key, a bad name, garbage) or exit 2 for one that is; a run
  that wrote outside ``runs/`` or left a run folder behind after refusing.

``TRISEEK_FUZZ_SEED`` and ``TRISEEK_FUZZ_CASES`` change the seed and the number of cases.
"""

from __future__ import annotations

import io
import json
import math
import os
import queue
import random
import select
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

from tests.conftest import ROOT, SCENARIOS

SEED = int(os.environ.get("TRISEEK_FUZZ_SEED", "13"))
CASES = int(os.environ.get("TRISEEK_FUZZ_CASES", "300"))
WORKERS = 2
#: Per invocation: the CPU seconds the worker may spend on it (a "hang": work without end, which
#: the process's own CPU time measures whatever the host's load), and the wall seconds before
#: the test kills a worker that stopped answering (a hang that spends no CPU: a wait without end).
SOFT_LIMIT_S = 8.0
HARD_LIMIT_S = 120.0
#: The whole fuzz; beyond it the remaining invocations are not run and the test fails.
TOTAL_LIMIT_S = 900.0
#: Address space of a worker (about 0.6 GB after its imports).
WORKER_MEMORY_BYTES = 4 << 30
#: Simulated seconds given with --duration (the ideal solve and the in-process run stay short).
DURATION = "1"

BASE_TEXT = (SCENARIOS / "paper-field1.toml").read_text()

#: Keys that may be absent from a scenario (their removal leaves a valid file).
OPTIONAL = {("field", "source"), ("formation", "orientation"), ("run", "clock")}
#: Leaves that must be numbers > 0 (0 or less can never be valid there).
POSITIVE = {("run", "duration"), ("run", "dt"), ("run", "time_scale"), ("gains", "k0"), ("gains", "k1"),
            ("gains", "k2"), ("field", "terms", 0, "amplitude")}

BAD_NAMES = ["a b", "a/b", "*", "#", "../../../x", "..", ".", ".hidden", "x" * 300, "x" * 65, "", "a\nb",
             "a$b", "a?b", "é", "a\\b", "a:b", "con\x00", "~", "-"]
GOOD_NAMES = ["a", "A-1_b.c", "x" * 64, "paper-field1.v2", "_x"]


# -- the worker ---------------------------------------------------------------------------------


class _CaseTimeout(BaseException):
    """Raised by the per-case alarm; a BaseException so no ``except Exception`` of the code swallows it."""


def _worker() -> None:
    """Run requests ``{"argv": [...]}`` read from stdin, one JSON answer per line on the original stdout."""
    import contextlib
    import resource
    import signal
    import tempfile
    import traceback
    import warnings

    import cvxpy  # noqa: F401 -- imported up front: the per-case limit is for the case, not for imports
    import scipy.integrate  # noqa: F401
    import scipy.optimize  # noqa: F401

    import deploy.cli
    import deploy.run.launcher
    import deploy.netem.netns
    from agents.inproc import run_inproc
    from common.scenario import load_scenario

    class FakeLauncher:
        """The launch step of ``triseek run``: the prepared scenario read back as every process
        reads it, and run for its (short) duration in the in-process world."""

        def __init__(self, scenario, scenario_file, out_dir, **_):
            self.scenario_file, self.out_dir = scenario_file, out_dir

        def run(self):
            run = run_inproc(load_scenario(self.scenario_file))
            # the summary's shape: the run's verdict, then what only a launcher knows
            summary = {"trace": str(self.out_dir / "trace.mcap"), **run.verdict.as_dict(),
                       "final_error_m": run.final_error_m, "processes": []}

            class Result:
                exit_code = 0

            Result.summary = summary
            return Result

    deploy.run.launcher.Launcher = FakeLauncher
    deploy.netem.netns.missing_privilege = lambda: None  # nothing is started: packet scenarios pass the launch check
    warnings.simplefilter("always", RuntimeWarning)  # as in a fresh process, every case shows its warnings

    def on_alarm(_signum, _frame):
        raise _CaseTimeout

    signal.signal(signal.SIGPROF, on_alarm)
    # a case that allocates without limit fails in this worker (MemoryError), not on the shared machine
    resource.setrlimit(resource.RLIMIT_AS, (WORKER_MEMORY_BYTES, WORKER_MEMORY_BYTES))
    cwd = Path(sys.argv[1])
    cwd.mkdir(parents=True, exist_ok=True)
    os.chdir(cwd)
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    fd_out, fd_err = os.dup(1), os.dup(2)
    for line in sys.stdin:
        req = json.loads(line)
        out, err = io.StringIO(), io.StringIO()
        code, tb = None, None
        with tempfile.TemporaryFile() as c_level:  # what C code writes to fds 1 and 2
            os.dup2(c_level.fileno(), 1)
            os.dup2(c_level.fileno(), 2)
            t0, cpu0 = time.monotonic(), time.process_time()
            try:
                signal.setitimer(signal.ITIMER_PROF, req["limit"])
                with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                    code = deploy.cli.main(req["argv"])
            except _CaseTimeout:
                code = "hang"
            except SystemExit as e:
                code = e.code
            except BaseException:
                tb = traceback.format_exc()
            finally:
                signal.setitimer(signal.ITIMER_PROF, 0)
                wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
                sys.stdout.flush(), sys.stderr.flush()
                os.dup2(fd_out, 1)
                os.dup2(fd_err, 2)
            c_level.seek(0)
            c_text = c_level.read().decode("utf-8", "replace")
        answers.write(json.dumps({"code": code, "stdout": out.getvalue(), "stderr": err.getvalue() + c_text,
                                  "traceback": tb, "wall": wall, "cpu": cpu}) + "\n")


class _Worker:
    """One worker process, restarted after a hard timeout."""

    def __init__(self, cwd: Path):
        self.cwd = cwd
        self.proc = None
        self.buffer = b""

    def start(self) -> None:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from tests.test_fuzz_scenarios import _worker; _worker()", str(self.cwd)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT, env=env)
        self.buffer = b""

    def call(self, argv: list[str], first: bool) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self.start()
            first = True
        self.proc.stdin.write((json.dumps({"argv": argv, "limit": SOFT_LIMIT_S}) + "\n").encode())
        self.proc.stdin.flush()
        # the first call also waits for the imports
        deadline = time.monotonic() + HARD_LIMIT_S + (60.0 if first else 0.0)
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self.stop()
                return {"code": "hang", "stdout": "", "stderr": "", "traceback": None, "wall": HARD_LIMIT_S, "cpu": 0.0}
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                self.stop()
                return {"code": "died", "stdout": "", "stderr": "", "traceback": None, "wall": 0.0, "cpu": 0.0}
            self.buffer += chunk
        line, _, self.buffer = self.buffer.partition(b"\n")
        return json.loads(line)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=30)
            self.proc.stdin.close()
            self.proc.stdout.close()
        self.proc = None


# -- the cases ------------------------------------------------------------------------------------


class Case:
    """A scenario file (or something at its path) and what it must give: ``valid`` is True (every
    command exits 0), False (every command exits 2) or None (either)."""

    def __init__(self, kind: str, detail: str, valid: bool | None):
        self.kind, self.detail, self.valid = kind, detail, valid
        self.path: Path | None = None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(e)}" for k, e in v.items()) + " }"
    return v.isoformat()  # dates and times


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() and c.isascii() or c in "_-" for c in k) else json.dumps(k)


def _to_toml(doc: dict) -> str:
    """Any document as TOML (every table inline: valid whatever was mutated)."""
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in doc.items())


def _leaves(doc, prefix=()):
    """Paths of every scalar and every list (with its elements) in ``doc``."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        path = prefix + (k,)
        if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
            yield from _leaves(v, path)
        else:
            yield path
            if isinstance(v, list):
                yield from _leaves(v, path)


def _tables(doc, prefix=()):
    yield prefix
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
            yield from _tables(v, prefix + (k,))


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def _set(doc, path, value):
    _get(doc, path[:-1])[path[-1]] = value


def _copy():
    return tomllib.loads(BASE_TEXT)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _structured(rng: random.Random) -> tuple[Case, dict]:
    """A TOML document: paper-field1 with one mutation."""
    import datetime

    doc = _copy()
    leaves = list(_leaves(doc))
    kind = rng.choice(["type", "type", "nonfinite", "extreme", "extreme", "extreme", "missing", "unknown", "name",
                       "stiff", "stiff", "valid", "network", "faults"])
    if kind == "type":
        path = rng.choice(leaves)
        old = _get(doc, path)
        if isinstance(old, str):
            new = rng.choice([1, 2.5, True, [1, 2], {"a": 1}, datetime.date(2024, 1, 1)])
        elif isinstance(old, list):
            new = rng.choice([1.0, "x", [1.0], [1.0, 2.0, 3.0], [[1.0, 2.0]], ["a", "b"], [True, False], {"x": 1.0}])
            if len(old) == 2 and isinstance(old[0], list):  # a matrix
                new = rng.choice([new, [[1.0, 0.0]], [[1.0, 0.0], [0.0]], [[1.0, "a"], [0.0, 1.0]]])
        else:
            new = rng.choice(["1.0", True, False, [1.0], {"v": 1.0}, datetime.datetime(2024, 1, 1, 12, 0),
                              datetime.time(1, 2, 3), ""])
        _set(doc, path, new)
        return Case(kind, f"{'.'.join(map(str, path))} = {new!r}", False), doc
    if kind == "nonfinite":
        path = rng.choice([p for p in leaves if _is_number(_get(doc, p))])
        new = rng.choice([math.nan, math.inf, -math.inf])
        _set(doc, path, new)
        return Case(kind, f"{'.'.join(map(str, path))} = {new}", False), doc
    if kind == "extreme":
        path = rng.choice([p for p in leaves if _is_number(_get(doc, p))])
        new = rng.choice([0, -0.0, -1, 1e-300, 5e-324, 1e-9, 1e6, 1e12, 1e300, 1.7976931348623157e308, 10**400,
                          -10**400, 2**63, 2**64 + 1, -2.5e300])
        _set(doc, path, new)
        out_of_range = isinstance(new, int) and not -2**63 <= new < 2**63  # TOML integers are 64-bit
        nonpositive = path in POSITIVE and not new > 0
        return Case(kind, f"{'.'.join(map(str, path))} = {new!r}"[:120],
                    False if out_of_range or nonpositive else None), doc
    if kind == "missing":
        candidates = [p for p in leaves + list(_tables(doc)) if p]
        path = rng.choice(candidates)
        parent = _get(doc, path[:-1])
        if isinstance(parent, list):
            parent.pop(path[-1])
        else:
            del parent[path[-1]]
        return Case(kind, f"without {'.'.join(map(str, path))}", None if path in OPTIONAL else False), doc
    if kind == "unknown":
        path = rng.choice([p for p in _tables(doc) if not p or isinstance(_get(doc, p), dict)])
        _get(doc, path)[rng.choice(["zz", "colour", "K1", "Duration", "source2", "noise_std"])] = rng.choice(
            [1.0, "x", [1.0, 2.0], {"a": 1.0}])
        return Case(kind, f"unknown key in [{'.'.join(map(str, path))}]", False), doc
    if kind == "name":
        if rng.random() < 0.8:
            doc["name"] = rng.choice(BAD_NAMES)
            return Case(kind, f"name = {doc['name']!r}"[:120], False), doc
        doc["name"] = rng.choice(GOOD_NAMES)
        return Case(kind, f"name = {doc['name']!r}", True), doc
    if kind == "stiff":
        return _stiff(rng, doc)
    if kind == "network":
        net = {"staleness": rng.choice([1e308, 1e300, 1e9, 0.05, 30.0, math.inf, -1.0]),
               "min_sine": rng.choice([0.0, 0.5, 0.999999, 1.0, -0.1, 1e-300]),
               "estimator": rng.choice(["latest", "aligned", "none"]),
               "gradient": rng.choice(["local", "leader", "x"])}
        doc["network"] = {k: v for k, v in net.items() if rng.random() < 0.6}
        noise = rng.choice([None, 0.0, 0.01, 1e3, 1e300, -1.0, math.nan])
        if noise is not None:
            doc["field"]["noise"] = {"std": noise}
        bad = (doc["network"].get("staleness", 1.0) in (1e308, math.inf, -1.0)  # 1e308 / dt overflows
               or doc["network"].get("min_sine", 0.0) in (1.0, -0.1)
               or doc["network"].get("estimator") == "none" or doc["network"].get("gradient") == "x"
               or not (noise is None or noise >= 0))
        return Case(kind, f"[network] {doc['network']}, noise {noise}", False if bad else None), doc
    if kind == "faults":
        link = {"from": rng.choice(["0", "1", "field", "*", "zz"]), "to": rng.choice(["0", "2", "*"]),
                "delay": rng.choice([0.0, 0.05, 1e300, -1.0, math.nan]), "loss": rng.choice([0.0, 0.1, 1.0, 2.0])}
        doc["faults"] = {"links": [link]}
        if rng.random() < 0.5:
            doc["faults"]["processes"] = [{"role": rng.choice(["1", "field", "zz"]), "action": "pause",
                                           "at": rng.choice([0.2, 1e300]), "duration": rng.choice([0.1, 1e300])}]
        return Case(kind, f"[faults] {doc['faults']}"[:160], None), doc
    # valid: changes every command must accept
    change = rng.choice(["k", "two-terms", "no-source", "orientation", "clock"])
    if change == "k":
        doc["gains"]["k1"] = doc["gains"]["k2"] = rng.choice([0.5, 2.0, 5.0])  # k dt <= 0.5 at dt = 0.1
    elif change == "two-terms":
        doc["field"]["terms"].append({"amplitude": 10.0, "center": [100.0, 100.0], "q": [[1e-3, 2e-4], [2e-4, 5e-4]]})
    elif change == "no-source":
        del doc["field"]["source"]
    elif change == "orientation":
        doc["formation"]["orientation"] = "as_given"
        doc["formation"]["r1"], doc["formation"]["r2"] = [0.4, 0.0], [0.0, 0.4]
    else:
        doc["run"]["clock"] = "wall"
    return Case("valid", change, True), doc


def _stiff(rng: random.Random, doc: dict) -> tuple[Case, dict]:
    """Values the distributed run or the ideal solver cannot do anything sensible with."""
    change = rng.choice(["k1", "k0", "amplitude", "q", "duration", "dt", "time_scale_small", "time_scale_big",
                         "terms", "terms_sourced", "center_far", "initial_far", "amplitude_tiny", "k1_edge", "k0_edge"])
    term = doc["field"]["terms"][0]
    valid = False
    if change == "k1":
        doc["gains"]["k1"] = rng.choice([1e6, 1e3, 25.0])  # k1 dt = 1e5, 100, 2.5
    elif change == "k0":
        doc["gains"]["k0"] = rng.choice([1e6, 1e9])  # k0 M_H dt = 2.9e3, 2.9e6
    elif change == "amplitude":
        term["amplitude"] = rng.choice([1e300, 1e200, 1e8])
    elif change == "q":
        term["q"] = [[1e300, 0.0], [0.0, 1e300]]
    elif change == "duration":
        doc["run"]["duration"] = rng.choice([1e300, 1e15, 1e9])
    elif change == "dt":
        doc["run"]["dt"] = rng.choice([1e-9, 1e-12, 5e-324])
    elif change == "time_scale_small":
        doc["run"]["time_scale"] = rng.choice([1e-300, 1e-12])
    elif change == "time_scale_big":
        doc["run"]["time_scale"] = rng.choice([1e300, 1e12])
        valid = None  # absurd, but nothing overflows
    elif change in ("terms", "terms_sourced"):
        n = rng.choice([2000, 500])
        doc["field"]["terms"] = [{"amplitude": 1.0 + (k % 7), "center": [rng.uniform(-500, 500), rng.uniform(-500, 500)],
                                  "q": [[1e-4, 0.0], [0.0, 1e-4]]} for k in range(n)]
        if change == "terms":
            del doc["field"]["source"]
    elif change == "k1_edge":  # k1 dt = 1 at dt = 0.1: the largest gain whose Euler step does not overshoot
        doc["gains"]["k1"] = 10.0
        valid = True
    elif change == "k0_edge":  # k0 M_H dt = 1.9 (M_H = 2 A q = 0.0286 at the centre)
        doc["gains"]["k0"] = 665.0
        valid = True
    elif change == "center_far":
        term["center"] = doc["field"]["source"] = [1e300, -1e300]
        valid = None
    elif change == "initial_far":
        doc["initial"] = {"x0": [1e300, 1e300], "x1": [1.0000001e300, 1e300], "x2": [1e300, 1.0000001e300]}
        valid = None
    else:
        term["amplitude"] = rng.choice([1e-300, 1e-100])
        valid = None
    return Case("stiff", change, valid), doc


def _files(tmp: Path, rng: random.Random) -> list[Case]:
    """Cases that are not a TOML document of a scenario: text and file-level damage."""
    cases = []

    def add(kind, detail, valid, make):
        c = Case(kind, detail, valid)
        c.path = tmp / f"file-{len(cases):03d}-{kind}.toml"
        make(c.path)
        cases.append(c)

    raw = BASE_TEXT.encode()
    for n in range(40):
        data = bytearray(raw)
        for _ in range(rng.choice([1, 1, 2, 5, 20])):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        add("bitflip", f"seed {n}", None, lambda p, d=bytes(data): p.write_bytes(d))
    for n in range(8):
        cut = rng.randrange(len(raw))
        add("truncated", f"at byte {cut}", None, lambda p, cut=cut: p.write_bytes(raw[:cut]))
    for n in range(6):
        add("garbage", f"{n}", False, lambda p, n=n: p.write_bytes(random.Random(n).randbytes(64 << n)))
    add("empty", "", False, lambda p: p.write_bytes(b""))
    add("nul", "", False, lambda p: p.write_bytes(raw[:100] + b"\x00" + raw[100:]))
    add("utf8", "invalid UTF-8 in the name", False, lambda p: p.write_bytes(raw.replace(b'"paper-field1"', b'"\xff\xfe"')))
    add("utf8", "invalid UTF-8 in a comment", False, lambda p: p.write_bytes(b"# \xc3\x28\n" + raw))
    add("bom", "", None, lambda p: p.write_bytes(b"\xef\xbb\xbf" + raw))
    add("deep", "arrays", False, lambda p: p.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n" + BASE_TEXT))
    add("deep", "arrays 10^5", False, lambda p: p.write_text("x = " + "[" * 100000 + "]" * 100000 + "\n"))
    add("deep", "inline tables", False, lambda p: p.write_text("x = " + "{a = " * 3000 + "1" + " }" * 3000 + "\n"))
    add("deep", "dotted key", False, lambda p: p.write_text(".".join(["a"] * 20000) + " = 1\n" + BASE_TEXT))
    add("many", "16000 [[field.terms]] headers", False, lambda p: p.write_text(BASE_TEXT + "[[field.terms]]\n" * 16000))
    add("many", "8-part dotted keys under 8000 tables", False, lambda p: p.write_text(BASE_TEXT + "".join(
        f"[t{i}]\n" + ".".join("abcdefgh") + " = 1\n" for i in range(8000))))
    add("big", "10 MB", False, lambda p: p.write_text(BASE_TEXT + ("# padding " * 100 + "\n") * 10000))
    add("big", "a 300 kB string", False, lambda p: p.write_text(BASE_TEXT.replace('"paper-field1"', '"' + "x" * 300000 + '"')))
    add("big", "a 400-digit integer", False, lambda p: p.write_text(BASE_TEXT.replace("seed = 1", "seed = " + "9" * 400)))
    add("dup", "a key twice", False, lambda p: p.write_text(BASE_TEXT + "\n[run]\nseed = 2\n"))

    def directory(p):
        p.mkdir()
        (p / "scenario.toml").write_text(BASE_TEXT)

    add("directory", "", False, directory)
    add("fifo", "", False, lambda p: os.mkfifo(p))

    def loop(p):
        p.symlink_to(p.with_suffix(".b"))
        p.with_suffix(".b").symlink_to(p)

    add("symlink", "loop", False, loop)
    add("symlink", "dangling", False, lambda p: p.symlink_to(tmp / "nowhere.toml"))
    add("symlink", "to /dev/zero", False, lambda p: p.symlink_to("/dev/zero"))
    add("symlink", "to the shipped file", True, lambda p: p.symlink_to(SCENARIOS / "paper-field1.toml"))
    add("missing", "no such file", False, lambda p: None)
    add("valid", "the shipped file", True, lambda p: p.write_text(BASE_TEXT))
    return cases


def _cases(tmp: Path) -> list[Case]:
    rng = random.Random(SEED)
    cases = _files(tmp, rng)
    while len(cases) < CASES:
        case, doc = _structured(rng)
        case.path = tmp / f"doc-{len(cases):03d}-{case.kind}.toml"
        case.path.write_text(_to_toml(doc))
        cases.append(case)
    return cases[:CASES]


def _commands(case: Case, rng: random.Random) -> list[tuple[str, list[str]]]:
    p = str(case.path)
    as_json = rng.random() < 0.75
    j = ["--json"] if as_json else []
    ideal = ["ideal", p, "--duration", DURATION] + j
    if rng.random() < 0.15:
        ideal = ["ideal", p, "--batch", "4", "--duration", DURATION] + rng.choice([[], ["--dt", "0.05"]]) + j
    bound = ["bound", p] + j + rng.choice([["--gh", "0.01"]] * 6 + [[]] * 3 + [["--best-lambda"], ["--disc-radius", "50"]])
    run = ["run", p, "--duration", DURATION] + j
    return [("ideal", ideal), ("bound", bound), ("run", run)]


# -- judging ---------------------------------------------------------------------------------------


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def _outside_runs(cwd: Path, base: Path) -> list[str]:
    """Paths under ``base`` that are neither ``cwd/runs/...`` nor the folders leading to it."""
    keep = {cwd, *cwd.parents}
    found = []
    for dirpath, dirnames, filenames in os.walk(base):
        d = Path(dirpath)
        if d == cwd / "runs" or cwd / "runs" in d.parents:
            continue
        for name in dirnames + filenames:
            q = d / name
            if q not in keep and q != cwd / "runs":
                found.append(str(q))
    return found


def _judge(case: Case, command: str, argv: list[str], ans: dict, new_runs: list[str], outside: list[str]) -> str | None:
    """``None`` if the answer is right, else the kind of failure and why."""
    code, out, err = ans["code"], ans["stdout"], ans["stderr"]
    if ans["traceback"]:
        return "traceback: " + ans["traceback"].strip().splitlines()[-1][:200]
    if code in ("hang", "died"):
        return f"{code}: no answer within {SOFT_LIMIT_S:g} s"
    if ans["cpu"] > SOFT_LIMIT_S:
        return f"hang: answered after {ans['cpu']:.1f} CPU s"
    if outside:
        return f"wrong: wrote outside runs/: {outside[:3]}"
    if code not in (0, 2):
        return f"wrong: exit code {code!r}: {err.strip()[-200:]}"
    if code == 2:
        lines = err.strip().splitlines()
        if len(lines) != 1:
            return f"wrong: {len(lines)} lines on stderr: {err.strip()[:300]!r}"
        if str(case.path) not in lines[0]:
            return f"wrong: the error does not name the file: {lines[0][:300]!r}"
        if "runs/" in lines[0].replace(str(case.path), ""):
            return f"wrong: the error names a generated file: {lines[0][:300]!r}"
        if command == "run" and new_runs:
            return f"wrong: a refused run left {new_runs}"
        if case.valid is True:
            return f"wrong: a valid file refused: {lines[0][:300]!r}"
        return None
    noise = [line for line in err.strip().splitlines() if not line.startswith("triseek: warning: ")]
    if noise:
        return f"wrong: exit 0 with stderr: {err.strip()[:300]!r}"
    if case.valid is False:
        return f"wrong: exit 0 for a file that cannot be valid ({case.kind}: {case.detail[:80]})"
    if "--json" in argv:
        try:
            _strict_json(out)
        except ValueError as e:
            return f"wrong: invalid JSON on stdout: {e}"
    return None


def test_fuzzed_scenarios_exit_0_or_2_with_one_line(tmp_path):
    cases_dir = tmp_path / "cases"
    cases_dir.mkdir()
    cases = _cases(cases_dir)
    rng = random.Random(SEED + 1)
    tasks: queue.Queue = queue.Queue()
    for case in cases:
        for command, argv in _commands(case, rng):
            tasks.put((case, command, argv))
    results: list[tuple[Case, str, list[str], dict, str | None]] = []
    lock = threading.Lock()
    start = time.monotonic()

    def serve(index: int) -> None:
        base = tmp_path / f"w{index}"
        cwd = base / "a" / "b" / "c" / "d" / "cwd"
        worker = _Worker(cwd)
        first = True
        try:
            while time.monotonic() - start < TOTAL_LIMIT_S:
                try:
                    case, command, argv = tasks.get_nowait()
                except queue.Empty:
                    return
                runs = cwd / "runs"
                before = set(os.listdir(runs)) if runs.is_dir() else set()
                ans = worker.call(argv, first)
                first = False
                after = set(os.listdir(runs)) if runs.is_dir() else set()
                outside = _outside_runs(cwd, base) if command == "run" else []
                verdict = _judge(case, command, argv, ans, sorted(after - before), outside)
                with lock:
                    results.append((case, command, argv, ans, verdict))
        finally:
            worker.stop()

    threads = [threading.Thread(target=serve, args=(i,)) for i in range(WORKERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TOTAL_LIMIT_S + HARD_LIMIT_S + 90.0)
    elapsed = time.monotonic() - start

    counts: dict[str, int] = {}
    for *_, verdict in results:
        kind = "clean" if verdict is None else verdict.split(":")[0]
        counts[kind] = counts.get(kind, 0) + 1
    per_case = {}
    for case, _, _, _, verdict in results:
        per_case[case.path] = per_case.get(case.path, True) and verdict is None
    failures = [r for r in results if r[4] is not None]
    slowest = sorted(results, key=lambda r: -r[3]["cpu"])[:5]
    summary = (f"{len(cases)} cases, {len(results)} invocations in {elapsed:.1f} s; cases clean "
               f"{sum(per_case.values())}/{len(per_case)}; invocations: {counts}; slowest: "
               + ", ".join(f"{r[1]} {r[0].kind} ({r[0].detail[:30]}) {r[3]['cpu']:.1f} CPU s" for r in slowest))
    print(summary)
    if os.environ.get("TRISEEK_FUZZ_REPORT"):
        Path(os.environ["TRISEEK_FUZZ_REPORT"]).write_text(json.dumps({
            "summary": summary, "counts": counts,
            "failures": [{"case": f"{c.kind}: {c.detail}", "path": str(c.path), "argv": a, "verdict": v,
                          "stderr": ans["stderr"][-500:]} for c, _, a, ans, v in failures]}, indent=1))
    details = "\n".join(f"  {c.kind} ({c.detail[:70]}) {' '.join(a[:1] + a[2:])}: {v}" for c, _, a, _, v in failures[:40])
    assert len(results) == tasks.qsize() + len(results) and tasks.empty(), \
        f"{tasks.qsize()} invocations not run within {TOTAL_LIMIT_S:g} s; {summary}"
    assert not failures, f"{summary}\n{details}"
