"""Whole-system runs: `triseek run` starting real OS processes over real Zenoh on loopback.

Runs on the lockstep clock (the default) are exact: tests/test_lockstep.py proves them equal to
the in-process run. The runs here on the wall clock test what only real time has: latency,
signals, a recorder killed mid-run. The wall exactness runs use time_scale 1 (100 ms of wall
time per 0.1 s step), and the step-by-step equality is only promised when no deadline is missed
-- which these tests assert rather than assume.
"""

import copy
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from agents.inproc import run_inproc
from common import ideal
from common.scenario import load_scenario, parse_scenario, to_toml
from common.io.proc import WALL_PRIORITY
from common.io.trace import TraceError, read_trace
from common.io.judge import VERDICT_FIELDS
from common.io.review import review
from tests.conftest import CPU_GROUP, ROOT, TRISEEK, triseek_main, triseek_run
from tests.zenoh_util import kill_run, still_running, wait_for

SUMMARY_KEYS = {"scenario", "run_id", "trace", "final_error_m", "ideal_final_error_m", "steps",
                "deadline_misses", "wall_s", "time_scale", "status", "processes"}


def _run(out, *args, timeout=120):
    return triseek_run(out, *args, timeout=timeout)


@pytest.mark.xdist_group(CPU_GROUP)
# both layouts and both gradient modes; the other two pairs are tests/test_lockstep.py's lockstep runs
@pytest.mark.parametrize("layout,mode", [("peer", "local"), ("router", "leader")])
def test_wall_clock_run_equals_inproc_and_euler_step_by_step(tmp_path, layout, mode):
    # The equality is promised only for runs without a missed deadline. A host stall longer
    # than a step (100 ms) is rare here but not impossible, so a run that reports misses is
    # repeated once; two in a row fail the test.
    for attempt in range(2):
        out = tmp_path / f"run{attempt}"
        code, stdout, stderr = _run(out, "paper-field1", "--duration", "2", "--time-scale", "1",
                                    "--layout", layout, "--gradient", mode, "--clock", "wall")
        assert code == 0, stdout + stderr
        summary = json.loads(stdout)
        assert SUMMARY_KEYS <= set(summary)
        if summary["deadline_misses"] == 0:
            break
    # a miss is the host's (the judge then says degraded, naming the host's lateness): once is allowed
    assert summary["deadline_misses"] == 0 and summary["status"] == "ok", summary["reasons"]
    assert {p["role"] for p in summary["processes"]} >= {"field", "recorder", "0", "1", "2"}
    assert all(p["exit_code"] == 0 for p in summary["processes"])
    if layout == "router" and os.geteuid() == 0:  # every message passes through it: as the agents
        assert f"real-time scheduling: SCHED_FIFO {WALL_PRIORITY}" in (out / "router.log").read_text()

    scenario = load_scenario(out / "scenario.toml")
    trace = read_trace(out / "trace.mcap")
    steps = summary["steps"]
    assert steps == 20
    dist = np.array([[trace.states[str(i)][k].position for i in range(3)] for k in range(steps + 1)])
    # a receipt of every query the field service answered: what the judge follows a failed
    # measurement's query by (common.io.audit.failed_queries)
    assert len(trace.received["field"]) == trace.service_diags["field"]["answered"] == 3 * (steps + 1)
    inproc = run_inproc(scenario).positions
    euler = ideal.euler(scenario)
    np.testing.assert_allclose(dist, inproc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dist, euler, rtol=0, atol=1e-9)
    assert summary["final_error_m"] == pytest.approx(np.linalg.norm(euler[-1, 0] - scenario.source), abs=1e-9)


def test_long_distributed_run_reaches_the_ideal_steady_state(tmp_path, field1_doc):
    """A fast-converging variant of field 1 (k0 = 7, k_i = 0.5, starting 1.1 m from x*)."""
    doc = copy.deepcopy(field1_doc)
    doc["gains"] = {"k0": 7.0, "k1": 0.5, "k2": 0.5}
    doc["initial"] = {"x0": [99.0, 99.5], "x1": [99.6, 99.4], "x2": [99.1, 100.1]}
    doc["run"].update(duration=100.0, time_scale=20.0)
    path = tmp_path / "fast.toml"
    path.write_text(to_toml(doc))
    out = tmp_path / "run"
    code, stdout, stderr = _run(out, str(path))
    assert code == 0, stdout + stderr
    summary = json.loads(stdout)
    steady = np.linalg.norm(ideal.steady_state(parse_scenario(doc)) - np.array([100.0, 100.0]))
    assert abs(summary["final_error_m"] - steady) < 1e-3, (summary, steady)


def _start_background(out, *args):
    return subprocess.Popen(TRISEEK + ["run", *args, "--out", str(out), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_started(out):
    """Until every agent has its start (its log says so) and the trace, read while it is being
    written, holds a state of the leader: the run is stepping and the recorder is recording it."""
    def started():
        logs = [out / f"agent{i}.log" for i in "012"]
        return all(p.exists() and "started (" in p.read_text() for p in logs)

    def leader_recorded():
        try:
            return len(read_trace(out / "trace.mcap").states.get("0", {})) > 0
        except TraceError:  # no chunk with a message of the run on disk yet
            return False

    wait_for(started, 60, "the agents' start")
    wait_for(leader_recorded, 30, "a state of the leader in the trace")


def test_a_crashed_agent_ends_the_run_with_a_clear_status(tmp_path):
    out = tmp_path / "run"
    # 100 s of wall time: the test acts long before the end, even when the host is slow to show the start
    proc = _start_background(out, "paper-field1", "--duration", "200", "--time-scale", "2", "--clock", "wall")
    try:
        _wait_started(out)
        pids = {p["role"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
        import os

        os.kill(pids["2"], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 1
        summary = json.loads(stdout)
        assert summary["status"] == "failed" and "agent 2" in summary["reason"] and "-9" in summary["reason"]
        assert summary["launch_error"] is None  # the launcher's word reached the trace: review says the same
        res = review(out / "trace.mcap")
        assert {k: res[k] for k in VERDICT_FIELDS} == {k: summary[k] for k in VERDICT_FIELDS}
        assert {p["role"]: p["exit_code"] for p in summary["processes"]}["2"] == -9
        trace = read_trace(out / "trace.mcap")  # finished and readable
        assert trace.metadata["run_id"] == summary["run_id"] and len(trace.states["0"]) > 0
    finally:
        kill_run(proc, out)


def test_ctrl_c_stops_everything_and_leaves_a_finished_trace(tmp_path):
    out = tmp_path / "run"
    # 100 s of wall time: the test acts long before the end, even when the host is slow to show the start
    proc = _start_background(out, "paper-field1", "--duration", "200", "--time-scale", "2", "--clock", "wall")
    try:
        _wait_started(out)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130 and time.monotonic() - t0 < 30
        summary = json.loads(stdout)
        assert summary["status"] == "interrupted"
        assert all(p["exit_code"] is not None for p in summary["processes"])
        trace = read_trace(out / "trace.mcap")
        assert trace.metadata["scenario_toml"] and len(trace.states["1"]) > 0
        assert set(trace.diags) == {"0", "1", "2"}  # the agents' final reports made it
        assert all(d["status"] == "interrupted" for d in trace.diags.values())
    finally:
        kill_run(proc, out)


def test_processes_started_by_hand_with_a_router_as_on_several_hosts(tmp_path):
    """The multi-host recipe of README, on loopback: a router, each process started on its own
    with --connect to it, and `triseek start` to coordinate; field and recorder stop by themselves."""
    from deploy.run.topology import free_port

    port = free_port()
    router = f"tls/127.0.0.1:{port}"
    keystore = tmp_path / "keys"
    made = subprocess.run(TRISEEK + ["keystore", str(keystore), "--run", "handmade"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    scenario = ROOT / "deploy" / "scenarios" / "paper-field1.toml"
    sc_path = tmp_path / "short.toml"
    doc = __import__("tomllib").loads(scenario.read_text())
    doc["run"].update(duration=2.0, time_scale=1.0)
    sc_path.write_text(to_toml(doc))
    client = ["--zenoh-config", str(ROOT / "deploy" / "zenoh" / "client.json5"), "--mode", "client", "--connect", router,
              "--keystore", str(keystore)]
    common = ["--scenario", str(sc_path), "--run", "handmade"]
    trace = tmp_path / "trace.mcap"
    procs = []
    try:
        procs.append(subprocess.Popen(TRISEEK + ["router", "--listen", router, "--keystore", str(keystore)], cwd=ROOT))
        procs.append(subprocess.Popen([sys.executable, "-m", "field_service", *common, *client], cwd=ROOT))
        procs.append(subprocess.Popen([sys.executable, "-m", "deploy.nodes.recorder", *common, "--out", str(trace), *client], cwd=ROOT))
        for i in "012":
            procs.append(subprocess.Popen([sys.executable, "-m", "agents", "--id", i, *common, *client], cwd=ROOT))
        start = subprocess.run(TRISEEK + ["start", str(sc_path), "--run", "handmade", "--json", *client],
                               cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert start.returncode == 0, start.stderr
        report = json.loads(start.stdout)
        assert report["outcome"] == "finished" and report["steps"] == 20 and 0 < report["final_error_m"] < 1000, report
        for p in procs[1:]:
            assert p.wait(30) == 0  # agents finished; field and recorder stopped on "stop"
        tr = read_trace(trace)
        # every agent ran all 20 steps and reported; a state may be missing where a VM stall
        # made a field query time out (counted in field_failures, and allowed here)
        assert set(tr.diags) == {"0", "1", "2"} and all(d["steps"] == 20 for d in tr.diags.values())
        for i in "012":
            assert len(tr.states[i]) + tr.diags[i]["field_failures"] >= 21 - 1, tr.diags[i]
        # the launcher's outcome is in the trace: its verdict is the run's, judged from it alone
        assert tr.service_diags["launcher"]["status"] == "finished"
        rev = review(trace)
        assert rev["status"] != "failed"
        # processes started by hand, in any order: one session per role, whatever log lines the
        # recorder missed before it subscribed
        assert {r: len(z) for r, z in rev["sources"]["sessions"].items()} == dict.fromkeys(
            ("0", "1", "2", "field", "launcher", "recorder"), 1), rev["sources"]
        assert not any("Zenoh session" in why for why in rev["reasons"]), rev["reasons"]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)


@pytest.mark.xdist_group(CPU_GROUP)
def test_review_of_a_distributed_run_agrees_with_its_summary_and_reruns_from_its_trace(tmp_path, capfd):
    out = tmp_path / "run"
    code, stdout, stderr = _run(out, "paper-field1", "--duration", "20", "--time-scale", "5", "--clock", "wall")
    assert code == 0, stdout + stderr
    summary = json.loads(stdout)
    code, stdout, stderr = triseek_main(capfd, "review", str(out / "trace.mcap"), "--json")
    assert code == 0, stderr
    res = json.loads(stdout)
    # (two norms of the same vector, computed as a row of an array and alone: equal to 1 ulp)
    assert res["final_error_m"] == pytest.approx(summary["final_error_m"], rel=1e-12)
    assert res["final_step"] == summary["steps"] == 200
    assert res["deadline_misses"] == summary["deadline_misses"]
    assert res["ideal_final_error_m"] == pytest.approx(summary["ideal_final_error_m"], rel=1e-9)
    assert {k: res[k] for k in VERDICT_FIELDS} == {k: summary[k] for k in VERDICT_FIELDS}  # one judge
    # ok, or (on a loaded host) degraded by the host's deadline misses alone
    assert res["status"] == "ok" or (res["status"] == "degraded" and len(res["reasons"]) == 1
                                     and "missed their deadline" in res["reasons"][0]), res["reasons"]
    assert res["metadata"]["engine"] == "zenoh" and res["metadata"]["zenoh_version"] == "1.10.2"
    # channel counts against the mcap package's own reader
    from mcap.reader import make_reader

    with (out / "trace.mcap").open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert sum(res["channels"].values()) == stats.message_count
    # Zenoh is reliable on loopback: every directed link delivered everything, with a real delay.
    # Two host-stall effects are allowed for: a step whose field query timed out is not
    # published (so not expected), and a reply that came after its agent stopped waiting was
    # not taken (lost on field -> i, counted in that agent's field_failures).
    # And at the tail: a state a late sender publishes after the receiver's final report is
    # never observed, so review counts it lost -- allowed only within the last 5 steps.
    assert len(res["links"]) == 12
    tr = read_trace(out / "trace.mcap")
    for link, st in res["links"].items():
        src, dst = link.split("->")
        if src == "field":
            allowed = res["agents"][dst]["field_failures"]
        elif dst == "field":
            allowed = 0
        else:
            got = {row[1] for row in tr.received[dst] if row[0] == src}
            missing = {k for k, row in tr.steps[src].items() if row[6] and k <= max(tr.steps[dst]) - 1} - got
            assert all(k >= 200 - 5 for k in missing), (link, sorted(missing))
            allowed = len(missing)
        assert st["lost"] <= allowed and st["delivered"] + st["lost"] == st["expected"] >= 190, (link, st)
        assert 0 < st["delay_p50_s"] <= st["delay_p99_s"] <= st["delay_max_s"], (link, st)
    # the links' delays (receive reports -> trace -> review) against the agents' own latency
    # counters (kept in the agent, sent in its final diag): same deliveries, other code paths
    from common.io.judge import link_stats

    _links, delays = link_stats(read_trace(out / "trace.mcap"))
    for i, peers in (("0", "12"), ("1", "02"), ("2", "01")):
        both = np.concatenate([delays[f"{j}->{i}"] for j in peers])
        assert np.median(both) == pytest.approx(summary["state_latency_s"][i]["latency_p50_s"] * 5.0, rel=1e-6)
    # every process's log is in the trace, Foxglove-ready
    logs = {t.rsplit("/", 1)[-1] for t in res["channels"] if "/log/" in t}
    assert logs >= {"0", "1", "2", "field", "recorder", "launcher"} and res["channels"]["/triseek/log"] >= 6
    # from their first lines on: the recorder is up before the others start (the field
    # service's start-up line was missing when it started first)
    texts = {(sender, text) for _ns, sender, _level, text in tr.logs}
    assert any(s == "field" and t.startswith("alive; serving") for s, t in texts), sorted(texts)
    assert any(s == "recorder" and t.startswith("trace ") for s, t in texts), sorted(texts)
    # a clean end is not a warning: agents finishing a few ms apart is no peer "gone"
    for i in "012":
        text = (out / f"agent{i}.log").read_text()
        assert "gone (liveliness)" not in text, text

    again = tmp_path / "again"
    code, stdout, stderr = _run(again, "--from-trace", str(out / "trace.mcap"), "--duration", "5")
    assert code == 0, stdout + stderr
    first, second = read_trace(out / "trace.mcap"), read_trace(again / "trace.mcap")
    a = parse_scenario(__import__("tomllib").loads(first.metadata["scenario_toml"]))
    b = parse_scenario(__import__("tomllib").loads(second.metadata["scenario_toml"]))
    assert b.run.duration == 5.0 and b.run.time_scale == a.run.time_scale == 5.0
    assert np.array_equal(a.initial, b.initial) and a.run.seed == b.run.seed and a.field == b.field


@pytest.mark.xdist_group(CPU_GROUP)
def test_a_recorder_killed_mid_run_leaves_a_trace_review_reads_and_recover_completes(tmp_path, capfd):
    out = tmp_path / "run"
    ts = 10.0
    proc = _start_background(out, "paper-field1", "--duration", "300", "--time-scale", str(ts), "--clock", "wall")
    try:
        _wait_started(out)
        time.sleep(3.0)
        pids = {p["role"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
        import os

        os.kill(pids["recorder"], signal.SIGKILL)
        kill_wall = time.time()
        stdout, _ = proc.communicate(timeout=60)
        assert proc.returncode == 1 and "recorder" in json.loads(stdout)["reason"]
    finally:
        kill_run(proc, out)
    trace = out / "trace.mcap"
    code, stdout, stderr = triseek_main(capfd, "review", str(trace), "--json")
    assert code == 0, stderr
    res = json.loads(stdout)
    assert res["truncated"] is True and res["status"] == "failed" and res["reasons"][0].startswith("trace truncated")
    summary = json.loads((out / "summary.json").read_text())
    assert {k: res[k] for k in VERDICT_FIELDS} == {k: summary[k] for k in VERDICT_FIELDS}  # one judge
    # at most the last second (wall) of the run is lost: compare with the start time on the wire
    import msgpack
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message

    topics, start_wall = {}, None
    with trace.open("rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and topics.get(rec.channel_id, "").endswith("/control"):
                    start_wall = msgpack.unpackb(rec.data)["start_wall"]
        except Exception:  # the torn end
            pass
    assert start_wall is not None
    sim_at_kill = (kill_wall - start_wall) * ts
    last_sim = res["final_step"] * 0.1
    assert sim_at_kill - last_sim <= (1.0 + 0.5) * ts, (sim_at_kill, last_sim)  # 1 s flush + 0.5 s slack

    code, stdout, stderr = triseek_main(capfd, "trace", "recover", str(trace), "--in-place", "--json")
    assert code == 0, stderr
    assert json.loads(stdout)["complete"] is True
    from mcap.reader import make_reader

    with trace.open("rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == res["messages"]
    assert read_trace(trace).truncated is False


def _faulty_doc(field1_doc, seed, **faults):
    doc = copy.deepcopy(field1_doc)
    doc["run"].update(duration=60.0, time_scale=5.0, seed=seed)
    doc["faults"] = faults
    return doc


def test_a_crashed_follower_ends_a_distributed_run_degraded_with_a_readable_trace(tmp_path, field1_doc):
    from common.io.review import review

    doc = _faulty_doc(field1_doc, 1, processes=[{"role": "2", "action": "crash", "at": 20.0}])
    doc["run"]["duration"] = 40.0
    path = tmp_path / "crash.toml"
    path.write_text(to_toml(doc))
    out = tmp_path / "run"
    code, stdout, stderr = _run(out, str(path))
    summary = json.loads(stdout)
    assert code == 0 and summary["status"] == "degraded", summary
    assert summary["reason"] == "agent 2 crashed at t=20 s (injected)"
    assert {p["role"]: p["exit_code"] for p in summary["processes"]} == {"field": 0, "recorder": 0, "0": 0, "1": 0, "2": -9}
    res = review(out / "trace.mcap")
    assert res["status"] == "degraded" and res["reason"] == "agent 2 crashed at t=20 s (injected)"
    assert set(res["agents"]) == {"0", "1"}
    # the leader saw agent 2 go (the tick that crashed it) and held position: no gradient after the crash
    tr = read_trace(out / "trace.mcap")
    late = [row for k, row in tr.steps["0"].items() if k > 230]
    assert late and all(row[3] is None for row in late)
    assert tr.diags["0"]["peers_gone"] == 1


@pytest.mark.xdist_group(CPU_GROUP)
def test_a_wall_run_carries_out_the_process_fault_schedule_with_signals(tmp_path, field1_doc):
    """The wall world executes the one schedule (common/process_faults.py) as timers on the run's
    clock: SIGSTOP and SIGCONT for a pause, SIGKILL for a crash."""
    doc = _faulty_doc(field1_doc, 1, processes=[{"role": "1", "action": "crash", "at": 12.0},
                                                {"role": "2", "action": "pause", "at": 5.0, "duration": 2.0}])
    doc["run"].update(duration=20.0, clock="wall")
    path = tmp_path / "wall-faults.toml"
    path.write_text(to_toml(doc))
    out = tmp_path / "run"
    code, stdout, stderr = _run(out, str(path))
    summary = json.loads(stdout)
    assert code == 0 and summary["status"] == "degraded" and summary["clock"] == "wall", summary
    # in the order the signals went, which is the schedule's
    assert summary["reason"].startswith("agent 2 paused for 2 s at t=5 s (injected); agent 1 crashed at t=12 s "
                                        "(injected)"), summary["reason"]
    assert {p["role"]: p["exit_code"] for p in summary["processes"]} == {"field": 0, "recorder": 0, "0": 0, "1": -9, "2": 0}
    tr = read_trace(out / "trace.mcap")
    assert max(tr.states["2"]) > 150 and max(tr.states["1"]) < 130  # agent 2 resumed; agent 1 is gone


@pytest.mark.xdist_group(CPU_GROUP)
def test_a_wall_run_that_misses_its_deadlines_says_degraded(tmp_path):
    """Two CPU hogs and a pace no host keeps (0.2 ms of wall per step): the run measured the
    host, so it must not say ok; the host's lateness measured in the run is in the summary."""
    hog = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end:\n    pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", hog]) for _ in range(2)]
    out = tmp_path / "run"
    try:
        proc = subprocess.Popen(TRISEEK + ["run", "paper-field1", "--duration", "100", "--clock", "wall",
                                           "--time-scale", "500", "--out", str(out), "--json"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            kill_run(proc, out)
    finally:
        for p in hogs:
            p.kill()
            p.wait(10)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["deadline_misses"] > 0.001 * 3 * summary["steps"], summary  # the premise
    assert summary["status"] == "degraded" and "time_scale 500" in summary["reason"], summary
    assert "warning" in stderr and "missed their deadline" in stderr
    host = summary["host_lateness_ms"]
    assert 0 <= host["p50"] <= host["p99"] <= host["max"], host
    # the host was overrun, the record was not: every report and diag reached the (SCHED_OTHER)
    # recorder -- Zenoh's shared-memory path lost most reports here (common.io.transport)
    assert "trace incomplete" not in summary["reason"], summary["reason"]
    # every agent and the field service say what scheduling they got (as root: what they asked for)
    assert set(summary["realtime"]) == {"0", "1", "2", "field"} and all(summary["realtime"].values()), summary
    if os.geteuid() == 0:
        # above any lockstep run's processes, which may hold a core for long stretches
        assert all(v == f"SCHED_FIFO {WALL_PRIORITY}" for v in summary["realtime"].values()), summary["realtime"]
    assert summary["field_cpu_ms_per_query"] > 0
    trace_end = read_trace(out / "trace.mcap").metadata
    assert json.loads(trace_end["host_lateness_ms"]) == host


def test_a_sigkilled_launcher_leaves_no_orphans_and_a_finished_trace(tmp_path):
    """The children die with their launcher (PR_SET_PDEATHSIG: SIGTERM), and the recorder
    still finishes the trace on that SIGTERM."""
    import os

    out = tmp_path / "run"
    # 100 s of wall time: the test acts long before the end, even when the host is slow to show the start
    proc = _start_background(out, "paper-field1", "--duration", "200", "--time-scale", "2", "--clock", "wall")
    pids = {}
    try:
        _wait_started(out)
        pids = {p["role"]: p["pid"] for p in json.loads((out / "processes.json").read_text())}
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)

        def all_gone():
            return not still_running(pids.values())

        try:
            wait_for(all_gone, 60, "every child of the killed launcher to exit")
        except AssertionError:
            left = {r: open(f"/proc/{p}/stat").read().split(")")[1].split()[0] for r, p in pids.items()
                    if os.path.exists(f"/proc/{p}/stat")}
            raise AssertionError(f"still there after 60 s (role: state): {left}") from None
        trace = read_trace(out / "trace.mcap")
        assert not trace.truncated and len(trace.states["0"]) > 0
        # the recorder, told to stop together with the agents, took their last words first
        assert set(trace.diags) >= {"0", "1", "2"}, sorted(trace.diags)
    finally:
        kill_run(proc, out)
        from deploy.run.launcher import remove_stale_keystores

        remove_stale_keystores()  # the killed launcher's (a next run would remove it too)
