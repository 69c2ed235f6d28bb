"""The end of a run stopped by a signal, on real Zenoh sessions over loopback: when the recorder
may end its trace (``deploy.nodes.recorder.RunEnd`` with a :class:`~common.io.proc.TokenWatcher`),
and how long a process still waits for the recorder's word on its final diag
(:class:`~common.io.proc.RecorderWatch`).

A process that sent its final diag and closed just before the recorder's signal is seen gone,
while its diag can still be on its way to the recorder's inbox: the tokens and the messages come
through different subscribers' callbacks. And a process that closes its session right after its
last puts can lose them: so it waits a moment for the word, signal or not."""

import logging
import threading
import time

import pytest

from common import keys, messages, roster
from common.io.proc import SIGNALLED_WAIT_S, RecorderWatch, TokenWatcher
from common.scenario import load_scenario
from deploy.nodes.recorder import SIGNAL_GRACE_S, RunEnd
from tests.conftest import SCENARIOS
from tests.zenoh_util import loopback_pair, wait_for

RUN = "r1"


@pytest.fixture
def sessions():
    a, b = loopback_pair()
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _diag(role: str) -> bytes:
    return messages.encode(messages.Diag(role, 1, 0.0, {"status": "interrupted"}))


def test_a_process_gone_just_before_the_signal_owes_its_final_diag(sessions):
    recorder, other = sessions
    watcher = TokenWatcher(recorder, keys.all_alive(RUN))
    tokens = {r: other.liveliness().declare_token(keys.alive(RUN, r)) for r in roster.AGENTS}
    try:
        wait_for(lambda: watcher.present() == set(roster.AGENTS), 10, "the three tokens")
        tokens.pop("2").undeclare()  # agent 2 sent its diag and closed ...
        wait_for(lambda: "2" not in watcher.present(), 10, "agent 2's token to go")
        assert "2" in watcher.present(SIGNAL_GRACE_S) and "2" not in watcher.present()
        end = RunEnd(load_scenario(SCENARIOS / "paper-field1.toml"), RUN, recorder, {}, logging.getLogger("t"),
                     present=watcher.present)
        signalled = time.monotonic()  # ... and the signal comes before the diag is in the inbox
        for r in ("0", "1"):
            end.took(keys.diag(RUN, r), _diag(r))
        end.took(keys.diag(RUN, roster.FIELD), _diag(roster.FIELD))
        end.took(keys.diag(RUN, roster.LAUNCHER), _diag(roster.LAUNCHER))
        assert not end.over_on_signal(signalled, lambda: True)  # agent 2's diag is owed
        end.took(keys.diag(RUN, "2"), _diag("2"))
        assert end.over_on_signal(signalled, lambda: True)
    finally:
        for t in tokens.values():
            t.undeclare()
        watcher.close()


def test_a_process_long_gone_owes_nothing_and_a_missing_diag_is_given_up_after_the_grace(sessions, caplog):
    recorder, other = sessions
    watcher = TokenWatcher(recorder, keys.all_alive(RUN))
    token = other.liveliness().declare_token(keys.alive(RUN, "1"))
    try:
        wait_for(lambda: watcher.present() == {"1"}, 10, "agent 1's token")
        scenario = load_scenario(SCENARIOS / "paper-field1.toml")
        end = RunEnd(scenario, RUN, recorder, {}, logging.getLogger("t"), present=watcher.present)
        # agent 1 there at the signal, its diag never comes: owed for the grace, then named
        assert not end.over_on_signal(time.monotonic(), lambda: True)
        with caplog.at_level(logging.WARNING):
            assert end.over_on_signal(time.monotonic() - SIGNAL_GRACE_S - 0.1, lambda: True)
        assert "agent 1" in caplog.text
        # a process whose token went longer than the grace before the signal owes nothing
        long_gone = RunEnd(scenario, RUN, recorder, {}, logging.getLogger("t"), present=lambda left_within=0.0: set())
        assert long_gone.over_on_signal(time.monotonic(), lambda: True)
    finally:
        token.undeclare()
        watcher.close()


def test_a_signalled_process_still_waits_a_moment_for_the_recorders_word(sessions):
    recorder, agent = sessions
    alive = recorder.liveliness().declare_token(keys.alive(RUN, roster.RECORDER))
    said = []
    try:
        # as in a run, whose processes link to the recorder before they start: the watch's own
        # question is answered from the agent session's table, where a token declared a moment
        # ago may not be yet (docs/testing.md, *Failures seen*)
        wait_for(lambda: any(r.ok is not None for r in agent.liveliness().get(keys.alive(RUN, roster.RECORDER))),
                 10, "the recorder's token at the agent")
        stop = threading.Event()
        stop.set()  # the signal came before the final diag went out
        watch = RecorderWatch(agent, RUN, "1")
        word = threading.Timer(0.2, lambda: said.append(recorder.liveliness().declare_token(keys.recorded(RUN, "1"))))
        word.start()
        assert watch.wait(10.0, stop) == "recorded"  # the recorder took the diag 0.2 s later
        word.join()
        # no word at all: the process gives up SIGNALLED_WAIT_S after it saw the signal
        watch = RecorderWatch(agent, RUN, "2")
        t0 = time.monotonic()
        assert watch.wait(10.0, stop) == "stopped"
        assert SIGNALLED_WAIT_S <= time.monotonic() - t0 < SIGNALLED_WAIT_S + 5.0
    finally:
        for token in (*said, alive):
            token.undeclare()


def test_the_first_agent_state_is_flushed_at_once_and_a_backlog_is_taken_in_batches(monkeypatch):
    """``record``: a chunk ends as soon as the first agent state is in, not a flush period later;
    later messages wait for the period; a backlog is taken at most TAKE_AT_MOST at a time, the
    run's end asked between batches."""
    import collections
    import queue

    from deploy.nodes import recorder

    monkeypatch.setattr(recorder, "FLUSH_EVERY_S", 3600.0)
    monkeypatch.setattr(recorder, "TAKE_AT_MOST", 5)
    inbox = queue.SimpleQueue()
    log_key, state_key = keys.log(RUN, roster.LAUNCHER), keys.state(RUN, "1")
    events = []

    class Writer:
        stopped = False

        def flush(self):
            events.append(("flush", dict(end.taken)))

    class End:
        run_id = RUN

        def __init__(self):
            self.taken = collections.Counter()

        def took(self, key, _payload):
            self.taken[key] += 1

        def over(self, _stopped, drained):
            events.append(("asked", sum(self.taken.values())))
            return drained() and self.taken[state_key] == 12

    end = End()
    for key in [log_key, log_key, state_key] + [state_key] * 11:
        inbox.put((key, b"", None, None))
    t0 = time.monotonic()
    recorder.record(inbox, lambda *_: None, Writer(), end, threading.Event())
    assert time.monotonic() - t0 < 5
    flushes = [taken for what, taken in events if what == "flush"]
    assert flushes == [{log_key: 2, state_key: 3}], events  # after the first batch, which held a state
    asked = [n for what, n in events if what == "asked"]
    assert asked[:3] == [5, 10, 14], asked
