"""A fault campaign: SIGKILL and SIGSTOP of each role of a real run, the launcher included.

Every case is a `triseek run` (real processes, real Zenoh on loopback, the lockstep clock) with
one process killed, or stopped for longer than the lease its links would have without the lockstep
clock's patience and then continued, while the agents are stepping. Most stops outlast a short
lease given to every process of the run (``TRISEEK_ZENOH_LEASE_S``); one outlasts Zenoh's own
10 s default. Asserted for each: the run's status and reason say what happened
(a stopped process on virtual time only delays the run, so its result must be exactly the
in-process run's), no process of the run and no port it listened on is left after a bounded
wait, and `triseek review` reads the trace.

The cases run two at a time: a stopped process costs no CPU, and on the lockstep clock the
other runs' load changes nothing but the CPU each step costs (more at three at a time:
docs/testing.md).
"""

import json
import os
import re
import signal
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from agents.inproc import run_inproc
from common.io.judge import VERDICT_FIELDS
from common.io.trace import read_trace
from common.io.transport import LEASE_ENV
from common.scenario import load_scenario
from deploy.run.coordinator import FREE_SPAN_INSTANTS
from deploy.run.launcher import remove_stale_keystores
from tests.conftest import ROOT, TRISEEK, promptly, triseek_main
from tests.stress.midrun_poll import _leader_states
from tests.zenoh_util import kill_run, still_running, wait_for

#: Simulated s of a case's run, and wall s from the agents' start to the fault. The run's
#: processes step on SCHED_FIFO, about 1000 steps a wall second however loaded the host, and the
#: test acts on them from a thread above them (:func:`tests.conftest.promptly`): a kill ends the
#: run, so a killed case's run is long (what it would step after the kill costs nothing); a
#: stopped case's run steps on past its fault (checked: no agent has finished when the stop
#: ends, but OVER_THE_END's). Every signalled case acts once the trace holds a leader state, so
#: a killed recorder has left a chunk with messages in it. The stopped recorder's agents step on
#: through its stop, so its run is long enough to outlast the stop at the host's fastest.
KILLED_DURATION, STOPPED_DURATION, ACT_AFTER_S = 1000.0, 100.0, 0.3
DT = load_scenario(ROOT / "deploy" / "scenarios" / "paper-field1.toml").run.dt  # its step (s)
#: A stopped launcher (the lockstep coordinator) holds up only agents that need its answer: a
#: fault-free run's agents go up to FREE_SPAN_INSTANTS instants on their own, so its run is three
#: of those long, and a stop landing in the first two keeps them from the end.
TIMING = {("recorder", "SIGSTOP"): (550.0, ACT_AFTER_S),
          ("launcher", "SIGSTOP"): (3 * FREE_SPAN_INSTANTS * DT, ACT_AFTER_S)}
#: The lease every process of a short-stop case is given instead of Zenoh's 10 s
#: (:data:`~common.io.transport.LEASE_ENV`), and a stop twice as long: without the lockstep
#: clock's patience, in any process, the stopped process's links would be torn down and the run
#: lost, as with the 10 s lease.
SHORT_LEASE_S, SHORT_STOP_S = 1.0, 2.0
#: The case stopped against Zenoh's own lease (no LEASE_ENV): for longer than its 10 s. The field
#: service: a stopped one is also what makes the agents' queries go unanswered and be asked again.
REAL_LEASE_CASE, REAL_STOP_S = ("field", "SIGSTOP"), 11.0
CASES = [(role, sig) for sig in ("SIGKILL", "SIGSTOP") for role in ("launcher", "recorder", "field", "1")]
CASES.append(("launcher-at-launch", "SIGKILL"))  # as soon as it has started its first children
#: The recorder stopped from the agents' start until well after they finished: Zenoh's close
#: gives up after 10 s, so agents that closed without its word lost their last messages.
OVER_THE_END = "recorder-over-the-end"
CASES.append((OVER_THE_END, "SIGSTOP"))
OVER_THE_END_DURATION, OVER_THE_END_STOP_S = 100.0, 16.0


def _started(out: Path) -> bool:
    logs = [out / f"agent{i}.log" for i in "012"]
    return all(p.exists() and "started (" in p.read_text() for p in logs)


def _ports(pids) -> set[int]:
    """The ports the processes were told to listen on (their command lines)."""
    ports = set()
    for pid in pids:
        try:
            args = open(f"/proc/{pid}/cmdline").read().split("\0")
        except OSError:
            continue
        for flag, value in zip(args, args[1:]):
            if flag == "--listen":
                ports.update(int(p) for p in re.findall(r":(\d+)$", value))
    return ports


def _listening(ports: set[int], out: Path) -> set[int]:
    """Those of ``ports`` that a process of the run in ``out`` (its command line names the folder)
    listens on, TCP over IPv4 or IPv6. Once the run's processes are gone their ports are free, and
    another run beside this one may draw one of them: not this run's leftover."""
    inodes = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            port = int(fields[1].rsplit(":", 1)[1], 16)
            if fields[3] == "0A" and port in ports:  # LISTEN
                inodes[f"socket:[{fields[9]}]"] = port
    found = set()
    for entry in Path("/proc").iterdir():
        if not inodes or not entry.name.isdigit():
            continue
        try:
            held = {os.readlink(fd) for fd in (entry / "fd").iterdir()} & inodes.keys()
            if held and str(out) in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                found.update(inodes[i] for i in held)
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return found


def _case(tmp: Path, role: str, sig: str) -> dict:
    with promptly():  # the signal at its moment of the run, however loaded the host
        return _signalled_case(tmp, role, sig)


def _signalled_case(tmp: Path, role: str, sig: str) -> dict:
    out = tmp / f"{role}-{sig}"
    over = role == OVER_THE_END
    duration, act_after = (OVER_THE_END_DURATION, 0.0) if over else TIMING.get(
        (role, sig), (KILLED_DURATION if sig == "SIGKILL" else STOPPED_DURATION, ACT_AFTER_S))
    short = sig == "SIGSTOP" and not over and (role, sig) != REAL_LEASE_CASE
    env = {**os.environ, LEASE_ENV: str(SHORT_LEASE_S)} if short else {k: v for k, v in os.environ.items()
                                                                       if k != LEASE_ENV}
    proc = subprocess.Popen(TRISEEK + ["run", "paper-field1", "--duration", str(duration), "--out", str(out), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    pids: dict = {}
    gone_while_stopped = False
    try:
        if role == "launcher-at-launch":
            wait_for(lambda: (out / "processes.json").exists(), 60, "the launcher's first child")
        else:
            wait_for(lambda: _started(out), 60, "the agents' start")
            if not over:  # the run's trace holds a leader state before the fault (on a slow host
                # 0.3 s after the agents' start it once held none: docs/testing.md, *Failures seen*)
                wait_for(lambda: _leader_states(out / "trace.mcap")[0], 60, "a leader state in the trace")
            time.sleep(act_after)
        pids = {p["role"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
        ports = _ports(pids.values())
        target = proc.pid if role.startswith("launcher") else pids["recorder" if over else role]
        os.kill(target, getattr(signal, sig))
        if sig == "SIGSTOP":
            time.sleep(OVER_THE_END_STOP_S if over else SHORT_STOP_S if short else REAL_STOP_S)
            try:  # the premise: only OVER_THE_END's agents finish while the process is stopped
                finished = all("finished:" in (out / f"agent{i}.log").read_text() for i in "012")
            finally:
                try:
                    os.kill(target, signal.SIGCONT)
                except ProcessLookupError:  # killed while stopped: the test names it
                    gone_while_stopped = True
        try:
            stdout, stderr = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            stdout, stderr = "", "(still running 120 s after the fault)"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (still_running(pids.values()) or _listening(ports, out)):
            time.sleep(0.2)
        return {"rc": proc.returncode, "stdout": stdout, "stderr": stderr, "left": still_running(pids.values()),
                "finished_while_stopped": sig == "SIGSTOP" and finished, "duration": duration,
                "gone_while_stopped": gone_while_stopped,
                "ports_left": _listening(ports, out), "ports": ports, "out": out}
    finally:
        kill_run(proc, out)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("campaign")
    try:
        # the stops (2-16 s of nothing each) first, longest first (five at once once had two runs
        # choose the same free port: docs/robustness.md)
        with ThreadPoolExecutor(2) as pool:
            first = sorted(CASES, key=lambda c: (c[1] != "SIGSTOP", c[0] != OVER_THE_END, c != REAL_LEASE_CASE))
            futures = {case: pool.submit(_case, tmp, *case) for case in first}
            return {case: f.result() for case, f in futures.items()}
    finally:
        remove_stale_keystores()  # the killed launcher's


@pytest.fixture(scope="module")
def exact_error():
    """The leader's final error of the same run in-process: on the lockstep clock, the run's."""
    doc = load_scenario(ROOT / "deploy" / "scenarios" / "paper-field1.toml")
    from common.scenario import with_overrides

    return {d: run_inproc(with_overrides(doc, {"run.duration": d})).final_error_m
            for d in {STOPPED_DURATION, OVER_THE_END_DURATION, *(d for d, _ in TIMING.values())}}


@pytest.mark.slow
@pytest.mark.parametrize("role,sig", CASES)
def test_fault_campaign(campaign, exact_error, role, sig, capsys):
    r = campaign[(role, sig)]
    exact_error = exact_error.get(r["duration"])  # (the stopped cases' durations)
    where = f"{sig} of {role}: rc {r['rc']}, stderr {r['stderr'][-600:]!r}"
    assert not r["left"], f"{where}: processes left: {r['left']}"
    assert r["ports"] and not r["ports_left"], f"{where}: ports still listened on: {r['ports_left']}"
    # `triseek review` of the trace, in this process (an exception fails the test as a traceback would)
    code, out, err = triseek_main(capsys, "review", str(r["out"] / "trace.mcap"), "--json")
    if role == "launcher-at-launch":
        # killed before the run began: every child gone with it; the recorder's trace holds at
        # most the start-up, and review reads it or says in one line that it holds no run
        assert r["rc"] == -9 and not (r["out"] / "summary.json").exists(), where
        assert code == 0 or (code == 2 and len(err.strip().splitlines()) == 1), (where, code, err[-600:])
        return
    assert code == 0, (where, err[-600:])
    review = json.loads(out)
    if role == "launcher" and sig == "SIGKILL":
        # no launcher, no summary: the children died with it and the recorder finished the trace
        assert r["rc"] == -9 and not (r["out"] / "summary.json").exists(), where
        assert review["truncated"] is False, where
        return
    summary = json.loads(r["stdout"])
    # one judge, a damaged trace (a killed recorder's) included: the summary's verdict is review's
    assert {k: review[k] for k in VERDICT_FIELDS} == {k: summary[k] for k in VERDICT_FIELDS}, where
    if sig == "SIGSTOP":
        # On virtual time a stopped process only delays the run: the result is the run's own, and
        # the trace holds every state and every step's row of every agent -- the recorder's too,
        # once continued (before Zenoh's shared memory was turned off, a stopped recorder lost a
        # third of the reports: common.io.transport).
        assert not r["gone_while_stopped"], f"{where}: the stopped process was killed while stopped"
        assert r["rc"] == 0, where
        assert r["finished_while_stopped"] == (role == OVER_THE_END), f"{where}: agents finished while stopped: " \
            f"{r['finished_while_stopped']}"
        trace = read_trace(r["out"] / "trace.mcap")
        said = [line for line in (r["out"] / "recorder.log").read_text().splitlines() if "WARNING" in line]
        steps = round(r["duration"] / DT)
        held = {a: (len(trace.steps[a]), len(trace.states[a])) for a in "012"}
        assert all(n == (steps + 1, steps + 1) for n in held.values()), (where, held, said)
        assert summary["final_error_m"] == exact_error, (where, summary["final_error_m"], exact_error, said)
        assert summary["status"] == "ok", (where, summary["status"], summary["reason"], said)
        assert review["final_error_m"] == exact_error and review["status"] == "ok", (where, review["status"])
        return
    name = {"recorder": "recorder", "field": "field", "1": "agent 1"}[role]
    assert r["rc"] == 1 and summary["status"] == "failed", (where, summary["status"])
    assert name in summary["reason"] and "-9" in summary["reason"], (where, summary["reason"])


def test_a_stopped_child_is_named_as_stopped(tmp_path):
    """What a run says about a process it waits for: a SIGSTOPped one is named as stopped."""
    from deploy.run.supervisor import Supervisor

    sup = Supervisor(tmp_path)
    child = sup.spawn("1", "timeit", ["-n", "1000000000", "pass"])  # busy for minutes, no network
    try:
        # a child still reading its interpreter from a busy disk is described as in I/O: the
        # plain description once it runs
        wait_for(lambda: sup.describe("1") == f"agent 1 (pid {child.proc.pid})", 30, "the child to run")
        os.kill(child.proc.pid, signal.SIGSTOP)
        wait_for(lambda: "stopped" in sup.describe("1"), 10, "the child to show as stopped")
        assert sup.describe("1") == f"agent 1 (pid {child.proc.pid}, stopped (SIGSTOP?))"
    finally:
        child.proc.kill()
        child.proc.wait(10)


@pytest.mark.root
@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root (CI runs as root)")
def test_a_full_disk_is_a_clear_error_and_leaves_a_readable_trace(tmp_path, capsys):
    """--out on a 1 MiB tmpfs: the recorder runs out of space mid-run. Expected: exit 1, the
    reason names the recorder and the full disk, no traceback, no half-written summary, and a
    trace that review reads up to the failure."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], check=True, timeout=30)
    out = mnt / "run"
    proc = None
    try:
        proc = subprocess.Popen(TRISEEK + ["run", "paper-field1", "--duration", "500", "--out", str(out), "--json"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        stdout, stderr = proc.communicate(timeout=180)
        assert proc.returncode == 1 and "Traceback" not in stderr, stderr[-2000:]
        summary = json.loads(stdout)  # printed whole even though it cannot be written
        assert summary["status"] == "failed", summary
        assert "recorder" in summary["reason"] and "No space left on device" in summary["reason"], summary["reason"]
        assert not (out / "summary.json").exists() or json.loads((out / "summary.json").read_text())
        assert "cannot write" in stderr and "summary" in stderr, stderr[-2000:]
        code, review, err = triseek_main(capsys, "review", str(out / "trace.mcap"), "--json")
        assert code == 0, err[-2000:]
        assert json.loads(review)["truncated"] is True
    finally:
        kill_run(proc, out)
        subprocess.run(["umount", "-l", str(mnt)], timeout=30)


def test_the_launchers_wait_sees_a_signal_another_thread_took(tmp_path):
    """A Ctrl-C the kernel hands to another thread (Zenoh's, in a real launcher) only sets
    Python's flag; the main thread must still run its handler soon, not when its wait ends."""
    import threading

    from deploy.run.supervisor import Supervisor

    class Poked(Exception):
        pass

    def handler(_signum, _frame):
        raise Poked

    old = signal.signal(signal.SIGUSR1, handler)
    sup = Supervisor(tmp_path)
    child = sup.spawn("1", "timeit", ["-n", "1000000000", "pass"])
    poker = threading.Thread(target=lambda: (time.sleep(0.3), signal.pthread_kill(threading.get_ident(), signal.SIGUSR1)))
    try:
        t0 = time.monotonic()
        poker.start()
        with pytest.raises(Poked):
            sup.wait_finished(frozenset({"1"}), 60)
        assert time.monotonic() - t0 < 5
    finally:
        poker.join(5)
        signal.signal(signal.SIGUSR1, old)
        child.proc.kill()
        child.proc.wait(10)
