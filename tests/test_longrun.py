"""A long run ends as honestly as a short one: the recorder's memory does not grow with the run,
its views built at the finish are those built as it goes, the launcher waits for a recorder
whose trace still grows, and a recorder killed while it finishes leaves a run that is not ``ok``;
the summary and the review read a trace holding a few bytes per message, not its messages, and
judge it as a reading of every decoded message would."""

import shutil
import time
import tracemalloc
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common import messages, roster, views
from common.io import trace as trace_package
from common.io.judge import judge, link_stats
from common.io.review import review
from common.io.trace import TraceWriter, read_trace
from common.io.trace import scan as scan_module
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
    # waited until the limit, not past it: by the wall clock (the waits asked for add up to less
    # when this thread is kept from the CPU between them, as beside other tests' SCHED_FIFO runs)
    assert 0.4 <= time.monotonic() - t0 < 1.0 and 0 < sum(rec.waits) <= 0.4 + 1e-9, rec.waits


# -- reading a long trace -----------------------------------------------------------------------


#: Theorem 1's bound as the writer caches it, so that no review computes it again.
_NO_BOUND = {"bound_m": None, "status": "not computed", "reason": "not needed here"}


def _trace_of(path, scenario, traffic):
    w = TraceWriter(path, "longrun", scenario, bound=_NO_BOUND, stamp_time=True, views_at_finish=True)
    for key, payload, t in traffic:
        w.add(key, payload, t)
    w.finish()
    return path


def _review_peak(path) -> int:
    """Python memory at the peak of ``review(path)`` beyond what was held before it (bytes)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        review(path)
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def test_review_holds_a_few_bytes_per_message_not_the_messages(tmp_path, monkeypatch):
    """The review's peak Python memory grows by well under the decoded messages' size per message
    of the run: measured between a trace of the run's first fifth and one of the whole run, so
    that what does not grow (imports, the ideal run, the bound) cancels out -- both compute the
    ideal run (no cache: one would be read, the other computed). A reader that holds each
    decoded state and receive row as Python objects needs over 1.5 kB a message."""
    from common.io.memo import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, "off")
    scenario, traffic = _run()
    cut = max(i for i, (_k, _p, t) in enumerate(traffic) if t <= DURATION_S / 5)
    short = _trace_of(tmp_path / "short.mcap", scenario, traffic[:cut])
    whole = _trace_of(tmp_path / "whole.mcap", scenario, traffic)
    review(short)  # every import and cache warmed
    per_message = (_review_peak(whole) - _review_peak(short)) / (len(traffic) - cut)
    assert 0 < per_message < 600, f"{per_message:.0f} B per message"


def test_the_reader_releases_the_file_behind_it(tmp_path, monkeypatch):
    """The mapped file's pages are given back as the scan passes them: the file's share of the
    reader's resident memory stays a window, not the file (Linux: ``RssFile``)."""
    status = Path("/proc/self/status")
    if not status.exists():
        pytest.skip("no /proc")

    def rss_file() -> int:
        return next(int(line.split()[1]) for line in status.read_text().splitlines() if line.startswith("RssFile"))

    scenario, traffic = _run()
    path = _trace_of(tmp_path / "trace.mcap", scenario, traffic)
    size_kb = path.stat().st_size / 1024
    window = 256 << 10
    monkeypatch.setattr(scan_module, "_RELEASE_BYTES", window, raising=False)
    read_trace(path)  # warmed: the libraries' pages are resident already
    seen = []
    cross_check = scan_module.Scan._cross_check

    def at_the_end(self):  # the file is still mapped here, every record read
        seen.append(rss_file())
        cross_check(self)

    monkeypatch.setattr(scan_module.Scan, "_cross_check", at_the_end)
    before = rss_file()
    read_trace(path)
    assert size_kb > 8 * window / 1024 and seen
    assert seen[0] - before < size_kb / 3, f"{seen[0] - before} kB of a {size_kb:.0f} kB file resident"


def _naive(path) -> dict:
    """Every decoded message of a trace as plain objects, by the mcap library's reader: states
    (the first for a step kept, completed by a later one that adds its gradient), step rows (the
    last for a step), received rows -- a reading that holds every message."""
    states, steps, received = {}, {}, {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding != "msgpack":
                continue
            try:
                m = messages.decode(message.data)
            except messages.MessageError:
                continue
            if isinstance(m, messages.State):
                held = states.setdefault(m.sender, {})
                old = held.get(m.step)
                if old is None or (old.gradient is None and m.gradient is not None
                                   and (old.position, old.measurement) == (m.position, m.measurement)):
                    held[m.step] = m
            elif isinstance(m, messages.Report):
                received.setdefault(m.sender, []).extend(m.received)
                for row in m.steps:
                    steps.setdefault(m.sender, {})[row.step] = row
    return {"states": states, "steps": steps, "received": received}


def _naive_links(got: dict) -> dict:
    """The per-link table computed message by message from :func:`_naive`'s objects (no scenario)."""
    by_link: dict = {}
    for receiver, rows in got["received"].items():
        for row in rows:
            if row.sender in roster.LINK_ENDS and row.sender != receiver:
                by_link.setdefault((row.sender, receiver), []).append(row)
    field_got = {s: {r.seq for r in rows} for (s, r_), rows in by_link.items() if r_ == roster.FIELD}
    published = {r: {k for k, row in s.items() if row.published} for r, s in got["steps"].items()}
    queries = {r: max(row.queries for row in s.values()) for r, s in got["steps"].items()}
    last = {r: max(s) for r, s in got["steps"].items()}
    links = {}
    for sender, receiver in sorted(by_link):
        first: dict = {}
        for row in by_link[(sender, receiver)]:
            first.setdefault(row.seq, row.recv_s - row.sent_s)
        if roster.FIELD in (sender, receiver):
            known = queries.get(sender, 0) if receiver == roster.FIELD else len(field_got.get(receiver, ()))
            top = max(max(first), known)
            expected, lost = top, top - sum(1 for s in first if 1 <= s <= top)
        else:
            sent = published.get(sender) or set(got["states"].get(sender, {}))
            want = {k for k in sent if k <= last.get(receiver, max(sent)) - 1} | set(first)
            expected, lost = len(want), len(want - set(first))
        d = np.array(list(first.values()))
        links[f"{sender}->{receiver}"] = {
            "expected": expected, "delivered": len(first), "lost": lost,
            "duplicates": len(by_link[(sender, receiver)]) - len(first),
            "delay_p50_s": float(np.percentile(d, 50)), "delay_p99_s": float(np.percentile(d, 99)),
            "delay_max_s": float(d.max())}
    return links


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    """A run whose links delay, jitter, lose and duplicate (those to and from the field service lose
    and duplicate), with a second copy of some states
    (the same, and one differing) in its trace: the reader's every rule at work."""
    from agents.inproc import run_inproc

    scenario = with_overrides(load("paper-field1"), {
        "run.duration": 60.0,
        "faults.links": [{"from": a, "to": b, "delay": 0.2, "jitter": 0.1, "loss": 0.2, "duplicate": 0.1}
                         for a in roster.AGENTS for b in roster.AGENTS if a != b]
        + [{"from": a, "to": b, "loss": 0.05, "duplicate": 0.1}  # a field reply later than its step fails it
           for a, b in [(r, roster.FIELD) for r in roster.AGENTS] + [(roster.FIELD, r) for r in roster.AGENTS]]})
    traffic = []
    run_inproc(scenario, "longrun", tap=lambda key, payload, t: traffic.append((key, payload, t)))
    states = [(k, p, t) for k, p, t in traffic if k.endswith("/state")]
    again = [(k, p, t + 1.0) for k, p, t in states[100:130]]  # the same states twice
    other = messages.decode(states[200][1])
    differs = messages.encode(messages.State(other.sender, other.seq, other.step, other.stamp,
                                             (other.position[0] + 1.0, other.position[1]), other.measurement))
    path = tmp_path_factory.mktemp("faulty") / "faulty.mcap"
    _trace_of(path, scenario, traffic + again + [(states[200][0], differs, 61.0)])
    return scenario, path, other.sender


def test_the_columns_hold_what_the_messages_said(faulty):
    _scenario, path, conflicting = faulty
    tr, got = read_trace(path), _naive(path)
    for what in ("states", "steps"):
        assert set(getattr(tr, what)) == set(got[what]), what
        for sender, held in got[what].items():
            assert dict(getattr(tr, what)[sender].items()) == held, (what, sender)
    assert ({r: list(rows) for r, rows in tr.received.items() if len(rows)}
            == {r: rows for r, rows in got["received"].items() if rows})
    assert dict(tr.conflicts) == {conflicting: 1}


def test_the_link_table_is_the_one_counted_message_by_message(faulty):
    scenario, path, _conflicting = faulty
    tr = read_trace(path)
    links, delays = link_stats(tr)
    expected = _naive_links(_naive(path))
    assert links == expected
    assert any(v["duplicates"] for v in links.values()) and any(v["lost"] for v in links.values())
    assert any(v["delay_p99_s"] > 0 for v in links.values())
    assert all(d.dtype == np.float64 and d.size == links[k]["delivered"] for k, d in delays.items())
    # the judge, on a file and on the in-process record of the same messages, says the same
    record = trace_package.Collector("inproc")
    with open(path, "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack":
                record.add(channel.topic, message.data, message.log_time / 1e9)
    assert judge(record.contents, scenario, ideal=False).links == judge(tr, scenario, ideal=False).links
