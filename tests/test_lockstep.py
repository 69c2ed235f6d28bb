"""The lockstep clock: real processes over real Zenoh, in virtual time agreed by messages.

The proof the trustworthy-instrument issue asks for: with no faults every position of every
step is the forward-Euler recursion (both gradient modes, both layouts); under fault plans --
the shipped sweep's corner points, a crash and pauses -- positions and delivered message sets
equal the in-process run bit for bit; and two CPU-burning processes beside it change nothing.
"""

import copy
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from agents.inproc import run_inproc
from common import ideal, keys, messages, roster
from common.io.judge import VERDICT_FIELDS
from common.io.proc import LOCKSTEP_PRIORITY
from common.io.review import review
from common.io.trace import read_trace
from common.scenario import load_scenario, to_toml
from deploy.run.coordinator import FREE_SPAN_INSTANTS, Coordinator
from deploy.study.sweep import load_sweep
from tests.conftest import CPU_GROUP, ROOT, triseek_run


def _run(out, *args, timeout=180):
    code, stdout, stderr = triseek_run(out, *args, timeout=timeout)
    assert code == 0, stdout + stderr
    return json.loads(stdout)


def _positions(trace, steps):
    """``(steps + 1, 3, 2)`` positions from a trace's states, NaN where an agent published none."""
    out = np.full((steps + 1, 3, 2), np.nan)
    for i, role in enumerate(roster.AGENTS):
        for k, st in trace.states.get(role, {}).items():
            out[k, i] = st.position
    return out


def _delivered(trace):
    """Per receiver, the set of (sender, seq) it took off a link."""
    return {r: {(row.sender, row.seq) for row in rows} for r, rows in trace.received.items()}


def _assert_same_as_inproc(out, tmp_path, summary=None, inproc_trace=False):
    """Positions, delivered sets and the agents' counts of the run in ``out`` equal the in-process
    run's (its record; with ``inproc_trace``, read back from the trace it writes); with
    ``summary`` (what ``triseek run`` printed), one judge: the verdict of its trace (what
    ``triseek review`` gives) is the summary's, field by field."""
    scenario = load_scenario(out / "scenario.toml")
    if inproc_trace:
        path = tmp_path / f"{out.name}-inproc.mcap"
        run = run_inproc(scenario, trace=path)
        ref = read_trace(path)
    else:
        run = run_inproc(scenario)
        ref = run.record
    dist = read_trace(out / "trace.mcap")
    steps = run.positions.shape[0] - 1
    np.testing.assert_array_equal(_positions(dist, steps), run.positions)  # bit for bit, NaN where none
    assert _delivered(dist) == _delivered(ref)
    for role in roster.AGENTS:
        if role in ref.diags:
            for key in ("steps", "deadline_misses", "wait_timeouts", "field_failures", "no_gradient_steps", "received"):
                assert dist.diags[role][key] == ref.diags[role][key], (role, key)
    if summary is not None:  # triseek review's path: the scenario as the trace stores it, and its judge
        rev = review(out / "trace.mcap")
        assert {k: rev[k] for k in VERDICT_FIELDS} == {k: summary[k] for k in VERDICT_FIELDS}
    return scenario, run


# both layouts and both gradient modes; the other two pairs are tests/test_system.py's wall-clock runs
@pytest.mark.parametrize("layout,mode", [("peer", "leader"), ("router", "local")])
def test_a_fault_free_lockstep_run_is_the_euler_recursion(tmp_path, layout, mode):
    out = tmp_path / "run"
    summary = _run(out, "paper-field1", "--duration", "30", "--layout", layout, "--gradient", mode)
    assert summary["status"] == "ok" and summary["clock"] == "lockstep" and summary["deadline_misses"] == 0
    if os.geteuid() == 0:  # below a wall-clock run's processes: nothing here waits for the wall
        assert set(summary["realtime"].values()) == {f"SCHED_FIFO {LOCKSTEP_PRIORITY}"}, summary["realtime"]
    # in local mode every step's instant but the first and the last is one superstep (states
    # published ahead); in leader mode, where the leader publishes after computing g, none is
    assert summary["lockstep"]["early_ticks"] == (299 if mode == "local" else 0), summary["lockstep"]
    # ... and all of those but the first the agents went through on their own (no fault to stop them)
    assert summary["lockstep"]["free_instants"] == (298 if mode == "local" else 0), summary["lockstep"]
    scenario, run = _assert_same_as_inproc(out, tmp_path)
    dist = _positions(read_trace(out / "trace.mcap"), 300)
    np.testing.assert_allclose(dist, ideal.euler(scenario), rtol=0, atol=1e-9)


def _corner_docs():
    """The shipped sweep's corner points (smallest and largest delay x loss), on a shorter run,
    and the largest with each delay compensation (the states' velocities and leader stamps cross Zenoh too)."""
    sweep = load_sweep(ROOT / "deploy" / "sweeps" / "delay-loss.toml")
    for delay in (min(sweep.delays), max(sweep.delays)):
        for loss in (min(sweep.losses), max(sweep.losses)):
            point = {"delay": delay, "loss": loss, "estimator": sweep.estimators[-1], "seed": sweep.seeds[0]}
            doc = sweep.scenario_doc(point, "zenoh")
            doc["run"]["duration"] = 60.0
            yield f"d{delay:g}-l{loss:g}", doc
    doc = copy.deepcopy(doc)
    doc["network"]["compensation"] = "predict"
    yield f"d{delay:g}-l{loss:g}-predict", doc
    doc = copy.deepcopy(doc)  # the leader capped, the followers tracking, their leader_stamp on the wire
    doc["network"]["compensation"] = "throttle"
    yield f"d{delay:g}-l{loss:g}-throttle", doc


@pytest.mark.parametrize("name", [name for name, _doc in _corner_docs()])
def test_lockstep_runs_equal_the_inproc_runs_at_the_sweeps_corners(tmp_path, name):
    doc = dict(_corner_docs())[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(to_toml(doc))
    out = tmp_path / name
    summary = _run(out, str(path))
    assert summary["clock"] == "lockstep", summary
    assert 0 < summary["lockstep"]["early_ticks"] < summary["lockstep"]["instants"], (name, summary["lockstep"])
    if name.startswith("d0-l0.9"):  # states on time but lost: an agent waits for one, never free
        assert summary["lockstep"]["free_instants"] == 0, summary["lockstep"]
    else:  # no faults, or every state after the next step (no agent waits for one): a delivery
        # makes no instant of its own (docs/step-semantics.md), one instant a step, and the agents
        # go through all but the first few on their own
        steps = round(doc["run"]["duration"] / doc["run"]["dt"])
        assert summary["lockstep"]["instants"] == steps, summary["lockstep"]
        assert summary["lockstep"]["free_instants"] >= steps - 5, summary["lockstep"]
    _assert_same_as_inproc(out, tmp_path, summary)
    if "-l0.9" in name:  # the plan's loss is in the per-link table, not in the status
        assert summary["status"] == "ok", summary["reasons"]
        assert sum(link["lost"] for k, link in summary["links"].items() if "field" not in k) > 0, summary["links"]


def _crash_and_pause_doc(field1_doc):
    doc = copy.deepcopy(field1_doc)
    doc["run"].update(duration=60.0, seed=4)
    links = [{"from": a, "to": b, "delay": 0.7, "jitter": 0.3, "loss": 0.2, "duplicate": 0.1}
             for a in roster.AGENTS for b in roster.AGENTS if a != b]
    links.append({"from": "1", "to": "field", "delay": 0.05, "loss": 0.1})
    doc["faults"] = {
        "links": links,
        "partitions": [{"links": [["0", "2"], ["2", "0"]], "start": 5.0, "end": 9.0}],
        "processes": [{"role": "2", "action": "pause", "at": 12.0, "duration": 4.0},
                      {"role": "field", "action": "pause", "at": 20.0, "duration": 1.5},
                      {"role": "1", "action": "crash", "at": 40.0}],
    }
    return doc


def test_a_lockstep_run_with_crash_and_pauses_equals_the_inproc_run(tmp_path, field1_doc):
    path = tmp_path / "crash-pause.toml"
    path.write_text(to_toml(_crash_and_pause_doc(field1_doc)))
    out = tmp_path / "crash-pause"
    summary = _run(out, str(path))
    assert summary["status"] == "degraded" and "agent 1 crashed at t=40 s" in summary["reason"]
    assert "agent 2 paused for 4 s at t=12 s" in summary["reason"]
    assert {p["role"]: p["exit_code"] for p in summary["processes"]}["1"] == -9
    # both ways through an instant: one superstep where every waking agent published ahead, two
    # around the faults, where no agent publishes ahead
    assert 0 < summary["lockstep"]["early_ticks"] < summary["lockstep"]["instants"], summary["lockstep"]
    assert summary["lockstep"]["free_instants"] == 0, summary["lockstep"]  # a field link faulted: never on their own
    # the richest run: the in-process trace file, read back, equals the distributed one too
    _assert_same_as_inproc(out, tmp_path, summary, inproc_trace=True)


def test_faults_at_one_instant_are_applied_in_the_schedules_order_in_both_worlds(tmp_path, field1_doc):
    """Two pauses and two crashes sharing their instants: the coordinator and the in-process
    world take ties in the one schedule's order (common/process_faults.py)."""
    doc = copy.deepcopy(field1_doc)
    doc["run"].update(duration=30.0, seed=2)
    doc["faults"] = {"processes": [{"role": "2", "action": "pause", "at": 8.0, "duration": 2.5},
                                   {"role": "0", "action": "pause", "at": 8.0, "duration": 2.5},
                                   {"role": "field", "action": "pause", "at": 8.0, "duration": 1.0},
                                   {"role": "2", "action": "crash", "at": 20.0},
                                   {"role": "1", "action": "crash", "at": 20.0}]}
    path = tmp_path / "ties.toml"
    path.write_text(to_toml(doc))
    out = tmp_path / "ties"
    summary = _run(out, str(path))
    assert summary["status"] == "degraded", summary
    assert {p["role"]: p["exit_code"] for p in summary["processes"]}["1"] == -9
    _assert_same_as_inproc(out, tmp_path)


@pytest.mark.slow
@pytest.mark.xdist_group(CPU_GROUP)
def test_two_cpu_hogs_beside_a_lockstep_run_change_nothing(tmp_path, field1_doc):
    """Under load, and with process faults only: between the faults the agents go through the
    instants on their own (no tick per step), and still see what the in-process agents see."""
    hog = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end:\n    pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", hog]) for _ in range(2)]
    try:
        doc = _crash_and_pause_doc(field1_doc)
        del doc["faults"]["links"], doc["faults"]["partitions"]
        path = tmp_path / "loaded.toml"
        path.write_text(to_toml(doc))
        out = tmp_path / "loaded"
        summary = _run(out, str(path))
    finally:
        for p in hogs:  # the load was the run's; the comparison below needs none
            p.kill()
            p.wait(10)
    assert summary["status"] == "degraded" and "agent 1 crashed at t=40 s" in summary["reason"]
    # free from the first early instant to each fault, after each pause has ended, and after the crash
    assert 0 < summary["lockstep"]["free_instants"] < summary["lockstep"]["early_ticks"], summary["lockstep"]
    _assert_same_as_inproc(out, tmp_path)


# -- the coordinator's decisions, without processes (a stand-in session) ----------------------------


class _Session:
    """Just what :class:`deploy.run.coordinator.Coordinator` uses of a Zenoh session: one publisher
    (its ticks, decoded into ``ticks``) and one subscriber (answers are handed in by the test)."""

    def __init__(self):
        self.ticks = []
        session = self

        class _Pub:
            def put(self, payload):
                session.ticks.append(messages.decode(payload))

            def undeclare(self):
                pass

        self._pub = _Pub()

    def declare_publisher(self, _key, **_qos):
        return self._pub

    def declare_subscriber(self, _key, _callback):
        return self._pub


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, run_id, done):
        self.key_expr = keys.clock_done(run_id, done.sender)
        self.payload = _Payload(messages.encode(done))


def _answer_all(coordinator, session, run_id, at, sent, ahead_t=None, free=0, sent_by=None):
    """Every agent answers the last tick: ``sent`` states each (``sent_by`` per agent overrides),
    the last one for ``ahead_t`` published ahead of it, after ``free`` instants run free."""
    tick = session.ticks[-1]
    for r in roster.AGENTS:
        n = (sent_by or {}).get(r, sent)
        coordinator._on_done(_Sample(run_id, messages.Done(r, tick.seq, at, n, ahead_t, False,
                                                           None if ahead_t is None else [ahead_t, 1], free)))
    return session.ticks[-1]


def _plan(doc_faults):
    from common.faults import FaultPlan, LinkSpec, Partition, ProcessFault
    return FaultPlan(links=tuple(LinkSpec(**s) for s in doc_faults.get("links", ())),
                     partitions=tuple(Partition(**p) for p in doc_faults.get("partitions", ())),
                     processes=tuple(ProcessFault(**p) for p in doc_faults.get("processes", ())))


#: Where a free stretch from the early tick at 0.1 s (dt 0.1) ends with no fault before it.
SPAN_END = 0.1 + FREE_SPAN_INSTANTS * 0.1


@pytest.mark.parametrize("faults,free_until", [
    ({}, SPAN_END),  # nothing in the plan: free for the longest span
    ({"processes": [{"role": "2", "action": "crash", "at": 5.0}]}, 5.0),  # up to the next fault
    ({"processes": [{"role": "2", "action": "crash", "at": 500.0}]}, SPAN_END),
    ({"processes": [{"role": "field", "action": "pause", "at": 0.05, "duration": 1.0}]}, None),  # a pause to end
    ({"links": [{"src": "0", "dst": "1", "loss": 0.1}]}, None),  # the network layer drops: never free
    ({"links": [{"src": "field", "dst": "1", "delay": 0.05}]}, None),  # a field reply delayed
    ({"partitions": [{"links": (("0", "2"),), "start": 50.0, "end": 60.0}]}, None),
    # every state of a link past the next step (0.2 +- 0.05 s, dt 0.1): no one waits, free
    ({"links": [{"src": "0", "dst": "1", "delay": 0.2, "jitter": 0.05, "loss": 0.5}]}, SPAN_END),
    ({"links": [{"src": "0", "dst": "1", "delay": 0.2, "jitter": 0.1}]}, None),  # one copy could make it
    ({"links": [{"src": "*", "dst": "*", "delay": 0.3}]}, None),  # the field's links too
])
def test_the_coordinator_lets_the_agents_run_free_only_where_nothing_else_can_happen(faults, free_until):
    run_id, session = "unit", _Session()
    coordinator = Coordinator(session, run_id, _plan(faults), dt=0.1)
    _start(coordinator, session, run_id)
    tick = session.ticks[-1]
    if tick.stamp < 0.1:  # a fault's instant comes first (the field's pause): a plain tick, then 0.1
        assert tick.early is None and tick.free_until is None
        tick = _answer_all(coordinator, session, run_id, tick.stamp, 2, ahead_t=0.1)
    assert tick.stamp == 0.1 and tick.early == {r: 2 for r in roster.AGENTS}
    assert tick.free_until == free_until, tick


def _start(coordinator, session, run_id):
    """The first instant, t = 0: each agent publishes its step-0 state (one superstep), then
    takes the others', steps and publishes its state for t = 0.1 ahead (a second): the
    coordinator's next tick is the early one for 0.1 (or a fault's before it)."""
    coordinator._tick([], [])
    assert session.ticks[-1].stamp == 0.0
    _answer_all(coordinator, session, run_id, 0.0, 1)
    assert session.ticks[-1].stamp == 0.0  # what was published is taken at the same instant
    _answer_all(coordinator, session, run_id, 0.0, 2, ahead_t=0.1)


def test_the_coordinator_fails_a_run_whose_agents_ran_free_unevenly():
    run_id, session = "unit", _Session()
    coordinator = Coordinator(session, run_id, _plan({}))
    _start(coordinator, session, run_id)
    assert session.ticks[-1].free_until == math.inf
    # after 10 instants run free (0.2 ... 1.1) each agent has published 10 more and one ahead for
    # 1.2, 13 in all -- but agent 2 one fewer: the run cannot go on, and says who
    _answer_all(coordinator, session, run_id, 1.1, 13, ahead_t=1.2, free=10, sent_by={"2": 12})
    assert coordinator._over and "agent 2 published 9 states in 10 instants" in str(coordinator._error)

    run_id, session = "unit", _Session()
    coordinator = Coordinator(session, run_id, _plan({}))
    _start(coordinator, session, run_id)
    tick = session.ticks[-1]
    for r, free in zip(roster.AGENTS, (10, 10, 9)):  # one stopped an instant short
        coordinator._on_done(_Sample(run_id, messages.Done(r, tick.seq, round(0.1 + 0.1 * free, 9), 3 + free,
                                                           None, False, None, free)))
    assert coordinator._over and "ran free to different instants" in str(coordinator._error)

    run_id, session = "unit", _Session()  # and the even case goes on: to the next instant
    coordinator = Coordinator(session, run_id, _plan({}))
    _start(coordinator, session, run_id)
    tick = _answer_all(coordinator, session, run_id, 1.1, 13, ahead_t=1.2, free=10)
    assert coordinator._error is None and coordinator.free_instants == 10 and coordinator.early_ticks == 12
    assert tick.stamp == 1.2 and tick.early == {r: 13 for r in roster.AGENTS} and tick.free_until == math.inf
