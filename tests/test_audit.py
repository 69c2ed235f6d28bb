"""What a trace lacks against its senders' own counts, and what the agents could not do
(common.io.audit): checked on in-process traces, whole and with messages taken out."""

import copy
import dataclasses

import pytest

from agents.inproc import run_inproc
from common.io import audit
from common.io.trace import read_trace
from common.scenario import parse_scenario


@pytest.fixture(scope="module")
def clean(tmp_path_factory, request):
    import tomllib

    from tests.conftest import SCENARIOS

    doc = tomllib.loads((SCENARIOS / "paper-field1.toml").read_text())
    doc["run"]["duration"] = 20.0
    sc = parse_scenario(doc)
    path = tmp_path_factory.mktemp("audit") / "t.mcap"
    run_inproc(sc, trace=path)
    return sc, read_trace(path), doc


def test_a_whole_trace_lacks_nothing(clean):
    sc, tr, _ = clean
    assert audit.missing(tr, sc) == [] and audit.shortfalls(tr, sc) == []
    assert all(tr.diags[a]["states_published"] == len(tr.states[a]) == 201 for a in "012")


def test_messages_taken_out_of_a_trace_are_named(clean):
    sc, tr, _ = clean
    tr = copy.deepcopy(tr)
    for k in range(50, 60):
        del tr.states["1"][k]
    for k in range(100, 150):
        del tr.steps["2"][k]
    del tr.diags["0"]
    del tr.service_diags["field"]
    assert audit.missing(tr, sc) == [
        "the trace has no final diag from agent 0",
        "the trace holds 191 of the 201 states agent 1 sent",
        "the trace holds 151 of the 201 step rows agent 2 sent",
        "the trace has no final diag from the field",
    ]


def test_failed_measurements_are_shortfalls_and_a_planned_crash_sends_no_diag(clean, tmp_path):
    _, _, doc = clean
    doc = copy.deepcopy(doc)
    doc.setdefault("faults", {})["processes"] = [{"role": "field", "action": "crash", "at": 10.0}]
    sc = parse_scenario(doc)
    run_inproc(sc, trace=tmp_path / "t.mcap")
    tr = read_trace(tmp_path / "t.mcap")
    assert audit.missing(tr, sc) == []  # the crashed field service owes no diag
    short = audit.shortfalls(tr, sc)
    failed = {a: tr.diags[a]["field_failures"] for a in "012"}
    assert all(n > 0 for n in failed.values())
    assert short == [f"agent {a} could not measure {failed[a]} times (field queries failed)" for a in "012"]


def _failed_on_the_wall(tr, agent: str, taken: dict):
    """``tr`` with ``agent``'s measurements of the steps in ``taken`` failed, each query taken by
    the field service at the simulated time given (``None``: never taken), and its receipt
    taken a second time a second later (the first counts), as a wall-clock run records them."""
    from common.io.trace.tables import ReceivedTable

    tr = copy.deepcopy(tr)
    by_seq = {}
    for k, t in taken.items():
        row = tr.steps[agent][k]
        tr.steps[agent][k] = row._replace(published=0)
        by_seq[row.queries] = t
    kept = []
    for r in tr.received["field"]:
        if r.sender == agent and r.seq in by_seq:
            if by_seq[r.seq] is None:
                continue
            r = r._replace(recv_s=by_seq[r.seq])
            kept += [r, r._replace(recv_s=r.recv_s + 1.0)]
            continue
        kept.append(r)
    took = ReceivedTable()
    took.extend(kept)
    tr.received["field"] = took
    tr.service_diags = {**tr.service_diags, "field": {**tr.service_diags["field"], "answered": len(kept)}}
    tr.diags = {r: ({**d, "field_failures": len(taken)} if r == agent else d) for r, d in tr.diags.items()}
    return tr


def test_on_the_wall_a_failed_measurement_is_told_by_where_its_query_went(clean):
    """A wall-clock run whose plan touches no field query: each failed measurement's query is
    followed in the field service's receipts. Step k's query was waited for until t_(k+1), and
    at least 0.1 wall s from its sending; taken after that, it was late. Over a transport that
    loses nothing every such failure is the host's; over a best-effort one only when all were
    late. In virtual time, or with a fault on the agent's field link, the shortfall says only
    that they failed."""
    sc, tr, doc = clean
    assert len(tr.received["field"]) == tr.service_diags["field"]["answered"] > 0  # what the rule relies on
    dt = sc.run.dt
    sent = {r.seq: r.sent_s for r in tr.received["field"] if r.sender == "1"}
    query = {k: tr.steps["1"][k].queries for k in (50, 51, 52, 53)}
    one = dataclasses.replace(sc, run=dataclasses.replace(sc.run, time_scale=1.0))
    ends = {k: max((k + 1) * dt, sent[query[k]] + 0.1) for k in query}  # at time_scale 1
    late_and_not = {50: ends[50] + 1e-6, 51: ends[51] + 0.2, 52: ends[52], 53: ends[53] - 0.05}
    hosts = _failed_on_the_wall(tr, "1", late_and_not)
    plain = "agent 1 could not measure 4 times (field queries failed)"
    assert audit.shortfalls(hosts, one) == [plain]  # in virtual time every failure is the plan's
    told = ("agent 1 could not measure 4 times (field queries failed; the fault plan touches none of them: the "
            "field service took 2 after the agent had stopped waiting, 2 taken in time had no reply back by then")
    assert audit.shortfalls(hosts, one, on_the_wall=True) == [told + ": the run measured the host)"]
    udp = dataclasses.replace(one, transport="udp")
    assert audit.shortfalls(hosts, udp, on_the_wall=True) == [told + ": late, or lost on a best-effort link)"]
    all_late = _failed_on_the_wall(tr, "1", {50: ends[50] + 0.01, 51: ends[51] + 0.01})
    assert audit.shortfalls(all_late, udp, on_the_wall=True) == [
        "agent 1 could not measure 2 times (field queries failed; the fault plan touches none of them: the "
        "field service took 2 after the agent had stopped waiting: the run measured the host)"]
    # at time_scale 5 the 0.1 wall s a query may always wait is 0.5 simulated s
    five = dataclasses.replace(sc, run=dataclasses.replace(sc.run, time_scale=5.0))
    assert audit.failed_queries(hosts, "1", five, 4) == (0, 4, 0) != audit.failed_queries(hosts, "1", one, 4)
    faulted = copy.deepcopy(doc)
    faulted["faults"] = {"links": [{"from": "field", "to": "1", "delay": 0.05}]}
    assert audit.shortfalls(hosts, parse_scenario(faulted), on_the_wall=True) == [plain]
    lost = _failed_on_the_wall(tr, "1", {50: ends[50] + 0.01, 60: None, 61: None})
    assert audit.failed_queries(lost, "1", one, 3) == (1, 0, 2)
    assert audit.shortfalls(lost, udp, on_the_wall=True) == [
        "agent 1 could not measure 3 times (field queries failed; the fault plan touches none of them: the "
        "field service took 1 after the agent had stopped waiting, the field service has no receipt of 2: late, "
        "or lost on a best-effort link)"]
    # the field service's receipts not as many as it answered, or the step rows not as many as
    # the failures: where they went is not said
    unknown = copy.deepcopy(hosts)
    unknown.service_diags["field"]["answered"] += 1
    other = copy.deepcopy(hosts)
    other.diags["1"]["field_failures"] = 5
    for t, n in ((unknown, 4), (other, 5)):
        assert audit.failed_queries(t, "1", one, n) is None
        assert audit.shortfalls(t, udp, on_the_wall=True) == [
            f"agent 1 could not measure {n} times (field queries failed; the fault plan touches none of them: "
            "the trace cannot tell where they went, late or lost on a best-effort link)"]
