"""What a trace lacks against its senders' own counts, and what the agents could not do
(common.io.audit): checked on in-process traces, whole and with messages taken out."""

import copy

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


def _failed_on_the_wall(tr, agent: str, fates: dict):
    """``tr`` with ``agent``'s measurements of the steps in ``fates`` failed, each query
    ``"late"`` (taken by the field service after its deadline), ``"in time"`` (taken in time,
    its reply lost or late) or ``"never"`` (never taken), as a wall-clock run would record them."""
    from common.io.trace.tables import ReceivedTable

    tr = copy.deepcopy(tr)
    dt = 0.1
    by_seq = {}
    for k, fate in fates.items():
        row = tr.steps[agent][k]
        tr.steps[agent][k] = row._replace(published=0)
        by_seq[row.queries] = (k, fate)
    took = ReceivedTable()
    kept = []
    for r in tr.received["field"]:
        k, fate = by_seq.get(r.seq, (None, None)) if r.sender == agent else (None, None)
        if fate == "never":
            continue
        kept.append(r._replace(recv_s=(k + 1) * dt + 0.05) if fate == "late" else r)
    took.extend(kept)
    tr.received["field"] = took
    tr.service_diags = {**tr.service_diags, "field": {**tr.service_diags["field"], "answered": len(kept)}}
    tr.diags = {r: ({**d, "field_failures": len(fates)} if r == agent else d) for r, d in tr.diags.items()}
    return tr


def test_on_the_wall_a_failed_measurement_is_told_by_where_its_query_went(clean):
    """A wall-clock run whose plan touches no field query: each failed measurement's query is
    followed in the field service's receipts. Taken after its deadline, or in time with no reply
    back by then, is the host's doing; never taken is a loss the plan does not make, and then
    the host is not blamed. In virtual time, or with a fault on the agent's field link, the
    shortfall says only that they failed."""
    sc, tr, doc = clean
    plain = "agent 1 could not measure 3 times (field queries failed)"
    hosts = _failed_on_the_wall(tr, "1", {50: "late", 51: "late", 52: "in time"})
    assert audit.shortfalls(hosts, sc) == [plain]  # in virtual time every failure is the plan's
    assert audit.shortfalls(hosts, sc, on_the_wall=True) == [
        "agent 1 could not measure 3 times (field queries failed; the fault plan touches none of them: the "
        "field service took 2 after their deadline, 1 taken in time had no reply back by it: the run measured "
        "the host)"]
    faulted = copy.deepcopy(doc)
    faulted["faults"] = {"links": [{"from": "field", "to": "1", "delay": 0.05}]}
    assert audit.shortfalls(hosts, parse_scenario(faulted), on_the_wall=True) == [plain]
    lost = _failed_on_the_wall(tr, "1", {50: "late", 60: "never", 61: "never"})
    assert audit.shortfalls(lost, sc, on_the_wall=True) == [
        "agent 1 could not measure 3 times (field queries failed; the fault plan touches none of them: the "
        "field service took 1 after their deadline, 2 never reached the field service, lost on a link the plan "
        "does not fault)"]
    # the field service's receipts short of what it answered, or the step rows short of the
    # failures: nothing is said of where they went, nor blamed on the host
    unknown = copy.deepcopy(hosts)
    unknown.service_diags["field"]["answered"] += 1
    other = copy.deepcopy(hosts)
    other.diags["1"]["field_failures"] = 4
    for t, n in ((unknown, 3), (other, 4)):
        assert audit.shortfalls(t, sc, on_the_wall=True) == [
            f"agent 1 could not measure {n} times (field queries failed; the fault plan touches none of them: "
            "where they went the trace cannot tell)"]