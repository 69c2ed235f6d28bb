"""Fault injection: the models (statistics of the per-message decisions), the [faults] section's
validation, and the in-process world under faults (repeatable, recovering, degrading clearly)."""

import copy
import json

import numpy as np
import pytest

from agents.inproc import run_inproc
from common import ideal
from common.faults import Burst, LinkFaults, LinkSpec, Partition
from common.io.review import review
from common.scenario import ScenarioError, parse_scenario, to_toml
from deploy.catalog import load
from tests.conftest import triseek_main

N = 20000


def _link(**kw) -> LinkFaults:
    parts = kw.pop("partitions", ())
    return LinkFaults("1", "0", 7, LinkSpec("1", "0", **kw), parts)


def test_bernoulli_loss_delay_jitter_and_duplicates_have_the_configured_statistics():
    link = _link(delay=2.0, jitter=0.5, loss=0.3, duplicate=0.1)
    out = [link.decide(s, 0.1 * s) for s in range(N)]
    lost = sum(1 for o in out if not o) / N
    assert abs(lost - 0.3) < 4 * np.sqrt(0.3 * 0.7 / N)
    delays = np.array([d for o in out for d in o])
    assert delays.min() >= 1.5 and delays.max() <= 2.5 and abs(delays.mean() - 2.0) < 0.02
    dup = sum(1 for o in out if len(o) == 2) / sum(1 for o in out if o)
    assert abs(dup - 0.1) < 4 * np.sqrt(0.1 * 0.9 / (0.7 * N))
    # jitter reorders: some later message arrives before an earlier one
    arrivals = [(0.1 * s + o[0], s) for s, o in enumerate(out) if o]
    assert any(b[0] < a[0] for a, b in zip(arrivals, arrivals[1:]))


def test_decisions_depend_only_on_seed_link_and_sequence_number():
    a, b = _link(loss=0.5, jitter=1.0, delay=1.0), _link(loss=0.5, jitter=1.0, delay=1.0)
    order = np.random.default_rng(0).permutation(500)
    first = {s: a.decide(int(s), 0.0) for s in range(500)}
    shuffled = {int(s): b.decide(int(s), 0.0) for s in order}  # another arrival order
    assert first == shuffled
    other = LinkFaults("2", "0", 7, LinkSpec("2", "0", loss=0.5), ())
    assert [bool(other.decide(s, 0.0)) for s in range(200)] != [bool(first[s]) for s in range(200)]


def test_gilbert_elliott_loss_is_bursty_with_its_stationary_rate():
    burst = Burst(p_enter=0.05, p_exit=0.25, loss_good=0.0, loss_bad=1.0)
    link = _link(burst=burst)
    lost = np.array([not link.decide(s, 0.0) for s in range(N)])
    assert abs(lost.mean() - burst.mean_loss) < 0.03  # 0.05 / 0.30 = 0.1667
    edges = np.diff(np.r_[0, lost.astype(int), 0])
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)  # lengths of the runs of losses
    assert abs(bursts.mean() - 1 / burst.p_exit) < 0.5  # ~4; Bernoulli at the same rate gives ~1.2


def test_a_partition_cuts_only_inside_its_window():
    link = _link(partitions=(Partition((("1", "0"),), 10.0, 20.0),))
    assert link.decide(1, 9.99) == [0.0] and link.decide(2, 10.0) == [] and link.decide(3, 19.99) == []
    assert link.decide(4, 20.0) == [0.0]


@pytest.mark.parametrize("faults,key", [
    ({"links": [{"from": "3", "to": "0"}]}, "faults.links[0].from"),
    ({"links": [{"from": "0", "to": "1", "delay": -0.5}]}, "faults.links[0].delay"),
    ({"links": [{"from": "0", "to": "1", "loss": 1.2}]}, "faults.links[0].loss"),
    ({"links": [{"from": "0", "to": "1", "burst": {"p_enter": 0.1, "p_exit": 2.0}}]}, "faults.links[0].burst.p_exit"),
    ({"links": [{"from": "0", "to": "1", "duplicate": -0.1}]}, "faults.links[0].duplicate"),
    ({"links": [{"from": "0", "to": "0"}]}, "faults.links[0].to"),
    ({"partitions": [{"links": [["1", "0"]], "start": 30.0, "end": 20.0}]}, "faults.partitions[0].end"),
    ({"partitions": [{"links": [["1", "x"]], "start": 1.0, "end": 2.0}]}, "faults.partitions[0].links[0]"),
    ({"processes": [{"role": "7", "action": "crash", "at": 1.0}]}, "faults.processes[0].role"),
    ({"processes": [{"role": "1", "action": "pause", "at": 1.0}]}, "faults.processes[0].duration"),
    ({"processes": [{"role": "1", "action": "crash", "at": 900.0}]}, "faults.processes[0].at"),
    ({"surprise": 1}, "faults.surprise"),
    ({"partitions": [{"links": [["0", "0"]], "start": 1.0, "end": 2.0}]}, "faults.partitions[0].links[0]"),
    ({"processes": [{"role": "1", "action": "crash", "at": 10.0},
                    {"role": "1", "action": "pause", "at": 20.0, "duration": 5.0}]}, "faults.processes[1].at"),
    ({"processes": [{"role": "1", "action": "pause", "at": 10.0, "duration": 5.0},
                    {"role": "1", "action": "pause", "at": 12.0, "duration": 5.0}]}, "faults.processes[1]"),
])
def test_bad_faults_sections_name_the_key(faults, key, tmp_path, capsys):
    doc = load("paper-field1").resolved()
    doc["faults"] = faults
    with pytest.raises(ScenarioError) as err:
        parse_scenario(doc, "s.toml")
    assert f"s.toml: {key}:" in str(err.value)
    path = tmp_path / "bad.toml"
    path.write_text(to_toml(doc))
    code, _out, err = triseek_main(capsys, "ideal", str(path))
    assert code == 2 and key in err and len(err.strip().splitlines()) == 1, err


# -- the in-process world under faults --------------------------------------------------------


def _scenario(duration=120.0, **faults):
    doc = load("paper-field1").resolved()
    doc["run"]["duration"] = duration
    doc["faults"] = faults
    return parse_scenario(copy.deepcopy(doc))


AGENT_LINKS = [{"from": a, "to": b, "delay": 2.0, "jitter": 0.5, "loss": 0.4, "duplicate": 0.05}
               for a in "012" for b in "012" if a != b]


def test_same_seed_same_result_bit_for_bit_other_seed_differs():
    sc = _scenario(links=AGENT_LINKS)
    a, b = run_inproc(sc), run_inproc(sc)
    np.testing.assert_array_equal(a.positions, b.positions)
    doc = sc.resolved()
    doc["run"]["seed"] = 99
    c = run_inproc(parse_scenario(doc))
    assert not np.array_equal(np.nan_to_num(a.positions), np.nan_to_num(c.positions))


@pytest.mark.parametrize("estimator", ["latest", "aligned"])
def test_zero_faults_reproduce_the_ideal_discretisation(estimator):
    doc = load("paper-field1").resolved()
    doc["run"]["duration"] = 60.0
    doc["network"]["estimator"] = estimator
    # a partition after the end: every link gets a fault model and takes the faulty delivery
    # path (decisions drawn, deliveries routed), yet nothing happens to any message
    doc["faults"] = {"partitions": [{"links": [["*", "*"]], "start": 1e6, "end": 2e6}]}
    sc = parse_scenario(doc)
    assert run_inproc(sc).agents and all(l is not None for l in
                                         __import__("common.faults", fromlist=["Links"]).Links(sc.faults, 1)._links.values())
    np.testing.assert_array_equal(run_inproc(sc).positions, ideal.euler(sc))


def test_a_partition_that_heals_lets_the_formation_recover():
    cut = [["0", "1"], ["1", "0"], ["0", "2"], ["2", "0"]]
    sc = _scenario(duration=300.0, partitions=[{"links": cut, "start": 100.0, "end": 160.0}])
    run = run_inproc(sc)
    p = run.positions
    f_err = np.linalg.norm(np.concatenate([p[:, 1] - p[:, 0] - sc.formation[0], p[:, 2] - p[:, 0] - sc.formation[1]],
                                          axis=1), axis=1)
    during = f_err[1000:1600]
    assert np.nanmax(during) > 10 * f_err[999]  # followers cut off from the leader fall out of formation
    assert f_err[-1] < 0.01  # ... and regain it after the partition heals
    clean = run_inproc(_scenario(duration=300.0))
    assert run.agents[1].stats.no_data_steps > 0 and run.status == "ok"
    assert abs(run.final_error_m - clean.final_error_m) < 0.5 * clean.final_error_m  # back on course


def test_a_crashed_follower_ends_the_run_with_a_clear_status_and_a_readable_trace(tmp_path):
    sc = _scenario(duration=100.0, processes=[{"role": "2", "action": "crash", "at": 50.0}])
    run = run_inproc(sc, trace=tmp_path / "t.mcap")
    assert run.status == "degraded" and run.verdict.reasons == ("agent 2 crashed at t=50 s (injected)",)
    a0 = run.agents[0]
    assert 2 in a0.gone and a0.stats.no_gradient_steps >= 490  # no triangle: the leader holds
    # the crash at t = 50 s comes before agent 2's step 500: its last state is step 499
    assert np.all(np.isfinite(run.positions[:500])) and np.all(np.isnan(run.positions[500:, 2]))
    held = run.positions[520:, 0]
    assert np.ptp(held[~np.isnan(held[:, 0])], axis=0).max() < 1e-12
    res = review(tmp_path / "t.mcap")
    assert res["status"] == "degraded" and res["reason"] == "agent 2 crashed at t=50 s (injected)" and not res["truncated"]
    assert set(res["agents"]) == {"0", "1"}


def test_a_paused_field_service_costs_measurements_not_the_run():
    sc = _scenario(duration=100.0, processes=[{"role": "field", "action": "pause", "at": 30.0, "duration": 5.0}])
    run = run_inproc(sc)
    fails = [a.stats.field_failures for a in run.agents]
    assert all(45 <= f <= 52 for f in fails), fails  # ~5 s of 0.1 s steps without a sample
    assert np.isfinite(run.final_error_m) and run.status == "degraded" and run.verdict.reasons[0].startswith("the field service paused")


def test_review_shows_the_injected_faults_as_the_receivers_saw_them(tmp_path):
    links = [{"from": "1", "to": "0", "delay": 0.5, "jitter": 0.1, "loss": 0.3},
             {"from": "2", "to": "1", "delay": 0.0, "duplicate": 0.2},
             {"from": "0", "to": "field", "delay": 0.03, "loss": 0.1}]
    sc = _scenario(duration=200.0, links=links)
    run_inproc(sc, trace=tmp_path / "t.mcap")
    res = review(tmp_path / "t.mcap")
    l10 = res["links"]["1->0"]
    assert abs(l10["lost"] / l10["expected"] - 0.3) < 4 * np.sqrt(0.3 * 0.7 / l10["expected"])
    assert abs(l10["delay_p50_s"] - 0.5) < 0.02 and 0.4 <= l10["delay_p99_s"] - 0.0 <= 0.6 + 1e-9
    l21 = res["links"]["2->1"]
    assert l21["lost"] == 0 and abs(l21["duplicates"] / l21["delivered"] - 0.2) < 0.04
    q = res["links"]["0->field"]
    assert abs(q["lost"] / q["expected"] - 0.1) < 0.03 and q["delay_p50_s"] == pytest.approx(0.03)
    assert res["links"]["1->2"]["lost"] == 0 and res["links"]["1->2"]["delay_max_s"] == 0.0  # untouched link


def test_views_of_a_faulty_run_validate_against_foxglove_schemas(tmp_path):
    import jsonschema
    from mcap.reader import make_reader

    sc = _scenario(duration=60.0, links=AGENT_LINKS, processes=[{"role": "1", "action": "crash", "at": 40.0}])
    run_inproc(sc, trace=tmp_path / "t.mcap")
    validators = {}
    n = 0
    with (tmp_path / "t.mcap").open("rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                v = validators.setdefault(schema.name, jsonschema.Draft202012Validator(json.loads(schema.data)))
                v.validate(json.loads(msg.data))
                n += 1
    assert n > 1000 and "triseek.agent_plot/1" in validators
