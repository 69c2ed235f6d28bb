"""A long run ends as honestly as a short one: the recorder's memory does not grow with the run,
its views built at the finish are those built as it goes, the launcher waits for a recorder
whose trace still grows, and a recorder killed while it finishes leaves a run that is not ``ok``."""

import shutil
import time
import tracemalloc
from functools import cache

import pytest
from mcap.reader import make_reader

from common import roster, views
from common.io.judge import judge
from common.io.trace import TraceWriter, read_trace
from common.io.trace.writer import VIEW_BATCH
from common.scenario import with_overrides
from deploy.catalog import load
from deploy.run.launcher import wait_finishing

DURATION_S = 200.0


@cache
def _run():
    """paper-field1 for :data:`DURATION_S` in the in-process world: the scenario and every
    message as the recorder would receive it, ``(key, payload, t)``."""
    from agents.inproc import run_inproc

    scenario = with_overrides(load("paper-field1"), {"run.duration": DURATION_S})
    traffic = []
    run_inproc(scenario, "longrun", tap=lambda key, payload, t: traffic.append((key, payload, t)))
    return scenario, traffic


def _recorder_writer(path, scenario, views_at_finish=True):
    return TraceWriter(path, "longrun", scenario, bound={}, stamp_time=True, views_at_finish=views_at_finish)


def test_the_recorders_writer_holds_nothing_per_message(tmp_path):
    """Python memory held by the recorder's writer between the first fifth of a run and its end,
    per message taken: only the MCAP chunk index grows (one entry per 256 KiB chunk), a small
    fraction of a message; holding each message until the finish costs more than its payload."""
    scenario, traffic = _run()
    w = _recorder_writer(tmp_path / "trace.mcap", scenario)
    first = len(traffic) // 5
    tracemalloc.start()
    try:
        for key, payload, t in traffic[:first]:
            w.add(key, payload, t)
        w.flush()  # the open chunk's buffer out of the count
        held_early = tracemalloc.get_traced_memory()[0]
        for key, payload, t in traffic[first:]:
            w.add(key, payload, t)
        w.flush()
        held_late = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    mean_payload = sum(len(p) for _k, p, _t in traffic) / len(traffic)
    per_message = (held_late - held_early) / (len(traffic) - first)
    assert per_message < 0.05 * mean_payload, (per_message, mean_payload)
    w.finish()
    assert w.views_owed == w.written - w.invalid == len(traffic) and w.view_messages > w.views_owed
    # the views' own state is bounded by construction, whatever the run's length
    assert len(w.views.positions) <= views.STALE_STEPS + 1
    assert len(w.views.leader_at) <= 4 * views.STALE_STEPS + 1001
    assert all(len(t) <= views.TRAIL_S / views.TRAIL_POINT_S for t in w.views.trails.values())


def _view_messages(path) -> dict:
    with open(path, "rb") as f:
        out: dict = {}
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                out.setdefault(channel.topic, []).append((message.log_time, message.data))
    return out


def test_views_built_at_the_finish_are_those_built_as_the_run_goes(tmp_path):
    scenario, traffic = _run()
    for name, later in (("later.mcap", True), ("inline.mcap", False)):
        w = _recorder_writer(tmp_path / name, scenario, views_at_finish=later)
        for key, payload, t in traffic:
            w.add(key, payload, t)
        w.finish()
    later, inline = _view_messages(tmp_path / "later.mcap"), _view_messages(tmp_path / "inline.mcap")
    assert set(later) >= {views.TF, views.SCENE, views.TRAILS, views.plot_topic(roster.LEADER)}
    assert later == inline


def test_a_recorder_killed_while_it_builds_the_views_leaves_a_failed_run(tmp_path):
    """The file as it is on disk in the middle of the finish (raw channels whole, part of the
    views, no summary): what a SIGKILL then leaves. Judged ``failed``, never ``ok``."""
    scenario, traffic = _run()
    assert len(traffic) > VIEW_BATCH  # the finish has a middle
    trace, cut = tmp_path / "trace.mcap", tmp_path / "killed.mcap"
    w = _recorder_writer(trace, scenario)
    for key, payload, t in traffic:
        w.add(key, payload, t)
    seen = []

    def progress(done, total):
        seen.append((done, total))
        if len(seen) == 1:
            shutil.copyfile(trace, cut)

    w.finish(progress=progress)
    assert seen[0][0] == VIEW_BATCH and seen[-1][0] == seen[-1][1] == w.views_owed
    killed = judge(read_trace(cut), scenario)
    assert killed.status == "failed" and any("truncated" in r for r in killed.reasons), killed.reasons
    assert not read_trace(trace).truncated


class _Recorder:
    """The supervisor's ``wait_finished`` for a recorder that writes to its trace during each of
    its first ``grows`` waits and then either exits or goes on without writing."""

    def __init__(self, trace, grows: int, exits: bool, sleep: bool = False):
        self.trace, self.grows, self.exits, self.sleep = trace, grows, exits, sleep
        self.waits: list[float] = []
        trace.write_bytes(b"x")

    def wait_finished(self, roles, timeout, done=frozenset()):
        assert roles == {roster.FIELD, roster.RECORDER} and set(roster.AGENTS) <= done
        self.waits.append(timeout)
        if self.sleep:
            time.sleep(timeout)
        if self.grows is None or self.grows > 0:
            if self.grows is not None:
                self.grows -= 1
            with self.trace.open("ab") as f:
                f.write(b"chunk")
            return {roster.RECORDER}
        return set() if self.exits else {roster.RECORDER}


@pytest.mark.parametrize("grows, exits, behind, waits", [
    (5, True, set(), 6),                 # busy past the first wait: waited for until it ends
    (2, False, {roster.RECORDER}, 3),    # stopped making progress: one wait without growth, then SIGTERM
    (0, True, set(), 1),                 # done in the first wait
])
def test_the_launcher_waits_for_a_recorder_while_its_trace_grows(tmp_path, grows, exits, behind, waits):
    rec = _Recorder(tmp_path / "trace.mcap", grows, exits)
    assert wait_finishing(rec, rec.trace, first_s=20.0, stall_s=10.0, limit_s=900.0) == behind
    assert rec.waits == [20.0] + [10.0] * (waits - 1)


def test_the_launchers_wait_for_a_progressing_recorder_is_bounded(tmp_path):
    rec = _Recorder(tmp_path / "trace.mcap", None, False, sleep=True)
    t0 = time.monotonic()
    assert wait_finishing(rec, rec.trace, first_s=0.1, stall_s=0.05, limit_s=0.4) == {roster.RECORDER}
    assert time.monotonic() - t0 < 1.0 and sum(rec.waits) == pytest.approx(0.4, abs=0.06)
