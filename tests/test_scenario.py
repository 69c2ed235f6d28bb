"""Scenario validation: every bad file names the file and the key; the CLI exits 2, no traceback."""

import copy
import subprocess
import tomllib

import numpy as np
import pytest

from common.scenario import ScenarioError, load_scenario, parse_scenario, to_toml
from tests.conftest import SCENARIOS, triseek_main


def _dump(doc: dict) -> str:
    return to_toml(doc)


def test_shipped_scenarios_load():
    for path in sorted(SCENARIOS.glob("*.toml")):
        s = load_scenario(path)
        assert s.initial.shape == (3, 2) and s.formation.shape == (2, 2)
        assert np.linalg.eigvalsh(s.field.hessian(s.source))[-1] < 0


def test_toml_writer_round_trips(field1_doc):
    assert tomllib.loads(to_toml(field1_doc)) == field1_doc
    s = parse_scenario(field1_doc, "a.toml")
    again = parse_scenario(tomllib.loads(to_toml(s.resolved())), "b.toml")
    assert again.resolved() == s.resolved()


def test_missing_source_is_found(field1_doc):
    del field1_doc["field"]["source"]
    s = parse_scenario(field1_doc, "x.toml")
    np.testing.assert_allclose(s.source, [100, 100], atol=1e-8)
    assert not s.source_declared


def _mutations():
    def set_(path, value):
        def f(d):
            t = d
            for p in path[:-1]:
                t = t[p]
            t[path[-1]] = value
        return f

    def delete(path):
        def f(d):
            t = d
            for p in path[:-1]:
                t = t[p]
            del t[path[-1]]
        return f

    return [
        ("unknown top-level key", set_(["colour"], "red"), "colour", "unknown key"),
        ("unknown nested key", set_(["gains", "k3"], 1.0), "gains.k3", "unknown key"),
        ("missing key", delete(["gains", "k1"]), "gains.k1", "missing"),
        ("missing table", delete(["run"]), "run", "missing"),
        ("wrong type", set_(["gains", "k0"], "fast"), "gains.k0", "number"),
        ("bool is not a number", set_(["run", "dt"], True), "run.dt", "number"),
        ("non-positive gain", set_(["gains", "k2"], 0.0), "gains.k2", "positive"),
        ("negative dt", set_(["run", "dt"], -0.1), "run.dt", "positive"),
        ("dt longer than run", set_(["run", "dt"], 1000.0), "run.dt", "duration"),
        ("seed not integer", set_(["run", "seed"], 1.5), "run.seed", "integer"),
        ("vector wrong length", set_(["initial", "x1"], [1.0, 0.0, 0.0]), "initial.x1", "[x, y]"),
        ("q wrong shape", lambda d: d["field"]["terms"][0].update(q=[1.0, 0.0]), "field.terms[0].q", "2x2"),
        ("q not symmetric", lambda d: d["field"]["terms"][0].update(q=[[1e-5, 1e-6], [0.0, 1e-5]]), "field.terms[0].q", "symmetric"),
        ("q not positive definite", lambda d: d["field"]["terms"][0].update(q=[[1e-5, 0.0], [0.0, -1e-5]]), "field.terms[0].q", "positive definite"),
        ("negative amplitude", lambda d: d["field"]["terms"][0].update(amplitude=-1.0), "field.terms[0].amplitude", "positive"),
        ("no terms", set_(["field", "terms"], []), "field.terms", "one or more"),
        ("collinear start", set_(["initial", "x2"], [2.0, 0.0]), "initial", "collinear"),
        ("coincident start", set_(["initial", "x1"], [0.0, 0.0]), "initial", "differ"),
        ("parallel formation", set_(["formation", "r2"], [0.8, 0.0]), "formation.r2", "parallel"),
        ("zero formation vector", set_(["formation", "r1"], [0.0, 0.0]), "formation.r1", "non-zero"),
        ("bad orientation", set_(["formation", "orientation"], "sideways"), "formation.orientation", "assumption2"),
        ("source not a maximum", set_(["field", "source"], [0.0, 0.0]), "field.source", "strict local maximum"),
        ("negative noise", lambda d: d["field"].update(noise={"std": -1.0}), "field.noise.std", ">= 0"),
        ("unknown noise key", lambda d: d["field"].update(noise={"sigma": 1.0}), "field.noise.sigma", "unknown key"),
        ("bad gradient mode", set_(["network"], {"gradient": "everyone"}), "network.gradient", "local"),
        ("network not a table", set_(["network"], 3), "network", "table"),
        ("source slightly off", set_(["field", "source"], [100.0, 100.01]), "field.source", "strict local maximum"),
        ("unknown emulation", set_(["network"], {"emulation": "kernel"}), "network.emulation", "packet"),
        ("udp without packets", set_(["network"], {"transport": "udp"}), "network.transport", "packet"),
        ("packets on virtual time", set_(["network"], {"emulation": "packet"}), "run.clock", "wall"),
        ("rate limit without packets",
         lambda d: d.update(faults={"links": [{"from": "0", "to": "1", "rate_kbit": 100.0}]}),
         "faults.links[0].rate_kbit", "packet"),
        ("drop on virtual time", set_(["network"], {"congestion": "drop"}), "network.congestion", "wall"),
        ("unknown congestion", set_(["network"], {"congestion": "wait"}), "network.congestion", "block"),
        ("queue without a rate",
         lambda d: d.update(faults={"links": [{"from": "0", "to": "1", "queue": 10}]}), "faults.links[0].queue", "rate"),
    ]


@pytest.mark.parametrize("name,mutate,key,expected", _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_scenarios_name_file_and_key(field1_doc, name, mutate, key, expected):
    doc = copy.deepcopy(field1_doc)
    mutate(doc)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(doc, "bad.toml")
    assert err.value.key == key
    assert str(err.value).startswith(f"bad.toml: {key}: ") or str(err.value).startswith("bad.toml: ")
    assert expected in str(err.value)


def test_cli_exits_2_with_one_line_naming_file_and_key(tmp_path, field1_doc, capsys):
    doc = copy.deepcopy(field1_doc)
    doc["gains"]["k1"] = -0.05
    path = tmp_path / "broken.toml"
    path.write_text(_dump(doc))
    for sub in ("ideal", "bound"):
        code, _out, err = triseek_main(capsys, sub, str(path))
        assert code == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1, lines
        assert str(path) in lines[0] and "gains.k1" in lines[0] and "positive" in lines[0]


def test_cli_reports_invalid_toml_and_missing_files(tmp_path, capsys):
    bad = tmp_path / "syntax.toml"
    bad.write_text("name = \n")
    code, _out, err = triseek_main(capsys, "ideal", str(bad))
    assert code == 2 and "not valid TOML" in err and str(bad) in err
    code, _out, err = triseek_main(capsys, "ideal", "no-such-scenario")
    assert code == 2 and "paper-field1" in err


@pytest.mark.parametrize("name", ["../../../x", "a b", "a/b", "*", "#", ".hidden", "x" * 65, ""])
def test_a_name_that_cannot_name_a_run_folder_is_refused_at_load(field1_doc, name):
    """One name rule, at load time: `run` once built a folder outside runs/ from "../../../x"."""
    field1_doc["name"] = name
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "bad.toml")
    assert err.value.key == "name"


@pytest.mark.parametrize("content,expected", [
    (b"name = \"x\"\n\xff\xfe garbage", "not UTF-8"),
    (b"a = " + b"[" * 2000 + b"]" * 2000, "nested too deeply"),
])
def test_unreadable_files_are_one_clear_error(tmp_path, content, expected):
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    with pytest.raises(ScenarioError, match=expected):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(tmp_path)  # a directory


def test_an_integer_beyond_float_range_is_a_clear_error(field1_doc):
    field1_doc["gains"]["k0"] = 10**400
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "big.toml")
    assert err.value.key == "gains.k0" and len(str(err.value)) < 200


# -- files that are not scenarios, and limits -------------------------------------------------------


def test_a_fifo_is_refused_without_being_read(tmp_path, triseek_cmd):
    """Opening a FIFO to read blocks until a writer comes: the reader must not wait for one."""
    import os

    fifo = tmp_path / "scenario.toml"
    os.mkfifo(fifo)
    proc = subprocess.Popen(triseek_cmd + ["ideal", str(fifo)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 2 and err.strip().splitlines() == [f"triseek: {fifo}: not a regular file (a FIFO): "
                                                                 "not a scenario"]


@pytest.mark.parametrize("make,expected", [
    (lambda p: p.write_bytes(b""), "missing required key"),
    (lambda p: p.write_bytes(b"name = \"x\"\n" + b"#" * (1 << 20)), "larger than 256 KiB"),
    (lambda p: p.write_bytes(bytes(range(256)) * 8), "not UTF-8"),
    (lambda p: (p.with_suffix(".b").symlink_to(p), p.symlink_to(p.with_suffix(".b"))), "symbolic links"),
    (lambda p: p.write_text(".".join(["a"] * 20000) + " = 1\n[run]\nx = 1\n"), "dotted key of more than 8 parts"),
    (lambda p: p.write_text("x = " + "{a = " * 9 + "1" + "}" * 9), "nested too deeply"),
    (lambda p: p.write_text("x = " + "[" * 8 + "]" * 8 + "\n"), "x: unknown key"),  # 8 levels parse
])
def test_files_that_are_not_scenarios_are_one_line_errors_at_once(tmp_path, make, expected):
    import time

    path = tmp_path / "bad.toml"
    make(path)
    start = time.monotonic()
    with pytest.raises(ScenarioError, match=expected) as err:
        load_scenario(path)
    assert time.monotonic() - start < 5 and str(err.value).startswith(str(path))
    assert len(str(err.value).splitlines()) == 1


def test_an_error_is_one_line_whatever_the_key(field1_doc):
    field1_doc["gains"]["k\n3\u2028"] = 1.0
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "odd\nname.toml")
    assert str(err.value).splitlines() == [str(err.value)] and "k\\n3\\u2028" in str(err.value)


@pytest.mark.parametrize("value", [2**63, -2**63 - 1, 10**400])
def test_integers_beyond_64_bits_are_not_toml(field1_doc, value):
    field1_doc["run"]["seed"] = value
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "big.toml")
    assert err.value.key == "run.seed" and len(str(err.value)) < 200


@pytest.mark.parametrize("name", ["-x", "-", "x" * 300, "a\nb", "é"])
def test_more_names_that_cannot_name_a_folder(field1_doc, name):
    field1_doc["name"] = name
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "bad.toml")
    assert err.value.key == "name" and len(str(err.value)) < 300


@pytest.mark.parametrize("name", ["a", "_x", "A-1_b.c", "x" * 64, "paper-field1.v2"])
def test_names_that_follow_the_rule_load(field1_doc, name):
    field1_doc["name"] = name
    assert parse_scenario(field1_doc, "ok.toml").name == name


def _random_terms(n, seed):
    rng = np.random.default_rng(seed)
    return [{"amplitude": float(rng.uniform(0.5, 2)), "center": rng.uniform(-300, 300, 2).tolist(),
             "q": [[1e-3, 0.0], [0.0, 2e-3]]} for _ in range(n)]


def test_fields_of_too_many_terms_are_refused_before_any_work(field1_doc):
    import time

    from common.scenario import MAX_TERMS

    del field1_doc["field"]["source"]
    field1_doc["field"]["terms"] = _random_terms(2000, 0)
    start = time.monotonic()
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "many.toml")
    assert time.monotonic() - start < 1 and err.value.key == "field.terms" and str(MAX_TERMS) in str(err.value)
    field1_doc["field"]["terms"] = _random_terms(MAX_TERMS, 0)
    parse_scenario(field1_doc, "enough.toml")


@pytest.mark.parametrize("mutate,key,expected", [
    (lambda d: d["run"].update(duration=1e300), "run.duration", "at most 1e+09"),
    (lambda d: d["run"].update(dt=1e-9), "run.dt", "at least 1e-06"),
    (lambda d: d["run"].update(dt=1e-5), "run.dt", "at most 1000000 steps"),
    (lambda d: d["run"].update(time_scale=1e-300), "run.time_scale", "in [0.001, 1000]"),
    (lambda d: d["run"].update(time_scale=0.001, clock="wall", duration=1e7, dt=10.0), "run.time_scale",
     "wall seconds"),
    (lambda d: d.update(network={"staleness": 1e308}), "network.staleness", "at most 1e+09"),
    (lambda d: d["initial"].update(x0=[1e300, 0.0]), "initial.x0", "within +-1e+07"),
    (lambda d: d["formation"].update(r1=[1e-4, 0.0]), "formation.r1", "at least 0.001"),
    (lambda d: d["field"]["terms"][0].update(q=[[1e-3, 0.0], [0.0, 5e-324]]), "field.terms[0].q", "eigenvalues in"),
    (lambda d: d["field"]["terms"][0].update(amplitude=1e-300), "field.terms[0].amplitude", "amplitude in"),
    (lambda d: d["field"].update(noise={"std": 1e300}), "field.noise.std", "<= 1e+100"),
    (lambda d: d.update(faults={"links": [{"from": "0", "to": "1", "delay": 1e300}]}), "faults.links[0].delay",
     "at most 1e+09"),
])
def test_values_no_computation_can_carry_out_are_refused(field1_doc, mutate, key, expected):
    mutate(field1_doc)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "bad.toml")
    assert err.value.key == key and expected in str(err.value), str(err.value)


# -- the step against the closed loop's rates (common.scenario.check_schedule) ----------------------


def _with_gains(s, **gains):
    """``s`` with other gains, past validation: what the recursion does where the check refuses."""
    import dataclasses

    return dataclasses.replace(s, gains=dataclasses.replace(s.gains, **gains))


@pytest.mark.parametrize("gain,value,ok,rule", [
    ("k1", 10.0, True, "k1 dt <= 1"), ("k1", 10.001, False, "k1 dt <= 1"), ("k1", 25.0, False, "k1 dt <= 1"),
    ("k1", 1e6, False, "k1 dt <= 1"),  # dt = 0.1
    # M_H = 2 A q = 0.02857, dt = 0.1: the boundary is k0 = 700
    ("k0", 665.0, True, "k0 M_H dt < 2"), ("k0", 700.5, False, "k0 M_H dt < 2"), ("k0", 1e6, False, "k0 M_H dt < 2")])
def test_gains_and_step_on_both_sides_of_the_euler_conditions(field1_doc, gain, value, ok, rule):
    field1_doc["gains"][gain] = value
    if ok:
        parse_scenario(field1_doc, "ok.toml")
        return
    with pytest.raises(ScenarioError) as err:
        parse_scenario(field1_doc, "stiff.toml")
    assert err.value.key == f"gains.{gain}" and rule in str(err.value)


def test_why_k_dt_1_euler_overshoot_makes_R_singular(field1_doc):
    """r1(0) = 2.5 r1* in paper-field1: at k1 dt = 5/3 the first Euler step puts agent 1 on the leader
    (R singular, up to rounding); at k1 dt = 1 it lands on r1* and R stays regular; at 2.1 the
    formation error grows."""
    from common import ideal
    from common.law import relative_positions

    s = parse_scenario(field1_doc, "f1.toml")
    np.testing.assert_allclose(s.initial[1] - s.initial[0], 2.5 * s.formation[0], rtol=1e-12)
    x = ideal.euler(_with_gains(s, k1=(5 / 3) / s.run.dt), steps=1)
    assert np.linalg.norm(x[1, 1] - x[1, 0]) < 1e-12
    x = ideal.euler(_with_gains(s, k1=1 / s.run.dt, k2=1 / s.run.dt), steps=3)
    np.testing.assert_allclose(relative_positions(x[1:]), np.broadcast_to(s.formation, (3, 2, 2)), atol=1e-12)
    x = ideal.euler(_with_gains(s, k1=2.1 / s.run.dt), steps=20)
    err = np.linalg.norm(relative_positions(x)[:, 0] - s.formation[0], axis=-1)
    assert err[-1] > 5 * err[0]  # |1 - 2.1|^20 = 6.7


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.floats(0.01, 1.0), st.floats(0.01, 1.0), st.floats(0.2, 5.0), st.floats(-3.0, 3.0), st.floats(0.2, 5.0),
       st.floats(0.3, 2.8), st.floats(0.2, 3.0), st.floats(0.3, 2.8))
def test_below_k_dt_1_det_R_keeps_its_sign_along_the_euler_recursion(z1, z2, a, b, c, t1, rho, t2):
    """The derivation of the follower condition: with Assumption 2 and 0 < k_i dt <= 1, det R of the
    forward-Euler recursion stays on the side of its corners (here: never changes sign)."""
    from common.formation import orient_assumption2

    initial = np.array([[0.0, 0.0], [a, 0.0], [b, c]])  # x2 above the x0 x1 line
    given_formation = np.array([[rho * np.cos(t1), rho * np.sin(t1)], [0.5 * np.cos(t2), 0.5 * np.sin(t2)]])
    formation, _ = orient_assumption2(given_formation, initial)
    det_star = formation[0, 0] * formation[1, 1] - formation[0, 1] * formation[1, 0]
    if abs(det_star) < 1e-6:
        return
    x = initial.copy()
    for _ in range(30):
        r = x[1:] - x[0]
        assert (r[0, 0] * r[1, 1] - r[0, 1] * r[1, 0]) * c > 0
        x[1] += -z1 * (r[0] - formation[0])  # k_i dt = z_i; the common k0 g term moves all three alike
        x[2] += -z2 * (r[1] - formation[1])


@pytest.mark.parametrize("k0_m_h_dt,converges", [(1.5, True), (1.95, True), (2.1, False)])
def test_why_k0_M_H_dt_2_the_leader_climbs_or_oscillates_away(field1_doc, k0_m_h_dt, converges):
    """Started 1 m from the source, where grad^2 f ~ -M_H I: the leader's Euler factor is 1 - k0 M_H dt."""
    from common import ideal

    field1_doc["initial"] = {"x0": [101.0, 100.0], "x1": [101.4, 100.0], "x2": [101.2, 100.3464101615137755]}
    s = parse_scenario(field1_doc, "near.toml")
    m_h = s.field.hessian_norm_upper_bound()
    x = ideal.euler(_with_gains(s, k0=k0_m_h_dt / (m_h * s.run.dt)), steps=40)
    dist = np.linalg.norm(x[:, 0] - s.source, axis=-1)
    assert (dist[-1] < 0.5 * dist[0]) == converges, dist[[0, -1]]


def test_a_scenario_reads_back_as_the_run_writes_it(field1_doc):
    from common.scenario import as_run_reads_it

    for path in sorted(SCENARIOS.glob("*.toml")):
        s = load_scenario(path)
        again = as_run_reads_it(s)
        assert again.resolved() == s.resolved() and again.path == s.path


def _counting_parses(monkeypatch) -> list[str]:
    """The name of each scenario parsed from now on (``parse_scenario`` counted where the
    functions that change a scenario look it up)."""
    import common.scenario as scenario_module

    calls, real = [], scenario_module.parse_scenario

    def counted(data, path="<scenario>"):
        calls.append(str(path))
        return real(data, path)

    monkeypatch.setattr(scenario_module, "parse_scenario", counted)
    return calls


@pytest.mark.parametrize("overrides,parses", [
    ({}, 1),
    ({"run.duration": 30.0, "run.clock": "wall", "run.time_scale": 10.0, "network.gradient": "leader"}, 1),
    ({"faults.links": [{"from": "*", "to": "*", "loss": 0.3}]}, 2),  # the parse fills in the row's defaults
])
def test_the_run_form_is_parsed_once_and_is_what_the_runs_file_reads_back_as(monkeypatch, overrides, parses):
    from common.scenario import as_run_reads_it

    user_file = SCENARIOS / "paper-field1.toml"
    user = load_scenario(user_file)
    calls = _counting_parses(monkeypatch)
    run = as_run_reads_it(user, overrides)
    assert len(calls) == parses and all(c.startswith(str(user_file)) for c in calls), calls
    read = parse_scenario(tomllib.loads(to_toml(run.resolved())), "scenario.toml")  # as a run's process
    assert to_toml(read.raw) == to_toml(run.raw) and read.resolved() == run.resolved()
    for name in ("source_declared", "orientation", "mirrored", "faults", "run"):
        assert getattr(read, name) == getattr(run, name), name
    assert np.array_equal(read.formation_as_given, run.formation_as_given)
    calls.clear()
    # already as a run reads it: returned as it is, with an override that changes nothing too
    assert as_run_reads_it(run) is run and as_run_reads_it(run, {"run.seed": run.run.seed}) is run
    assert as_run_reads_it(read) is read and not calls


def test_an_override_that_breaks_the_run_form_names_the_users_file_and_the_override():
    from common.scenario import as_run_reads_it

    user = load_scenario(SCENARIOS / "paper-field1.toml")
    with pytest.raises(ScenarioError, match=r"paper-field1.toml \(with run.duration = 2000000000.0\): run.duration: "):
        as_run_reads_it(user, {"run.duration": 2e9})


def test_an_integer_longer_than_python_converts_is_a_scenario_error(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text('name = "x"\nn = ' + "9" * 4400 + "\n")  # beyond sys.get_int_max_str_digits(): a ValueError
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(path)


def test_compensation_is_none_or_predict(tmp_path, field1_doc):
    from common.scenario import parse_scenario

    assert parse_scenario(field1_doc, "f.toml").compensation == "none"
    doc = {**field1_doc, "network": {"compensation": "predict"}}
    assert parse_scenario(doc, "f.toml").compensation == "predict"
    with pytest.raises(Exception, match=r"f.toml: network.compensation: expected one of 'none', 'predict'"):
        parse_scenario({**field1_doc, "network": {"compensation": "smith"}}, "f.toml")
