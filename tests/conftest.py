import contextlib
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from common.io.proc import WALL_PRIORITY, use_one_blas_thread

use_one_blas_thread()  # before any test imports numpy: the tests' processes run as triseek's do

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "deploy" / "scenarios"
#: The ``triseek`` command run through this interpreter (a real OS process).
TRISEEK = [sys.executable, "-m", "deploy.cli"]

# Derandomised in CI so a red run can be reproduced; no deadlines on a shared 2-core machine.
settings.register_profile("ci", derandomize=True, deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", deadline=None, max_examples=100)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def triseek_run(out: Path, *args: str, timeout: float = 180, env: dict | None = None) -> tuple[int, str, str]:
    """``triseek run ARGS --out OUT --json`` as a real process: its exit code, stdout and stderr.
    The launcher and every child it recorded are stopped by PID however the wait ends."""
    from tests.zenoh_util import kill_run

    proc = subprocess.Popen(TRISEEK + ["run", *args, "--out", str(out), "--json"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
        return proc.returncode, stdout, stderr
    finally:
        kill_run(proc, out)


#: The real-time priority of a test thread that must act on a run while the run steps: above
#: the run's own SCHED_FIFO processes (:data:`common.io.proc.WALL_PRIORITY` and below).
PROMPT_PRIORITY = WALL_PRIORITY + 1


@contextlib.contextmanager
def promptly():
    """Run the calling thread on SCHED_FIFO at :data:`PROMPT_PRIORITY` for the block, where
    permitted (root): a test that signals a run at a moment of its progress then acts at that
    moment, however loaded the host, instead of when the hogs and the run's own real-time
    processes let it. The processes and threads it starts begin as ordinary ones
    (``SCHED_RESET_ON_FORK``), so the run is scheduled as it would be without it; a thread that
    must be prompt too enters the block itself. Every loop inside must sleep: a real-time thread
    that spins starves the host."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(PROMPT_PRIORITY))
    except OSError:  # not permitted: as prompt as the host allows
        yield
        return
    try:
        yield
    finally:
        os.sched_setscheduler(0, before[0], before[1])


def triseek_main(capture, *args: str) -> tuple[int, str, str]:
    """``deploy.cli.main(ARGS)`` in this process: its exit code (argparse's ``SystemExit``
    included), stdout and stderr. A warning it raised counts as a stderr line, as a real
    process would print it; an exception it raises fails the test, as a traceback would.
    ``capture`` is pytest's ``capsys``, or ``capfd``: then what native code (Zenoh's) writes
    to the file descriptors is in the output too, as a real process's would be."""
    import warnings

    from deploy.cli import main

    capture.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
    out, err = capture.readouterr()
    err += "".join(f"{w.category.__name__}: {w.message}\n" for w in caught)
    return code, out, err


#: xdist groups (``--dist loadgroup``: a group's tests run one after another on one worker).
#: Tests that start CPU hogs, and the wall-clock runs that count deadline misses or time a
#: reaction, share one: a hog never runs beside a run whose timing it would spoil.
CPU_GROUP = "cpu"
#: Namespaces, TUN devices and the netem cleanup of a dead launcher's leftovers: one at a time.
PACKET_GROUP = "packet"


def pytest_collection_modifyitems(config, items):
    """A module's tests that share a module-scoped fixture go to one xdist worker, so the fixture
    (a campaign of runs, a fuzzed corpus) is built once, not once per worker."""
    for item in items:
        if item.get_closest_marker("xdist_group"):
            continue
        info = getattr(item, "_fixtureinfo", None)
        defs = [] if info is None else [d for ds in info.name2fixturedefs.values() for d in ds]
        if any(d.scope in ("module", "package", "session") and d.baseid for d in defs):
            item.add_marker(pytest.mark.xdist_group(f"module:{item.module.__name__}"))


@pytest.fixture
def field1_doc() -> dict:
    """The shipped paper-field1 scenario as a TOML dict, for tests to mutate."""
    return tomllib.loads((SCENARIOS / "paper-field1.toml").read_text())


@pytest.fixture
def triseek_cmd() -> list[str]:
    """:data:`TRISEEK`, for tests that take it as a fixture."""
    return list(TRISEEK)


#: Where Zenoh's shared-memory segments live (``<id>.zenoh``). A session with shared memory on
#: (Zenoh's default) makes one when it opens and leaves it behind when its process is killed;
#: every session of triseek and its tests has it off (common.io.transport.zenoh_config).
SHM_DIR = Path("/dev/shm")
_SHM_BEFORE = pytest.StashKey[set]()
_SHM_LEFT = pytest.StashKey[list]()


def _zenoh_shm_files() -> set[str]:
    return {p.name for p in SHM_DIR.glob("*zenoh*")} if SHM_DIR.is_dir() else set()


def _shm_in_use() -> set[str]:
    """Names of the files in :data:`SHM_DIR` some live process has mapped (a session still open)."""
    names = set()
    for maps in Path("/proc").glob("[0-9]*/maps"):
        try:
            text = maps.read_text()
        except OSError:  # gone meanwhile, or not ours to read
            continue
        names.update(line.rsplit("/", 1)[1] for line in text.splitlines() if f" {SHM_DIR}/" in line)
    return names


#: The packages whose modules every process of a run imports.
PACKAGES = ("agents", "common", "deploy", "field_service")


def readme_commands() -> list[str]:
    """README.md's set-up commands (its *Set up* section's ``sh`` blocks): the main job's, then the tests'."""
    import re

    block = re.search(r"## Set up\n(.*?)\n## ", (ROOT / "README.md").read_text(), re.S).group(1)
    return re.findall(r"```sh\n(.*?)\n```", block, re.S)


def _compile_packages(config) -> None:
    """Our modules' bytecode into ``__pycache__``, once, before any process of the suite starts.
    An editable install leaves them uncompiled, and where PYTHONDONTWRITEBYTECODE is set (as on
    some CI hosts) every one of the suite's several hundred processes would compile them again
    (docs/testing.md, *Where the CPU goes*); bytecode already there is read whatever it says.
    The test modules' too, as pytest rewrites them (their asserts made to explain themselves):
    pytest keeps that only where bytecode may be written, so every worker rewrote every module at
    its collection. That uses pytest's own rewriting functions, which are not its public API:
    where they differ, the workers rewrite as before."""
    import compileall

    for name in (*PACKAGES, "tests"):  # (tests/ for its helpers: pytest loads the test modules itself)
        compileall.compile_dir(ROOT / name, quiet=2)
    if config.getoption("assertmode") != "rewrite":
        return
    try:
        from _pytest.assertion.rewrite import (PYC_TAIL, _read_pyc, _rewrite_test, _write_pyc, assertstate_key,
                                               get_cache_dir)

        state = config.stash[assertstate_key]
    except Exception:  # noqa: BLE001 -- only a cache: a pytest whose internals differ rewrites as it did
        return
    for fn in sorted((ROOT / "tests").glob("test_*.py")):
        try:
            pyc = get_cache_dir(fn) / (fn.name[:-3] + PYC_TAIL)
            if _read_pyc(fn, pyc) is None:
                pyc.parent.mkdir(parents=True, exist_ok=True)
                source_hash, code = _rewrite_test(fn, config)
                _write_pyc(state, code, source_hash, pyc)
        except Exception:  # noqa: BLE001 -- that module is rewritten by the workers, as it was
            continue


def pytest_configure(config):
    """The suite's own cache of theory results (common.io.memo), empty at its start and removed at
    its end, never the user's: every worker and every process it starts inherits it."""
    import tempfile

    from common.io.memo import CACHE_ENV

    if not hasattr(config, "workerinput"):
        config._triseek_cache = tempfile.mkdtemp(prefix="triseek-cache-")
        os.environ[CACHE_ENV] = config._triseek_cache


def pytest_unconfigure(config):
    import shutil

    folder = getattr(config, "_triseek_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


def pytest_sessionstart(session):
    # on the xdist controller (or a run without xdist) only: the workers' sessions end before it does
    if not hasattr(session.config, "workerinput"):
        session.config.stash[_SHM_BEFORE] = _zenoh_shm_files()
        _compile_packages(session.config)


def pytest_sessionfinish(session, exitstatus):
    """Fail the run if it left a Zenoh shared-memory file: a session opened without
    ``zenoh_config`` (shared memory on) in a process that was killed."""
    before = session.config.stash.get(_SHM_BEFORE, None)
    if before is None:
        return
    left = sorted(_zenoh_shm_files() - before - _shm_in_use())
    if left:
        session.config.stash[_SHM_LEFT] = left
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    left = config.stash.get(_SHM_LEFT, None)
    if left:
        terminalreporter.section("Zenoh shared memory left behind", sep="=", red=True)
        terminalreporter.line(f"{', '.join(left)} in {SHM_DIR}: a session opened with shared memory on (not "
                              "through common.io.transport.zenoh_config), in a process that was killed", red=True)
