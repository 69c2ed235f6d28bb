"""A shared machine: another local user can neither redirect a run's files, block its ports nor
read its results (docs/security.md, *On a shared machine*).

The tests with a second user create one (``useradd``) and remove it in ``finally``; they need
root and are skipped without it. Whatever that user does runs as that user, through the
system's Python (ours may sit in a home they cannot enter)."""

import contextlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from deploy.catalog import load
from deploy.run import topology
from deploy.run.prepare import prepare, write_summary
from deploy.run.supervisor import Supervisor
from tests.conftest import ROOT
from tests.zenoh_util import kill_run

SYSTEM_PYTHON = "/usr/bin/python3"
PORTS = range(*topology._PORTS)
#: Prints the ports ``free_ports(N)`` chooses, as JSON, and exits (its locks go with it).
CHOOSER = "import json, sys\nfrom deploy.run.topology import free_ports\nprint(json.dumps(free_ports({n})))\n"


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def _choose(n: int, tmpdir: Path) -> subprocess.CompletedProcess:
    """A fresh process choosing ``n`` ports with ``tmpdir`` as its temp dir (no runtime dir)."""
    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"} | {"TMPDIR": str(tmpdir)}
    return subprocess.run([sys.executable, "-c", CHOOSER.format(n=n)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=30)


# -- the port locks, as one user ---------------------------------------------------------------

def test_the_lock_directory_is_made_private_with_private_lock_files(tmp_path):
    done = _choose(5, tmp_path)
    assert done.returncode == 0, done.stderr
    locks = tmp_path / f"triseek-ports-{os.geteuid()}"
    assert _mode(locks) == 0o700 and locks.stat().st_uid == os.geteuid()
    for port in json.loads(done.stdout):
        assert _mode(locks / str(port)) == 0o600


def test_lock_files_are_never_opened_through_a_link(tmp_path):
    """A link in place of a lock file is never followed (nothing appears where it points) and
    its port is never chosen; the others still are."""
    locks = tmp_path / f"triseek-ports-{os.geteuid()}"
    locks.mkdir(mode=0o700)
    target = tmp_path / "elsewhere"
    for port in PORTS[::2]:
        (locks / str(port)).symlink_to(target / str(port))
    done = _choose(10, tmp_path)
    assert done.returncode == 0, done.stderr
    assert all(port % 2 != PORTS.start % 2 for port in json.loads(done.stdout))
    assert not target.exists()


@pytest.mark.parametrize("make, why", [
    (lambda p: (p.mkdir(), p.chmod(0o777)), "writable by group or others (mode 777)"),
    (lambda p: (p.mkdir(), p.chmod(0o730)), "writable by group or others (mode 730)"),
    (lambda p: p.symlink_to(p.parent), "a symbolic link"),
    (lambda p: p.symlink_to(p.parent / "nowhere"), "a symbolic link"),
    (lambda p: p.write_text(""), "not a directory"),
])
def test_a_lock_directory_someone_else_could_change_is_refused_in_one_line(tmp_path, make, why):
    path = tmp_path / "locks"
    make(path)
    with pytest.raises(topology.TopologyError, match="refusing this port-lock directory") as err:
        topology.open_private_dir(path)
    assert why in str(err.value) and "\n" not in str(err.value) and str(path) in str(err.value)


def test_the_runtime_directory_is_used_only_when_it_is_ours_and_private(tmp_path, monkeypatch):
    runtime = tmp_path / "run-user"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert topology.lock_dir() == runtime / "triseek-ports"
    runtime.chmod(0o777)
    assert topology.lock_dir() == Path(tempfile.gettempdir()) / f"triseek-ports-{os.geteuid()}"
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    assert topology.lock_dir() == Path(tempfile.gettempdir()) / f"triseek-ports-{os.geteuid()}"


# -- a run's folder ----------------------------------------------------------------------------

def test_the_launchers_files_are_private_and_a_folder_it_makes_too(tmp_path):
    out = tmp_path / "runs" / "one"
    _, path = prepare(load("paper-field1"), out)
    assert _mode(out) == 0o700 and _mode(path) == 0o600
    assert write_summary(out / "summary.json", {"status": "ok"}) and _mode(out / "summary.json") == 0o600
    supervisor = Supervisor(out)
    try:
        child = supervisor.spawn("field", "json.tool", [])  # reads its empty stdin and exits
        child.proc.wait(10)
        assert _mode(child.log_path) == 0o600 and _mode(out / "processes.json") == 0o600
    finally:
        supervisor.stop_all()
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    shared.chmod(0o755)
    _, path = prepare(load("paper-field1"), shared)
    assert _mode(shared) == 0o755 and _mode(path) == 0o600  # a folder the user gave keeps its mode


# -- a second local user -----------------------------------------------------------------------

@contextlib.contextmanager
def _other_user():
    """A fresh local user's name, removed afterwards; the test is skipped without root."""
    if os.geteuid() != 0 or not shutil.which("useradd") or not os.access(SYSTEM_PYTHON, os.X_OK):
        pytest.skip("needs root, useradd and the system's Python to act as a second local user")
    name = f"trsk{os.getpid()}"
    subprocess.run(["useradd", "--no-create-home", "--shell", "/usr/sbin/nologin", name], check=True,
                   capture_output=True, timeout=30)
    try:
        yield name
    finally:
        subprocess.run(["userdel", name], capture_output=True, timeout=30)


#: As the other user, in the shared temp dir ``argv[1]``: the old fixed lock directory, its even
#: ports links to where they would like our files, its odd ports files whose locks they hold;
#: then our own lock directory's name made first, open to all and holding links too when
#: ``argv[2]`` says so. Prints "ready" and holds the locks until its stdin closes.
SQUATTER = """
import fcntl, os, resource, sys
shared, squat_ours = sys.argv[1], sys.argv[2] == "1"
resource.setrlimit(resource.RLIMIT_NOFILE, (resource.getrlimit(resource.RLIMIT_NOFILE)[1],) * 2)
held = []
def plant(folder):
    os.mkdir(folder)
    os.chmod(folder, 0o777)
    for port in range({lo}, {hi}):
        path = os.path.join(folder, str(port))
        if port % 2 == 0:
            os.symlink(os.path.join(shared, "planted-" + str(port)), path)
        else:
            fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held.append(fd)
plant(os.path.join(shared, "triseek-ports"))
if squat_ours:
    plant(os.path.join(shared, "triseek-ports-{uid}"))
print("ready", flush=True)
sys.stdin.read()
""".format(lo=PORTS.start, hi=PORTS.stop, uid=os.geteuid())


@contextlib.contextmanager
def _squatted(user: str, squat_ours: bool):
    """A shared sticky temp dir (as ``/tmp``) squatted by ``user`` (:data:`SQUATTER`)."""
    shared = Path(tempfile.mkdtemp(prefix="triseek-shared-"))
    shared.chmod(0o1777)
    squatter = subprocess.Popen([SYSTEM_PYTHON, "-c", SQUATTER, str(shared), "1" if squat_ours else "0"],
                                user=user, group=user, cwd="/", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    try:
        assert squatter.stdout.readline() == "ready\n", squatter.stderr.read()
        yield shared
    finally:
        squatter.kill()
        squatter.wait(10)
        shutil.rmtree(shared, ignore_errors=True)


def test_another_users_lock_directory_links_and_locks_neither_redirect_nor_block_us():
    with _other_user() as user, _squatted(user, squat_ours=False) as shared:
        done = _choose(400, shared)
        assert done.returncode == 0, done.stderr
        chosen = set(json.loads(done.stdout))
        assert len(chosen) == 400
        assert any(port % 2 for port in chosen)  # their locks on odd ports hold nothing of ours
        assert not list(shared.glob("planted-*"))
        ours = shared / f"triseek-ports-{os.geteuid()}"
        assert ours.stat().st_uid == os.geteuid() and _mode(ours) == 0o700


def test_our_lock_directory_made_first_by_another_user_is_refused_in_one_line_never_followed():
    with _other_user() as user, _squatted(user, squat_ours=True) as shared:
        done = _choose(6, shared)
        assert done.returncode != 0
        line = done.stderr.strip().splitlines()[-1]
        assert "refusing this port-lock directory" in line and "owned by uid" in line, done.stderr
        assert "free TCP ports" not in done.stderr
        assert not list(shared.glob("planted-*"))


def test_a_runs_folder_and_trace_are_private(tmp_path):
    """A whole run: the folder 0700, the trace and every file the launcher makes 0600; with
    root, a second user (given a way into the parent folder) can read none of it."""
    parent = Path(tempfile.mkdtemp(prefix="triseek-hygiene-"))
    parent.chmod(0o755)  # enterable by all: the run folder's own mode must keep others out
    out = parent / "run"
    proc = None
    try:
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", "paper-field1", "--duration", "5",
                                 "--out", str(out), "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0 and json.loads(stdout)["status"] == "ok", stderr
        assert _mode(out) == 0o700
        private = ["trace.mcap", "scenario.toml", "summary.json", "processes.json", "recorder.log", "agent0.log",
                   "field.log"]
        assert {name: _mode(out / name) for name in private} == {name: 0o600 for name in private}
        if os.geteuid() == 0 and shutil.which("useradd") and os.access(SYSTEM_PYTHON, os.X_OK):
            with _other_user() as user:
                reader = subprocess.run([SYSTEM_PYTHON, "-c", "import sys; open(sys.argv[1], 'rb')",
                                         str(out / "trace.mcap")], user=user, group=user, cwd="/",
                                        capture_output=True, text=True, timeout=30)
                assert reader.returncode != 0 and "PermissionError" in reader.stderr
    finally:
        kill_run(proc, out)
        shutil.rmtree(parent, ignore_errors=True)


def test_group_readable_shares_a_finished_run_with_the_group_only_and_follows_no_link(tmp_path):
    from deploy.cli import build_parser
    from deploy.run.prepare import share_with_group

    out, outside = tmp_path / "run", tmp_path / "outside"
    out.mkdir(mode=0o700)
    outside.write_text("x")
    outside.chmod(0o600)
    for name in ("trace.mcap", "summary.json"):
        (out / name).write_text("x")
        (out / name).chmod(0o600)
    (out / "link").symlink_to(outside)
    share_with_group(out)
    assert _mode(out) == 0o750
    assert {n: _mode(out / n) for n in ("trace.mcap", "summary.json")} == {"trace.mcap": 0o640, "summary.json": 0o640}
    assert _mode(outside) == 0o600  # the link was not followed
    args = build_parser().parse_args(["run", "paper-field1", "--group-readable"])
    assert args.group_readable and not build_parser().parse_args(["run", "paper-field1"]).group_readable
