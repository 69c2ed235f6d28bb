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


def test_on_the_wall_a_failed_measurement_the_plan_cannot_explain_is_the_hosts(clean):
    """A wall-clock run whose plan touches no field query: its failed measurements are replies
    after their deadline, which the shortfall lays at the host's door; with a fault on an agent's
    field link, or in virtual time, it says only that they failed."""
    sc, tr, doc = clean
    tr = copy.copy(tr)
    tr.diags = {r: ({**d, "field_failures": 2} if r == "1" else d) for r, d in tr.diags.items()}
    plain = "agent 1 could not measure 2 times (field queries failed)"
    assert audit.shortfalls(tr, sc) == [plain]  # in virtual time every failure is the plan's
    [host] = audit.shortfalls(tr, sc, on_the_wall=True)
    assert host.startswith(plain[:-1]) and "the run measured the host" in host
    faulted = copy.deepcopy(doc)
    faulted["faults"] = {"links": [{"from": "field", "to": "1", "delay": 0.05}]}
    assert audit.shortfalls(tr, parse_scenario(faulted), on_the_wall=True) == [plain]
