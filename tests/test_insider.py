"""An insider holding one role's key against the lockstep protocol (issue 29, section 1).

The coordinator takes from ``@clock/done/<role>`` only what can be that role's answer to the
current tick, counts the rest, and the judge makes a run with any such count ``degraded``: the
acceptance rule on a stand-in session, the counts in the launcher's outcome as the judge reads
them, and a real secured run with a forger holding agent 2's credentials (under an id of its
own, so that the ACL refuses it: :mod:`tests.test_insider_ids`).
"""

import copy
import json
import subprocess

import pytest

from common import keys, messages, roster
from common.io.judge import judge, launch_outcome
from deploy.run.coordinator import DONE_MAX_BYTES, Coordinator
from tests.test_bad_input import inproc_trace  # noqa: F401 (a fixture: an in-process run's trace)
from tests.test_lockstep import _answer_all, _assert_same_as_inproc, _Payload, _plan, _Session, _start

RUN = "insider-unit"
GENUINE, FORGER = "genuine-2", "forger-2"


class _Stamp:
    def __init__(self, zid: str):
        self._zid = zid

    def get_id(self) -> str:
        return self._zid


class _Sample:
    """A sample on ``role``'s answer key as Zenoh hands it: payload and the publisher's session id."""

    def __init__(self, role: str, payload: bytes, source: str | None):
        self.key_expr = keys.clock_done(RUN, role)
        self.payload = _Payload(payload)
        self.timestamp = None if source is None else _Stamp(source)


def _done(seq, stamp=0.0, sent=1, finished=False, sender="2") -> bytes:
    return messages.encode(messages.Done(sender, seq, stamp, sent, None, finished))


def _genuine(seq, sender="2", stamp=1.1) -> bytes:
    """An agent's answer to the early tick of :func:`_started` (as :func:`_answer_all` gives it):
    10 instants run free to t = 1.1, 13 states published, the last ahead for 1.2."""
    return messages.encode(messages.Done(sender, seq, stamp, 13, 1.2, False, [1.2, 1], 10))


def _started():
    """A coordinator past t = 0 (two supersteps, agent 2's session known), waiting on the early tick."""
    session = _Session()
    coordinator = Coordinator(session, RUN, _plan({}))
    _start(coordinator, session, RUN)
    return coordinator, session


def test_a_forged_finished_answer_with_a_huge_seq_is_dropped_and_the_genuine_answers_go_on():
    coordinator, session = _started()
    tick = session.ticks[-1]
    coordinator._on_done(_Sample("2", _done(10**9, 1e9, 10**6, finished=True), FORGER))
    assert session.ticks[-1] is tick and not coordinator._over  # it neither ended nor moved the wait
    assert coordinator.dropped == {"2": 1}
    nxt = _answer_all(coordinator, session, RUN, 1.1, 13, ahead_t=1.2, free=10)  # the genuine answers
    assert nxt.seq == tick.seq + 1 and nxt.stamp == 1.2 and coordinator._error is None
    protocol = coordinator.protocol()
    assert protocol["dropped"] == {"2": 1} and protocol["foreign"] == {"2": 1}


@pytest.mark.parametrize("what,payload,source", [
    ("the next tick's seq", lambda seq: _genuine(seq + 1), None),
    ("an old tick's seq", lambda seq: _genuine(seq - 1), None),
    ("counts going back", lambda seq: _done(seq, 1.1, 1), None),
    ("a stamp before the tick's", lambda seq: _genuine(seq, stamp=0.0), None),
    ("another role's answer on its key", lambda seq: _genuine(seq, sender="1"), None),
    ("not a Done", lambda seq: b"\x00garbage", None),
    ("too large to be one", lambda seq: _genuine(seq) + b"\x00" * DONE_MAX_BYTES, None),
    ("the right answer from a second session", lambda seq: _genuine(seq), FORGER),
])
def test_an_answer_that_cannot_be_the_roles_answer_to_the_current_tick_is_dropped_and_counted(what, payload, source):
    """Each is dropped (the wait for agent 2 goes on), counted on agent 2's key, and the
    genuine answer still ends the wait; a second session is counted as such."""
    coordinator, session = _started()
    tick = session.ticks[-1]
    for r in ("0", "1"):
        coordinator._on_done(_Sample(r, _genuine(tick.seq, sender=r), None))
    coordinator._on_done(_Sample("2", payload(tick.seq), source))
    assert session.ticks[-1] is tick, what
    assert coordinator.dropped == {"2": 1}, what
    assert coordinator.protocol()["foreign"] == ({"2": 1} if source else {}), what
    coordinator._on_done(_Sample("2", _genuine(tick.seq), None))
    assert session.ticks[-1].seq == tick.seq + 1 and coordinator._error is None, what
    coordinator._on_done(_Sample("2", _genuine(tick.seq), None))  # the same answer again: not the current tick's
    assert coordinator.dropped == {"2": 2}, what


def test_answers_before_the_roles_first_one_taken_from_another_session_count_as_foreign():
    session = _Session()
    coordinator = Coordinator(session, RUN, _plan({}))
    coordinator._on_done(_Sample("2", _done(0, finished=True), FORGER))  # before the first tick
    coordinator._tick([], [])
    coordinator._on_done(_Sample("2", _done(10**9, finished=True), FORGER))  # before agent 2's first answer
    for r in roster.AGENTS:
        coordinator._on_done(_Sample(r, _done(1, 0.0, 1, sender=r), GENUINE if r == "2" else None))
    assert session.ticks[-1].seq == 2
    assert coordinator.protocol()["foreign"] == {"2": 2} and coordinator.dropped == {"2": 2}


def test_the_digest_is_of_what_was_sent_and_taken_in_order():
    runs = []
    for forged in (False, True):
        coordinator, session = _started()
        if forged:  # dropped answers are not in it
            coordinator._on_done(_Sample("2", _done(10**9, finished=True), FORGER))
        _answer_all(coordinator, session, RUN, 1.1, 13, ahead_t=1.2, free=10)
        runs.append(coordinator.protocol())
    assert runs[0]["digest"] == runs[1]["digest"] and len(runs[0]["digest"]) == 64
    assert runs[0]["messages"] == 4 + 3 * 3  # ticks 1-4, three answers to each of the first three
    coordinator, session = _started()
    _answer_all(coordinator, session, RUN, 1.2, 14, ahead_t=1.3, free=11)
    assert coordinator.protocol()["digest"] != runs[0]["digest"]


def _with_outcome(tr0, outcome: dict):
    tr = copy.copy(tr0)
    tr.service_diags = {**tr0.service_diags, roster.LAUNCHER: outcome}
    return tr


def test_the_judge_makes_a_run_whose_coordinator_dropped_answers_degraded_naming_them(inproc_trace):
    scenario, tr0 = inproc_trace
    clean = {"dropped": {}, "foreign": {}, "digest": "0" * 64, "messages": 10}
    for protocol in (None, clean):
        assert judge(_with_outcome(tr0, launch_outcome("finished", None, [], 1.0, None, protocol)),
                     scenario, ideal=False).status == "ok"
    forged = {**clean, "dropped": {"2": 3}, "foreign": {"2": 2}}
    verdict = judge(_with_outcome(tr0, launch_outcome("finished", None, [], 1.0, None, forged)), scenario, ideal=False)
    assert verdict.status == "degraded"
    assert verdict.reasons == ("the lockstep coordinator dropped 3 answers to its ticks that were not their role's "
                               "answer to the current tick, 2 from a second Zenoh session for a role "
                               "(agent 2: 3, 2 from another session)",)
    for odd in (b"\x01", -2, 1.5, "3", None):
        outcome = {**launch_outcome("finished", None, [], 1.0, None, clean), "protocol_dropped": odd}
        verdict = judge(_with_outcome(tr0, outcome), scenario, ideal=False)
        assert verdict.status == "degraded" and "lockstep protocol are not counts" in verdict.reason, odd


def test_answers_from_a_second_session_with_agent_2s_key_never_reach_the_coordinator(tmp_path, field1_doc,
                                                                                     triseek_cmd):
    """A real secured lockstep run with link faults (every instant ticked); a second Zenoh session
    holding agent 2's credentials under an id of its own, linked to the launcher before the
    agents start, answers for agent 2 blind (the ACL does not let it subscribe to the ticks):
    ``finished`` with a huge seq and with every seq from 1, until the run ends. The launcher's
    ACL refuses every one: the coordinator drops none (none reached it), every position and
    delivery equals the in-process run's, and the verdict is ``ok``."""
    import time

    import zenoh

    from common.io.security import make_keystore, new_zid, role_ids
    from common.io.transport import zenoh_config
    from common.scenario import to_toml
    from tests.conftest import ROOT
    from tests.zenoh_util import kill_run, wait_for

    run_id = "insider-lockstep"
    doc = copy.deepcopy(field1_doc)
    doc["run"]["duration"] = 60.0
    doc["faults"] = {"links": [{"from": a, "to": b, "delay": 0.2, "loss": 0.1}
                               for a in roster.AGENTS for b in roster.AGENTS if a != b]}
    path = tmp_path / "lossy.toml"
    path.write_text(to_toml(doc))
    ks = make_keystore(tmp_path / "ks", run_id)
    ids = role_ids(ks)
    out = tmp_path / "run"
    proc = subprocess.Popen([*triseek_cmd, "run", str(path), "--keystore", str(ks), "--out", str(out), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    forger, forged, linked = None, 0, False
    try:
        def launcher_endpoint():  # the recorder, started first, connects to the launcher alone
            try:
                pid = next(p["pid"] for p in json.loads((out / "processes.json").read_text()) if p["role"] == "recorder")
                argv = open(f"/proc/{pid}/cmdline").read().split("\0")
            except (OSError, ValueError, StopIteration):
                return proc.poll() is not None and "ended"
            return argv[argv.index("--connect") + 1] if "--connect" in argv else None

        endpoint = wait_for(launcher_endpoint, 150, "the recorder's command line")
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        conf = zenoh_config(ROOT / "deploy" / "zenoh" / "peer.json5", "peer", [endpoint], [], ks, "2")
        conf.insert_json5("id", json.dumps(new_zid()))
        forger = zenoh.open(conf)
        seq = 0
        while proc.poll() is None:
            linked = linked or ids["launcher"] in {str(z) for z in forger.info.peers_zid()}
            seq += 1
            for n in (10**9, seq):
                forger.put(keys.clock_done(run_id, "2"), messages.encode(messages.Done("2", n, 1e9, 10**6, None, True)))
                forged += 1
            time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if forger is not None:
            forger.close()
        kill_run(proc, out)
    assert proc.returncode == 0, stderr[-2000:]
    assert linked and forged > 0, "the forger never linked to the launcher"
    summary = json.loads(stdout)
    assert summary["status"] == "ok" and summary["security"] == "mutual TLS + ACL", summary["reasons"]
    protocol = summary["lockstep"]["protocol"]
    assert protocol["dropped"] == {} and protocol["foreign"] == {}, protocol
    _scenario, ref = _assert_same_as_inproc(out, tmp_path)  # every position, bit for bit
    assert summary["final_error_m"] == ref.verdict.final_error_m  # the judge of the in-process run's own messages


def test_with_the_roles_ids_given_an_answer_from_another_session_is_dropped_even_before_the_roles_first():
    """The launcher of a secured run hands the coordinator the roles' ids: an answer from any
    other session is dropped and counted as foreign, even one that comes before the role's
    first answer (with no ids given it would be taken as the role's session)."""
    zids = {r: f"{r}-genuine" for r in roster.AGENTS}
    session = _Session()
    coordinator = Coordinator(session, RUN, _plan({}), zids=zids)
    coordinator._tick([], [])
    coordinator._on_done(_Sample("2", _done(1, 0.0, 1, sender="2"), FORGER))  # well formed, first, not agent 2's
    assert coordinator.dropped == {"2": 1} and len(session.ticks) == 1
    for r in roster.AGENTS:
        coordinator._on_done(_Sample(r, _done(1, 0.0, 1, sender=r), zids[r]))
    assert session.ticks[-1].seq == 2 and coordinator._error is None
    assert coordinator.protocol()["foreign"] == {"2": 1}
    for r in roster.AGENTS:  # and the ids given are the roles' from the start: the next tick too
        coordinator._on_done(_Sample(r, messages.encode(messages.Done(r, 2, 0.0, 1, 0.1, False)), zids[r]))
    assert session.ticks[-1].seq == 3 and session.ticks[-1].stamp == 0.1 and coordinator._error is None
    assert coordinator.dropped == {"2": 1}
