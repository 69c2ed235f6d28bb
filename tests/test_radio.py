"""The radio model (common/radio.py, ``[network.radio]``, ``triseek radio``): its numbers equal the
documented equations, computed here from them, and published reference points; bad tables name
the file and key; the shadowing field is seeded, symmetric and correlated over its distance."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.radio import DEFAULT_OVERHEAD_BYTES, Radio, Shadowing, bpsk_ber, free_space_loss_db
from common.scenario import ScenarioError, parse_scenario, to_toml
from tests.conftest import triseek_main


def _doc(field1_doc, radio: dict) -> dict:
    doc = json.loads(json.dumps(field1_doc))
    doc["name"] = "radio-test"
    doc.setdefault("network", {})["radio"] = radio
    return doc


def test_the_model_is_its_equations(field1_doc):
    rng = np.random.default_rng(5)
    for _ in range(200):
        radio = {"frequency_ghz": float(rng.uniform(0.1, 60)), "tx_power_dbm": float(rng.uniform(-10, 30)),
                 "path_loss_exponent": float(rng.uniform(1.5, 6)), "noise_floor_dbm": float(rng.uniform(-110, -60)),
                 "overhead_bytes": int(rng.integers(0, 200))}
        if rng.random() < 0.5:
            radio["reference_loss_db"] = float(rng.uniform(20, 80))
        s = parse_scenario(_doc(field1_doc, radio), "r.toml")
        d, n = float(10 ** rng.uniform(-1, 3.5)), int(rng.integers(1, 2000))
        pl0 = radio.get("reference_loss_db", 20 * math.log10(4 * math.pi * radio["frequency_ghz"] * 1e9 / 299_792_458.0))
        pl = pl0 + 10 * radio["path_loss_exponent"] * math.log10(max(d, 1.0))
        snr = radio["tx_power_dbm"] - pl - radio["noise_floor_dbm"]
        ber = 0.5 * math.erfc(math.sqrt(10 ** (snr / 10)))
        per = 1 - (1 - ber) ** (8 * (n + radio["overhead_bytes"]))
        got = s.radio.at(d, n)
        assert got["path_loss_db"] == pytest.approx(pl, abs=1e-9) and got["snr_db"] == pytest.approx(snr, abs=1e-9)
        assert got["per"] == pytest.approx(per, abs=1e-9) and got["frame_bytes"] == n + radio["overhead_bytes"]


def test_published_reference_points():
    # uncoded BPSK: BER 1e-5 at Eb/N0 = 9.59 dB (Sklar, Digital Communications, 2nd ed., fig. 4.25), 0.0786 at 0 dB
    assert bpsk_ber(9.5) > 1e-5 > bpsk_ber(9.7)
    assert bpsk_ber(0.0) == pytest.approx(0.0786496, abs=1e-7)  # Q(sqrt 2), from a table of the Q function
    # ns-3's LogDistancePropagationLossModel: exponent 3, 46.6777 dB at 1 m -- free space at 5.15 GHz
    # with c taken as 3e8 m/s (the exact c gives 0.006 dB more)
    assert free_space_loss_db(5.15 * 299_792_458.0 / 3e8) == pytest.approx(46.6777, abs=5e-4)
    r = Radio(frequency_ghz=5.15, reference_loss_db=46.6777)
    assert r.path_loss_db(10.0) == pytest.approx(46.6777 + 30.0, abs=1e-9) and Radio().path_loss_exponent == 3.0
    assert r.path_loss_db(0.2) == r.path_loss_db(1.0) == r.pl0_db  # nearer than d0: d0's loss
    assert Radio().overhead_bytes == DEFAULT_OVERHEAD_BYTES == 28 + 8 + 20 + 32 + 8


def test_a_measured_table_is_interpolated_in_snr_and_clamped(field1_doc):
    s = parse_scenario(_doc(field1_doc, {"error_model": "table", "table": [[0, 1.0], [10, 0.5], [20, 0.0]]}), "r.toml")
    r = s.radio
    assert r.per_at_snr(-5, 100) == 1.0 and r.per_at_snr(25, 100) == 0.0
    assert r.per_at_snr(5, 100) == pytest.approx(0.75, abs=1e-12) and r.per_at_snr(15, 1) == pytest.approx(0.25, abs=1e-12)
    assert r.per_at_snr(10, 5000) == 0.5  # a table is of one frame size: the size does not enter


@pytest.mark.parametrize("radio,key", [
    ({"path_loss_exponent": 0.5}, "network.radio.path_loss_exponent"),
    ({"frequency_ghz": "2.4"}, "network.radio.frequency_ghz"),
    ({"shadowing_db": -1}, "network.radio.shadowing_db"),
    ({"noise_floor_dbm": float("nan")}, "network.radio.noise_floor_dbm"),
    ({"overhead_bytes": 1.5}, "network.radio.overhead_bytes"),
    ({"model": "two-ray"}, "network.radio.model"),
    ({"error_model": "qam"}, "network.radio.error_model"),
    ({"error_model": "table"}, "network.radio.table"),
    ({"table": [[0, 1], [1, 0]]}, "network.radio.table"),
    ({"error_model": "table", "table": [[0, 1]]}, "network.radio.table"),
    ({"error_model": "table", "table": [[0, 1], [0, 0.5]]}, "network.radio.table[1]"),
    ({"error_model": "table", "table": [[0, 1.5], [3, 0.5]]}, "network.radio.table[0]"),
    ({"error_model": "table", "table": [[0, 1], ["x", 0.5]]}, "network.radio.table"),
    ({"range_m": 0.5}, "network.radio.range_m"),  # nearer than d0 = 1 m
    ({"range_m": "far"}, "network.radio.range_m"),
    ({"rangee_m": 30}, "network.radio.rangee_m"),  # (a typo: the known keys listed)
])
def test_a_bad_radio_table_names_the_file_and_key(field1_doc, radio, key):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_doc(field1_doc, radio), "r.toml")
    assert str(err.value).startswith(f"r.toml: {key}: "), str(err.value)


def test_the_shadowing_is_seeded_symmetric_and_correlated_over_its_distance():
    r = Radio(shadowing_db=6.0, shadowing_distance_m=20.0)
    a, b = Shadowing(r, 1), Shadowing(r, 1)
    assert a.db((1.0, 2.0), (30.0, -4.0)) == b.db((30.0, -4.0), (1.0, 2.0)) == b.db((1.0, 2.0), (30.0, -4.0))
    assert Shadowing(r, 2).db((1.0, 2.0), (30.0, -4.0)) != a.db((1.0, 2.0), (30.0, -4.0))
    assert Shadowing(Radio(), 1).db((0.0, 0.0), (500.0, 0.0)) == 0.0
    # over many places and seeds: sigma, and the correlation exp(-1/2) one distance apart
    rng = np.random.default_rng(0)
    here, there = [], []
    for seed in range(300):
        s = Shadowing(r, seed)
        for x in rng.uniform(-1e3, 1e3, (10, 2)):
            here.append(s.db(x, x))
            there.append(s.db(x + (20.0, 0.0), x + (20.0, 0.0)))
    assert np.std(here) == pytest.approx(6.0, rel=0.1)
    assert np.corrcoef(here, there)[0, 1] == pytest.approx(math.exp(-0.5), abs=0.08)


def test_triseek_radio_prints_the_models_numbers_and_plots(field1_doc, tmp_path, capsys):
    path = tmp_path / "r.toml"
    path.write_text(to_toml(_doc(field1_doc, {"path_loss_exponent": 3.5, "tx_power_dbm": 10.0})))
    code, out, err = triseek_main(capsys, "radio", str(path), "--distance", "40", "--bytes", "100", "--json",
                                  "--plot", str(tmp_path / "per.png"))
    r = json.loads(out)
    assert code == 0, err
    want = parse_scenario(_doc(field1_doc, {"path_loss_exponent": 3.5, "tx_power_dbm": 10.0}), "x").radio.at(40.0, 100)
    assert {k: r[k] for k in ("path_loss_db", "snr_db", "per", "frame_bytes")} == {k: want[k] for k in
                                                                                  ("path_loss_db", "snr_db", "per", "frame_bytes")}
    assert 0 < r["per"] < 1 and (tmp_path / "per.png").stat().st_size > 10_000
    code, out, err = triseek_main(capsys, "radio", str(path), "--distance", "5")
    assert code == 0 and "path_loss_db" in out and "snr_db" in out and "per" in out
    code, _out, err = triseek_main(capsys, "radio", "paper-field1", "--distance", "5")
    assert code == 2 and "network.radio" in err and "paper-field1.toml" in err
    code, _out, err = triseek_main(capsys, "radio", str(path), "--distance", "-1")
    assert code == 2 and "--distance" in err


def test_a_packet_run_of_a_radio_scenario_through_a_router_is_refused_in_one_line(field1_doc, tmp_path, capsys):
    """The packet plane's radio is between two robots: through a router, which is none, every
    packet would cross a link the model cannot place."""
    doc = _doc(field1_doc, {})
    doc["network"]["emulation"], doc["run"]["clock"] = "packet", "wall"
    path = tmp_path / "r.toml"
    path.write_text(to_toml(doc))
    code, _out, err = triseek_main(capsys, "run", str(path), "--layout", "router", "--duration", "1",
                                   "--out", str(tmp_path / "run"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and f"{path}" in err and ": network.radio: " in err, err
    assert "peer layout" in err and not (tmp_path / "run").exists()


def test_the_radio_loses_by_the_positions_and_leaves_the_other_faults_decisions_alone():
    """Each message is lost when its own uniform is below the PER of where its two robots were;
    the draws are the radio's own, so the link's other faults decide every surviving message as
    they would without a radio."""
    from common import messages
    from common.faults import FaultPlan, LinkSpec
    from common.io.netem import LinkLayer
    from common.radio import RadioLinks

    radio = Radio(tx_power_dbm=-1.0)
    plan = FaultPlan(links=(LinkSpec("0", "1", delay=2.0, jitter=1.0, loss=0.2),))
    plain, layer = LinkLayer(plan, seed=3), LinkLayer(plan, seed=3, radio=radio)
    model = RadioLinks(radio, 3)
    lost = 0
    for seq in range(1, 2001):
        near = 28.0 + 4.0 * (seq % 5) / 4  # 28 .. 32 m: PER from 0.02 to 0.42
        state = messages.encode(messages.State("0", seq, seq, seq * 0.1, (near, 0.0), 1.0, None, seq * 0.1,
                                               (0.0, 0.0)))
        gone = layer.radio_lost("0", "1", seq, state, lambda t: (0.0, 0.0))  # the receiver stays at the origin
        per = model.state((near, 0.0), (0.0, 0.0), len(state))[2]
        assert gone == (model.uniform("0", "1", seq) < per)
        assert layer.fates("0", "1", seq, seq * 0.1) == plain.fates("0", "1", seq, seq * 0.1)
        lost += gone
    assert 0.1 * 2000 < lost < 0.3 * 2000  # the mean PER of those distances is ~0.19
    assert not layer.radio_lost("0", "field", 1, state, lambda t: (0.0, 0.0)) and not layer.faulted("field", "0")
    assert layer.faulted("2", "1") and not plain.faulted("2", "1")  # every agent link is a radio link


def test_a_radio_link_that_delivers_nothing_still_has_its_row(tmp_path):
    """A radio too weak for the formation: every state lost, each agent link in the review with
    what it owed, its model PER ~1, and no delays (and the text output prints it)."""
    from agents.inproc import run_inproc
    from common.io.review import review
    from common.scenario import load_scenario, with_overrides
    from tests.conftest import ROOT

    deaf = with_overrides(load_scenario(ROOT / "deploy" / "scenarios" / "radio-wide.toml"),
                          {"network.radio.range_m": 5.0, "run.duration": 3.0})
    run_inproc(deaf, trace=tmp_path / "deaf.mcap")
    rev = review(tmp_path / "deaf.mcap")
    for a in "012":
        for b in "012":
            if a != b:
                got = rev["links"][f"{a}->{b}"]
                assert got["delivered"] == 0 and got["lost"] == got["expected"] == got["radio_messages"] >= 28, got
                assert got["radio_per"] > 0.999 and got["delay_p50_s"] is None, got


def test_a_radio_run_loses_what_the_model_says_and_is_the_same_in_both_worlds(tmp_path):
    """radio-wide, its formation held at ~30 m (a state's PER ~0.155): on every agent link the
    states lost are within the 99 % interval of the model's count (a sum of Bernoulli trials,
    one per state, at the PER of where its robots were), in-process and on the lockstep clock,
    whose runs are the same bit for bit; the trace's radio view has each link at each step."""
    from common.io.review import review
    from common.io.trace import read_trace
    from common.views import RADIO, RADIO_LINKS
    from tests.conftest import triseek_run
    from tests.test_lockstep import _assert_same_as_inproc

    out = tmp_path / "run"
    code, stdout, stderr = triseek_run(out, "radio-wide", "--duration", "60")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["status"] == "ok" and summary["lockstep"]["free_instants"] == 0, summary["lockstep"]
    _scenario, run = _assert_same_as_inproc(out, tmp_path, summary)
    rev = review(out / "trace.mcap")
    for link in (f"{a}->{b}" for a, b in RADIO_LINKS):
        got = rev["links"][link]
        assert got["radio_messages"] >= 590 and 0.05 < got["radio_per"] < 0.3, (link, got)
        assert abs(got["lost"] - got["radio_lost_expected"]) <= 2.576 * got["radio_lost_sd"], (link, got)
        assert summary["links"][link]["radio_lost_expected"] == got["radio_lost_expected"]
    assert "radio_per" not in rev["links"]["0->field"]
    tr = read_trace(out / "trace.mcap")
    assert tr.counts[RADIO] >= 590, tr.counts.get(RADIO)


def test_huge_and_extreme_table_entries_are_one_line_errors(field1_doc):
    for table, key in (([[10**400, 0.5], [2, 1]], "network.radio.table"),
                       ([[-1e308, 0.0], [1e308, 1.0]], "network.radio.table[0]"),
                       ([[True, 0.5], [2, 1]], "network.radio.table")):
        with pytest.raises(ScenarioError) as err:
            parse_scenario(_doc(field1_doc, {"error_model": "table", "table": table}), "r.toml")
        assert str(err.value).startswith(f"r.toml: {key}: "), str(err.value)
    with pytest.raises(ScenarioError, match="frequency_ghz"):
        parse_scenario(_doc(field1_doc, {"frequency_ghz": 0.01}), "r.toml")  # d0 = 1 m would be in the near field


def test_range_m_sets_the_power_that_puts_a_states_per_at_one_half_there(field1_doc):
    """``range_m`` in place of ``tx_power_dbm``: the median link's PER for a typical state is 0.5
    at that distance, whatever the exponent or the error model; the power is the one a file that
    gave it would read; the two together, an unreachable power or a table that never crosses 0.5
    are one-line errors naming the key."""
    from common.radio import typical_state_bytes

    n = typical_state_bytes()
    rng = np.random.default_rng(11)
    for _ in range(20):
        radio = {"range_m": float(rng.uniform(5, 80)), "path_loss_exponent": float(rng.uniform(2, 4))}
        s = parse_scenario(_doc(field1_doc, radio), "r.toml")
        assert s.radio.at(radio["range_m"], n)["per"] == pytest.approx(0.5, abs=1e-9)
        given = parse_scenario(_doc(field1_doc, {"tx_power_dbm": s.radio.tx_power_dbm,
                                                 "path_loss_exponent": radio["path_loss_exponent"]}), "r.toml")
        assert given.radio.at(33.0, n) == s.radio.at(33.0, n)
        again = parse_scenario(json.loads(json.dumps({**s.resolved(), "name": "again"})), "again.toml")
        assert again.radio == s.radio  # the resolved scenario keeps range_m, not the power
    table = {"error_model": "table", "table": [[0, 1.0], [10, 0.8], [20, 0.2], [30, 0.0]], "range_m": 40.0}
    s = parse_scenario(_doc(field1_doc, table), "r.toml")
    assert s.radio.at(40.0, n)["snr_db"] == pytest.approx(15.0, abs=1e-9)  # 0.5 is halfway from 0.8 to 0.2
    for radio, says in (({"range_m": 30.0, "tx_power_dbm": 0.0}, "not both"),
                        ({"range_m": 1e6, "path_loss_exponent": 8.0}, "transmit power"),
                        ({"error_model": "table", "table": [[0, 0.4], [10, 0.1]], "range_m": 30.0}, "never crosses")):
        with pytest.raises(ScenarioError) as err:
            parse_scenario(_doc(field1_doc, radio), "r.toml")
        assert str(err.value).startswith("r.toml: network.radio.range_m: ") and says in str(err.value), str(err.value)


def test_a_wall_clock_radio_run_loses_what_the_model_says(tmp_path):
    """The application plane's radio on the wall clock (the same code as in the other worlds,
    with real deliveries): radio-wide for 20 simulated s at its time scale, on every agent link
    the states lost within the 99 % interval of the model's count, and the deadline misses its
    losses cause counted as the plan's (an in-process run of the scenario), not the host's."""
    from common.views import RADIO_LINKS
    from tests.conftest import triseek_run

    code, stdout, stderr = triseek_run(tmp_path / "run", "radio-wide", "--clock", "wall", "--duration", "20")
    assert code == 0, stderr
    summary = json.loads(stdout)
    # ok, or degraded by the host alone (a wall-clock run has a miss budget: docs/testing.md)
    host_only = (summary["status"] == "degraded"
                 and all("the run measured the host" in why for why in summary["reasons"]))
    assert summary["status"] == "ok" or host_only, summary["reasons"]
    # a lost state is a wait to the deadline: the misses the radio causes are the plan's, not the host's
    assert summary["misses_explained"] > 0 and summary["deadline_misses"] >= summary["misses_explained"], summary
    for a, b in RADIO_LINKS:
        got = summary["links"][f"{a}->{b}"]
        assert got["radio_messages"] >= 190 and 0.05 < got["radio_per"] < 0.3, got
        assert abs(got["lost"] - got["radio_lost_expected"]) <= 2.576 * got["radio_lost_sd"], got
