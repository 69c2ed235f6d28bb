"""The trace format: what TraceWriter writes, read back by the mcap package's own reader."""

import pytest
from mcap.reader import make_reader

from common import keys, messages
from common.io.trace import TraceError, TraceWriter, read_trace
from deploy.catalog import load


def _write(path, n=300, finish=True):
    w = TraceWriter(path, "t1", load("paper-field1"), time_scale=10.0, with_views=False)
    w.add_wire(keys.control("t1"), messages.encode(messages.Control("launcher", 1, 0.0, "start", 1000.0)), 1000.0)
    for k in range(n):
        st = messages.State("0", k, k, 0.1 * k, (float(k), 0.0), 1.0, None, 1000.0 + 0.01 * k)
        w.add_wire(keys.state("t1", 0), messages.encode(st), 1000.0 + 0.01 * k + 0.001)
        if k % 100 == 99:
            w.flush()
    w.add_wire(keys.state("t1", 1), b"\xc1 not msgpack", 1001.0)
    if finish:
        w.finish()
    else:
        w.file.flush()
    return w


def test_writer_output_reads_back_with_the_mcap_reader(tmp_path):
    path = tmp_path / "t.mcap"
    _write(path)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 302
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {messages.CONTROL: "jsonschema", messages.STATE: "jsonschema"}
        msgs = [(c.topic, m) for _s, c, m in reader.iter_messages(topics=[keys.state("t1", 0)])]
        assert len(msgs) == 300
        # log_time: receive time on the simulated timeline (x time_scale); publish_time: stamp
        assert msgs[5][1].publish_time == round(0.5e9) and msgs[5][1].log_time == round((0.05 + 0.001) * 10 * 1e9)
        assert msgs[5][1].sequence == 5
        assert {a.name for a in reader.iter_attachments()} == {"scenario.toml"}
    tr = read_trace(path)
    assert len(tr.states["0"]) == 300 and tr.invalid == 1 and tr.metadata["run_id"] == "t1"
    assert tr.metadata["time_scale"] == "10.0" and tr.metadata["seed"] == str(load("paper-field1").run.seed)
    assert len(tr.metadata["git_revision"]) in (40, len("unknown"))
    assert not tr.truncated


def test_a_torn_trace_is_read_up_to_its_last_complete_record(tmp_path):
    path = tmp_path / "torn.mcap"
    _write(path, finish=False)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.8)])
    tr = read_trace(path)
    assert tr.truncated and 0 < len(tr.states["0"]) < 300


def test_not_a_trace(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello, not mcap")
    with pytest.raises(TraceError, match="not a readable MCAP trace"):
        read_trace(path)


def test_a_trace_is_never_written_over(tmp_path):
    path = tmp_path / "t.mcap"
    _write(path, n=10)
    before = path.read_bytes()
    with pytest.raises(TraceError, match="never written over"):
        TraceWriter(path, "t2", load("paper-field1"), with_views=False)
    assert path.read_bytes() == before


def test_every_message_schema_has_its_json_schema_record():
    from common.io.trace import JSON_SCHEMAS

    assert set(messages.SCHEMAS) - {messages.FIELD_ERROR} <= set(JSON_SCHEMAS), \
        set(messages.SCHEMAS) - set(JSON_SCHEMAS)


def test_a_trace_says_who_sent_what_and_flags_a_foreign_sender(tmp_path):
    """Each raw channel keeps its publishing Zenoh session (``zenoh_source``); review maps the
    sessions to roles from the processes' own log lines and flags a topic another session used."""
    from common.io.review import review

    sc = load("paper-field1")
    w = TraceWriter(tmp_path / "t.mcap", "r1", sc, engine="zenoh", stamp_time=True)
    w.add(keys.log("r1", "1"), messages.encode(messages.Log("1", 1, 0.0, "INFO", "Zenoh session aa11")), None,
          source="aa11")
    w.add(keys.log("r1", "0"), messages.encode(messages.Log("0", 1, 0.0, "INFO", "Zenoh session bb22")), None,
          source="bb22")
    for step in range(3):
        for r, zid in (("0", "bb22"), ("1", "aa11")):
            w.add(keys.state("r1", r), messages.encode(messages.State(r, step + 1, step, 0.1 * step, (1.0, 0.0), 1.0,
                                                                      None, 0.0)), None, source=zid)
    w.add(keys.state("r1", "1"), messages.encode(messages.State("1", 9, 3, 0.3, (500.0, -500.0), 1.0, None, 0.0)),
          None, source="ff99")
    w.finish()
    tr = read_trace(tmp_path / "t.mcap")
    assert tr.sources[keys.state("r1", "1")] == {"aa11", "ff99"}
    r = review(tmp_path / "t.mcap")
    assert r["sources"]["by_topic"][keys.state("r1", "1")] == ["1", "ff99"]
    assert r["sources"]["foreign"] == {keys.state("r1", "1"): ["1", "ff99"]}
    assert "not their role's" in r["status"]
