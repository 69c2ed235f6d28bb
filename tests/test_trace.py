"""The trace format: what TraceWriter writes, read back by the mcap package's own reader."""

import struct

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


def _sent_by(path, sessions):
    """A trace of states and logs from ``sessions`` (zid -> the roles whose keys it puts on), with
    no "Zenoh session" log line: the ACL, not a log line, says whose a session is."""
    w = TraceWriter(path, "r1", load("paper-field1"), engine="zenoh", stamp_time=True)
    for zid, roles in sessions.items():
        for r in roles:
            w.add(keys.log("r1", r), messages.encode(messages.Log(r, 1, 0.0, "INFO", "hello")), None, source=zid)
            for step in range(3):
                w.add(keys.state("r1", r), messages.encode(messages.State(r, step + 1, step, 0.1 * step, (1.0, 0.0),
                                                                          1.0, None, 0.0)), None, source=zid)
    w.finish()
    return path


def test_a_trace_says_who_sent_what_and_flags_a_second_session_for_a_role(tmp_path):
    """Each raw channel keeps its publishing Zenoh session (``zenoh_source``); only a role's
    authenticated session may publish on its keys, so review names the sessions by the keys they
    used, and flags a role that two sessions spoke for and a session that spoke for two roles."""
    from common.io.review import review

    path = _sent_by(tmp_path / "t.mcap", {"aa11": ["1"], "bb22": ["0"]})
    assert read_trace(path).sources[keys.state("r1", "1")] == {"aa11"}
    r = review(path)
    assert r["sources"]["sessions"] == {"0": ["bb22"], "1": ["aa11"]}
    assert r["sources"]["by_topic"][keys.state("r1", "1")] == ["1"]  # named with no log line
    assert r["sources"]["foreign"] == {} and r["sources"]["shared"] == {}
    assert not any("Zenoh session" in why for why in r["reasons"]), r["reasons"]

    # a second session on agent 1's key (an insider with agent 1's credentials): both named, degraded
    w = TraceWriter(tmp_path / "second.mcap", "r1", load("paper-field1"), engine="zenoh", stamp_time=True)
    for step in range(3):
        for role, zid in (("0", "bb22"), ("1", "aa11")):
            w.add(keys.state("r1", role), messages.encode(messages.State(role, step + 1, step, 0.1 * step, (1.0, 0.0), 1.0,
                                                                       None, 0.0)), None, source=zid)
    w.add(keys.state("r1", "1"), messages.encode(messages.State("1", 9, 3, 0.3, (500.0, -500.0), 1.0, None, 0.0)),
          None, source="ff99")
    w.add(keys.log("r1", "1"), messages.encode(messages.Log("1", 1, 0.0, "INFO", "Zenoh session ff99")), None,
          source="ff99")  # a line anyone with the key can write: it changes nothing
    w.finish()
    assert read_trace(tmp_path / "second.mcap").sources[keys.state("r1", "1")] == {"aa11", "ff99"}
    r = review(tmp_path / "second.mcap")
    assert r["sources"]["sessions"]["1"] == ["aa11", "ff99"]
    assert r["sources"]["by_topic"][keys.state("r1", "1")] == ["1 (aa11)", "1 (ff99)"]
    assert set(r["sources"]["foreign"]) == {keys.state("r1", "1"), keys.log("r1", "1")}
    assert keys.state("r1", "0") not in r["sources"]["foreign"]
    assert r["status"] != "ok" and "2 Zenoh sessions published on agent 1's keys" in r["reason"], r["reason"]

    # one session on two roles' keys: degraded, both roles named
    r = review(_sent_by(tmp_path / "shared.mcap", {"aa11": ["1", "2"], "bb22": ["0"]}))
    assert r["sources"]["shared"] == {"aa11": ["1", "2"]}
    assert r["sources"]["by_topic"][keys.state("r1", "2")] == ["1+2 (aa11)"]
    assert "one Zenoh session published on the keys of 2 roles: agent 1, agent 2" in r["reason"], r["reason"]


# -- integrity: every check the format allows, and what is said when one fails --------------------


def _chunks(path):
    """``[(offset, start_ns, end_ns, topics)]`` of a finished trace's chunks, from the mcap package's
    own reading of its summary (independent of triseek's reader)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    return [(ci.chunk_start_offset, ci.message_start_time, ci.message_end_time,
             {summary.channels[c].topic for c in ci.message_index_offsets}) for ci in summary.chunk_indexes]


def test_metadata_is_sealed_and_the_data_section_has_its_crc(tmp_path):
    import json
    import zlib

    from mcap.stream_reader import StreamReader

    path = tmp_path / "t.mcap"
    _write(path)
    with path.open("rb") as f:
        metas = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    for name, values in metas.items():  # docs/traces.md's rule, computed here
        body = json.dumps([name, sorted((k, v) for k, v in values.items() if k != "checksum")],
                          ensure_ascii=False, separators=(",", ":"))
        assert values["checksum"] == f"crc32:{zlib.crc32(body.encode()):08x}", name
    with path.open("rb") as f:  # the mcap package checks the chunks' and the data section's CRCs
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 0
    assert read_trace(path).integrity.as_dict()["status"] == "intact"


def test_a_bad_chunk_is_named_with_its_channels_and_times_and_not_read(tmp_path):
    path = tmp_path / "t.mcap"
    _write(path)
    good = read_trace(path)
    data = bytearray(path.read_bytes())
    offset, start, end, topics = _chunks(path)[1]
    data[offset + 200] ^= 0x04  # one bit, in the middle of the chunk's records
    path.write_bytes(bytes(data))
    tr = read_trace(path)
    integ = tr.integrity
    assert integ.status == "damaged" and not integ.complete and not tr.truncated
    [bad] = integ.bad_chunks
    assert (bad.offset, bad.start_ns, bad.end_ns, set(bad.channels)) == (offset, start, end, topics)
    assert bad.reason == "CRC mismatch" and bad.messages == 100
    assert len(tr.states["0"]) == len(good.states["0"]) - 100  # what is intact, nothing from the bad chunk
    assert all(good.states["0"][k] == s for k, s in tr.states["0"].items())
    assert "1 bad chunk covering" in integ.headline() and "what is intact only" in integ.headline()


def test_damage_outside_the_data_is_read_around_and_the_data_still_complete(tmp_path):
    path = tmp_path / "t.mcap"
    _write(path)
    good = read_trace(path)
    data = path.read_bytes()
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]  # the footer's first field
    cases = {"summary": data[:summary_start + 40] + bytes([data[summary_start + 40] ^ 1]) + data[summary_start + 41:],
             "appended": data + b"\x00" * 50, "cut after the data": data[:summary_start]}
    for name, content in cases.items():
        path.write_bytes(content)
        tr = read_trace(path)
        assert tr.integrity.complete and tr.states == good.states and tr.counts == good.counts, name
        assert tr.integrity.status == ("truncated" if name.startswith("cut") else "damaged"), name
        assert not tr.truncated, name  # no data is missing


def test_an_older_triseeks_trace_says_what_it_could_not_check(tmp_path):
    from mcap.writer import Writer

    new = tmp_path / "new.mcap"
    _write(new, n=20)
    old = tmp_path / "old.mcap"  # as triseek wrote before its metadata had checksums
    with new.open("rb") as f, old.open("wb") as g:
        reader, w = make_reader(f), Writer(g)
        w.start(library="triseek 0.0 (older)")
        for m in reader.iter_metadata():
            w.add_metadata(m.name, {k: v for k, v in m.metadata.items() if k != "checksum"})
        ids = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data) if schema else 0
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)
            w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    tr = read_trace(old)
    assert tr.integrity.status == "intact" and tr.integrity.complete
    assert any("no checksum" in u for u in tr.integrity.unverified) and any("no CRC" in u for u in tr.integrity.unverified)
    assert tr.states == read_trace(new).states


def test_recover_keeps_its_input_and_never_launders_damage(tmp_path):
    from common.io.trace import recover

    path = tmp_path / "t.mcap"
    _write(path)
    data = bytearray(path.read_bytes())
    offset = _chunks(path)[2][0]
    data[offset + 100] ^= 0x80
    path.write_bytes(bytes(data))
    with pytest.raises(TraceError, match="in place would drop"):
        recover(path, in_place=True)
    assert path.read_bytes() == bytes(data)
    counts = recover(path)
    assert counts["dropped_chunks"] == 1 and counts["input_status"] == "damaged"
    fixed = read_trace(tmp_path / "t.recovered.mcap")
    assert fixed.integrity.status == "damaged" and not fixed.integrity.complete  # still says what is missing
    assert fixed.recovered["from"] == str(path) and fixed.states == read_trace(path).states
    with pytest.raises(TraceError, match="already there"):  # never over a file
        recover(path)
    with pytest.raises(TraceError, match="that is the input"):
        recover(path, out_path=path)
    assert path.read_bytes() == bytes(data)


def test_a_trace_whose_first_metadata_record_is_damaged_is_still_ours_to_read_and_recover(tmp_path):
    from common.io.trace import recover

    path = tmp_path / "t.mcap"
    _write(path)
    data = bytearray(path.read_bytes())
    at = data.index(b"paper-field1")  # inside the scenario the 'triseek' record holds
    data[at] ^= 0x20
    path.write_bytes(bytes(data))
    tr = read_trace(path)  # the scenario from the attachment, the record's other values not used
    assert tr.integrity.status == "damaged" and not tr.integrity.complete and "run_id" not in tr.metadata
    assert any("fails its checksum" in p for p in tr.integrity.problems) and len(tr.states["0"]) == 300
    recover(path)
    assert not read_trace(tmp_path / "t.recovered.mcap").integrity.complete
