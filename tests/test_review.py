"""Traces of in-process runs: Foxglove views against Foxglove's schemas, `triseek review`'s numbers
against the run itself and against the mcap package's own reader, torn traces and recovery."""

import json
import subprocess
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from agents.inproc import run_inproc
from common import views
from common.io.review import review
from common.theory import bound_of
from common.scenario import with_overrides
from common.io.trace import TraceError, read_trace, recover
from deploy.catalog import load
from tests.conftest import ROOT, TRISEEK, triseek_main

@pytest.fixture(scope="module")
def short():
    return with_overrides(load("paper-field1"), {"run.duration": 40.0})


@pytest.fixture(scope="module")
def bound(short):
    return bound_of(short)


@pytest.fixture(scope="module")
def traced(tmp_path_factory, short, bound):
    path = tmp_path_factory.mktemp("trace") / "run.mcap"
    run = run_inproc(short, "t1", trace=path, bound=bound)
    return run, path


def _messages(path):
    with path.open("rb") as f:
        yield from make_reader(f).iter_messages(log_time_order=False)


def test_every_view_message_validates_against_foxglove_schemas(traced):
    _run, path = traced
    validators, seen = {}, {}
    for schema, channel, msg in _messages(path):
        if channel.message_encoding != "json":
            continue
        if schema.name not in validators:
            if schema.name.startswith("foxglove."):  # the schema record is Foxglove's published one
                assert json.loads(schema.data) == json.loads(views.schema_bytes(schema.name))
            validators[schema.name] = jsonschema.Draft202012Validator(json.loads(schema.data))
        validators[schema.name].validate(json.loads(msg.data))
        seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert {"/triseek/scene", "/triseek/trails", "/triseek/fixtures", "/tf", "/triseek/field",
            "/triseek/agent/0/plot", "/triseek/agent/1/plot", "/triseek/agent/2/plot"} <= set(seen)
    assert seen["/tf"] == 401 and seen["/triseek/agent/1/plot"] == 401  # one per step
    assert set(validators) >= {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Grid", views.AGENT_PLOT}


def test_a_view_that_breaks_the_schema_is_caught():
    # the check above can fail: a SceneUpdate entity without its required primitives lists
    schema = json.loads(views.schema_bytes("foxglove.SceneUpdate"))
    bad = {"deletions": [], "entities": [{"id": "x", "frame_id": "world"}]}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_log_views_validate(short, tmp_path):
    from common import messages
    from common.io.trace import TraceWriter

    w = TraceWriter(tmp_path / "log.mcap", "t", short, engine="inproc")
    w.add("triseek/t/log/0", messages.encode(messages.Log("0", 1, 0.0, "WARNING", "late step 4")), 0.4)
    w.finish()
    logs = [(s, m) for s, c, m in _messages(tmp_path / "log.mcap") if c.topic == views.LOG]
    assert len(logs) == 1
    schema, msg = logs[0]
    body = json.loads(msg.data)
    jsonschema.validate(body, json.loads(schema.data))
    assert body["level"] == 3 and body["name"] == "0" and body["message"] == "late step 4"


def test_plot_values_are_the_agents_own(traced, short):
    run, path = traced
    leader = run.positions[:, 0]
    plots = [json.loads(m.data) for _s, c, m in _messages(path) if c.topic == views.plot_topic("0")]
    by_step = {p["step"]: p for p in plots}
    k = 200
    p = by_step[k]
    assert p["distance_to_source_m"] == pytest.approx(np.linalg.norm(leader[k] - short.source), rel=1e-12)
    true_g = short.field.gradient(leader[k])
    assert p["true_gradient"]["x"] == pytest.approx(true_g[0], rel=1e-12)
    assert p["estimate_error"] > 0 and p["data_age_s"] == 0.0  # no faults: the data of the same step


def test_review_matches_the_run_and_an_independent_decoding(traced, short):
    run, path = traced
    res = review(path)
    # channel counts from the mcap reader itself
    counts = {}
    for _s, channel, _m in _messages(path):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert res["channels"] == counts
    # the leader's last state, decoded with msgpack directly
    last = max((msgpack.unpackb(m.data) for _s, c, m in _messages(path) if c.topic == "triseek/t1/agent/0/state"),
               key=lambda d: d["step"])
    assert res["final_error_m"] == pytest.approx(np.linalg.norm(np.array(last["position"]) - short.source), abs=1e-12)
    assert res["final_error_m"] == pytest.approx(run.final_error_m, abs=1e-12)
    assert res["duration_s"] == pytest.approx(40.0)
    assert res["ideal_final_error_m"] > 0 and res["max_deviation_from_ideal_m"] < 0.05  # Euler vs exact
    assert res["bound_m"] is None and "G_H" in res["bound_reason"]  # field 1: infeasible (see README)
    for link, st in res["links"].items():  # no faults: everything arrives at once
        assert st["lost"] == 0 and st["duplicates"] == 0 and st["delay_max_s"] == 0.0, link
        assert st["delivered"] == 401, link
    assert len(res["links"]) == 12  # 6 agent links, 3 queries, 3 replies
    assert res["status"] == "ok" and res["truncated"] is False


def test_review_cli_json_keys_and_plots(traced, tmp_path, capsys):
    _run, path = traced
    code, stdout, stderr = triseek_main(capsys, "review", str(path), "--json", "--plots", str(tmp_path / "plots"))
    assert code == 0, stderr
    res = json.loads(stdout)
    assert {"channels", "duration_s", "final_error_m", "ideal_final_error_m", "max_deviation_from_ideal_m",
            "time_to_within_s", "bound_m", "links"} <= set(res)
    assert set(res["links"]["1->0"]) >= {"delivered", "lost", "delay_p50_s", "delay_p99_s", "delay_max_s"}
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == ["error.png", "gradient_error.png", "link_delays.png", "trajectories.png"]
    assert all((tmp_path / "plots" / p).stat().st_size > 10_000 for p in pngs)


def test_torn_trace_reads_and_recovers(traced, tmp_path):
    _run, path = traced
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.6)])  # no summary, no footer, a chunk cut in half
    tr = read_trace(torn)
    assert tr.truncated and tr.metadata["run_id"] == "t1" and 0 < len(tr.states["0"]) < 401
    counts = recover(torn, tmp_path / "fixed.mcap", compress=True)
    with (tmp_path / "fixed.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # indexed: a summary section with statistics
        assert summary.statistics.message_count == counts["messages"] == sum(tr.counts.values())
        assert {a.name for a in reader.iter_attachments()} == {"scenario.toml"}
    fixed = read_trace(tmp_path / "fixed.mcap")
    assert not fixed.truncated and len(fixed.states["0"]) == len(tr.states["0"])


def test_bad_traces_exit_2_with_a_message(tmp_path, traced, capsys):
    _run, good = traced

    def _cli(*args):
        code, out, err = triseek_main(capsys, *args)
        return subprocess.CompletedProcess(args, code, out, err)

    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    out = _cli("review", str(not_mcap))
    assert out.returncode == 2 and "not a readable MCAP trace" in out.stderr

    def mcap(name, fmt, with_message):
        path = tmp_path / name
        with path.open("wb") as f:
            w = Writer(f)
            w.start()
            w.add_metadata("triseek", {"format": fmt})
            if with_message:
                w.add_message(w.register_channel("triseek/x/agent/0/state", "msgpack", 0), 0, b"\x80", 0)
            w.finish()
        return path

    out = _cli("review", str(mcap("empty.mcap", "triseek.trace/1", False)))
    assert out.returncode == 2 and "empty trace" in out.stderr
    other = mcap("other.mcap", "triseek.trace/0", True)
    out = _cli("review", str(other))
    assert out.returncode == 2 and "triseek.trace/0" in out.stderr

    out = _cli("review", str(tmp_path / "missing.mcap"))
    assert out.returncode == 2 and "no such file" in out.stderr
    out = _cli("trace", "recover", str(not_mcap))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr
    # another tool's valid MCAP is neither rewritten nor copied (it once was, in place)
    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="another tool")
        w.add_message(w.register_channel("/chatter", "cdr", 0), 0, b"\x00\x01", 0)
        w.finish()
    before = foreign.read_bytes()
    out = _cli("trace", "recover", str(foreign))
    assert out.returncode == 2 and "not a triseek trace" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert foreign.read_bytes() == before and not (tmp_path / "foreign.recovered.mcap").exists()
    assert _cli("review", str(good), "--json").returncode == 0


def test_from_trace_reads_the_stored_scenario(traced, tmp_path):
    from deploy.cli.run import _scenario_from_trace

    _run, path = traced
    sc = _scenario_from_trace(str(path))
    assert sc.run.duration == 40.0 and np.array_equal(sc.initial, load("paper-field1").initial)
    with pytest.raises(TraceError):
        bad = tmp_path / "x.mcap"
        bad.write_bytes(b"junk")
        _scenario_from_trace(str(bad))


def test_layout_shows_topics_the_trace_has(traced):
    _run, path = traced
    layout = json.loads((ROOT / "deploy" / "foxglove" / "triseek-layout.json").read_text())
    topics = set(read_trace(path).counts)
    used = set(layout["configById"]["3D!triseek"]["topics"])
    for cfg in layout["configById"].values():
        for p in cfg.get("paths", []):
            used.add(p["value"].split(".", 1)[0])
    assert used - {views.RADIO} <= topics, used - topics  # the radio's only where a scenario has one
    paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    plot_fields = {p.split(".", 1)[1] for p in paths if not p.startswith(views.RADIO + ".")}
    assert plot_fields <= set(views.PLOT_JSON_SCHEMA["properties"])
    radio = sorted(p for p in paths if p.startswith(views.RADIO + "."))  # one line per directed link
    assert radio == [f"{views.RADIO}.links[{i}].per" for i in range(len(views.RADIO_LINKS))]


def test_tf_poses_are_where_each_robot_was_at_the_stamped_step(short, tmp_path):
    """Under loss some steps arrive incomplete; a pose in /tf is never another step's position."""
    lossy = with_overrides(short, {"faults.links": [{"from": "*", "to": "*", "loss": 0.3}]})
    path = tmp_path / "lossy.mcap"
    run_inproc(lossy, "tf", trace=path)
    tr = read_trace(path)
    checked = partial = 0
    for _s, channel, msg in _messages(path):
        if channel.topic != "/tf":
            continue
        transforms = json.loads(msg.data)["transforms"]
        partial += len(transforms) < 3
        for t in transforms:
            step = int(round((t["timestamp"]["sec"] + t["timestamp"]["nsec"] * 1e-9) / short.run.dt))
            robot = t["child_frame_id"].removeprefix("robot")
            assert (t["translation"]["x"], t["translation"]["y"]) == tr.states[robot][step].position, (robot, step)
            checked += 1
    assert checked > 300 and partial > 0  # the lossy steps were drawn with what arrived, no more


def test_review_rates_are_over_the_whole_trace(short, tmp_path):
    from common import messages
    from common.io.trace import TraceWriter

    path = tmp_path / "rates.mcap"
    w = TraceWriter(path, "t", short, engine="inproc")
    for k in range(101):  # the leader's states over 10 s
        w.add("triseek/t/agent/0/state", messages.encode(messages.State("0", k, k, k * 0.1, (0.0, 0.0), 1.0)), k * 0.1)
    for n, t in enumerate((5.0, 5.001)):  # two log lines a millisecond apart
        w.add("triseek/t/log/0", messages.encode(messages.Log("0", n + 1, t, "INFO", "x")), t)
    w.finish()
    info = review(path)["channel_info"]
    assert info["triseek/t/log/0"]["rate_hz"] == pytest.approx(2 / 10.0)  # not 1000/s
    assert info["triseek/t/agent/0/state"]["rate_hz"] == pytest.approx(101 / 10.0)


def test_review_plots_label_their_axes_and_say_when_there_is_no_bound(traced, tmp_path, monkeypatch):
    from common.io import plotting

    run, path = traced
    res = review(path, with_series=True)
    series = res.pop("series")
    res["bound_m"], res["bound_reason"] = None, "LMI infeasible at lambda 0.01"
    figures = {}
    monkeypatch.setattr(plotting, "_save", lambda fig, p, plt: figures.setdefault(Path(p).name, fig) and p)
    plotting.plot_review(res, series, tmp_path)
    assert all(a.get_ylabel() for a in figures["link_delays.png"].axes if a.axison)
    texts = [t.get_text() for a in figures["error.png"].axes for t in a.texts]
    assert any("no Theorem 1 bound" in t and "LMI infeasible" in t for t in texts), texts


def _trace(path, scenario, states, extra=(), bound=None):
    """A trace of ``states`` (``(sender, step, position)``) and ``extra`` ``(key, payload)`` messages."""
    from common import keys, messages
    from common.io.trace import TraceWriter

    w = TraceWriter(path, "t", scenario, engine="inproc", bound=bound)
    for sender, step, pos in states:
        w.add(keys.state("t", sender), messages.encode(messages.State(sender, step, step, step * 0.1, pos, 1.0)),
              step * 0.1)
    for key, payload in extra:
        w.add(key, payload, 1.0)
    w.finish()
    return path


def test_a_stiff_stored_scenario_is_refused_quickly_in_one_line(short, bound, tmp_path):
    """A stored scenario no run accepts (k1 dt = 1e5: outside the agents' Euler step condition,
    common.scenario) -- a trace from an older triseek, or forged -- is refused, fast, never
    integrated."""
    import dataclasses
    import time

    stiff = dataclasses.replace(short, gains=dataclasses.replace(short.gains, k1=1e6))  # past validation
    path = _trace(tmp_path / "stiff.mcap", stiff, [(r, k, (float(k), 0.0)) for k in range(50) for r in "012"],
                  bound=bound)
    t0 = time.perf_counter()
    out = subprocess.run(TRISEEK + ["review", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert time.perf_counter() - t0 < 30.0
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "k1" in out.stderr, out.stderr


def test_a_state_beyond_the_runs_last_step_is_a_finding_not_a_horizon(short, bound, tmp_path):
    import time

    from common import keys, messages

    states = [(r, k, (float(k), 1.0)) for k in range(20) for r in "012"] + [("0", 2**62, (5.0, 5.0))]
    odd_row = messages.Report("0", 1, 1.0, [messages.ReceivedRow("1->x", 3, 0.3, 0.3)], [])
    diag = messages.Diag("1", 1, 2.0, {"status": {"ok": True}, "steps": 19})
    path = _trace(tmp_path / "odd.mcap", short, states, bound=bound,
                  extra=[(keys.report("t", "0"), messages.encode(odd_row)),
                         (keys.diag("t", "1"), messages.encode(diag))])
    t0 = time.perf_counter()
    res = review(path)
    assert time.perf_counter() - t0 < 5.0  # the ideal run is integrated over the run, not to 4.6e17 s
    assert res["final_step"] == 19 and res["final_error_m"] == pytest.approx(np.linalg.norm([19.0 - 100, 1.0 - 100]))
    findings = " | ".join(res["findings"])
    assert "beyond the run's last (400), the first for step 4611686018427387904" in findings
    assert "'1->x'" in findings and "agent 1's final report" in findings
    assert not any("x" in link for link in res["links"]) and res["agents"]["1"]["status"] is None
    assert res["status"] == "degraded" and res["reasons"] and res["complete"] and res["integrity"]["status"] == "intact"
