"""Scenario validation: every bad file names the file and the key; the CLI exits 2, no traceback."""

import copy
import subprocess
import tomllib

import numpy as np
import pytest

from common.scenario import ScenarioError, load_scenario, parse_scenario, to_toml
from tests.conftest import SCENARIOS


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


def test_cli_exits_2_with_one_line_naming_file_and_key(tmp_path, field1_doc, triseek_cmd):
    doc = copy.deepcopy(field1_doc)
    doc["gains"]["k1"] = -0.05
    path = tmp_path / "broken.toml"
    path.write_text(_dump(doc))
    for sub in ("ideal", "bound"):
        proc = subprocess.run(triseek_cmd + [sub, str(path)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr
        assert str(path) in lines[0] and "gains.k1" in lines[0] and "positive" in lines[0]


def test_cli_reports_invalid_toml_and_missing_files(tmp_path, triseek_cmd):
    bad = tmp_path / "syntax.toml"
    bad.write_text("name = \n")
    proc = subprocess.run(triseek_cmd + ["ideal", str(bad)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not valid TOML" in proc.stderr and str(bad) in proc.stderr
    proc = subprocess.run(triseek_cmd + ["ideal", "no-such-scenario"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "paper-field1" in proc.stderr and "Traceback" not in proc.stderr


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
