"""The ``triseek`` command: a few runs as a user runs it (real processes, JSON out), and its
exit codes and messages through ``deploy.cli.main(argv)`` in this process."""

import json
import os
import subprocess

import pytest

from tests.conftest import ROOT, triseek_main


def _run(cmd, *args):
    proc = subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def _main(capsys, *args) -> str:
    """``triseek ARGS`` in this process: its stdout, with exit code 0 asserted."""
    code, out, err = triseek_main(capsys, *args)
    assert code == 0, err
    return out


def test_ideal_json_and_plot(triseek_cmd, tmp_path):
    png = tmp_path / "ideal.png"
    out = json.loads(_run(triseek_cmd, "ideal", "paper-field1", "--json", "--plot", str(png)))
    assert out["scenario"] == "paper-field1" and out["duration_s"] == 500.0
    assert 0 < out["steady_state_error_m"] <= out["final_error_m"] < 1.0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_ideal_batch_json(capsys):
    out = json.loads(_main(capsys, "ideal", "--batch", "64", "--seed", "5", "--duration", "400", "--json"))
    assert out["runs"] == 64 and out["seed"] == 5
    fe = out["final_error_m"]
    assert fe["min"] <= fe["median"] <= fe["max"] < 1.0
    assert out["time_to_1m_s"]["never"] == 0 and out["wall_s"] > 0


def test_bound_json_keys(triseek_cmd):
    out = json.loads(_run(triseek_cmd, "bound", "paper-field1", "--gh", "0.01", "--json"))
    assert set(out) >= {"feasible", "lambda", "constants", "alpha1", "alpha2_star", "sigma_min_over_gamma1",
                        "tau_over_gamma1", "gamma2_over_gamma1", "bound_m", "certificate", "max_feasible_gh",
                        "solver", "status", "reason"}
    assert set(out["constants"]) >= {"M_H", "L_H", "G_H", "region"}
    assert out["feasible"] and 2.4 < out["bound_m"] < 2.7


@pytest.mark.parametrize("args", [["--lambda", "0"], ["--lambda", "0.01", "--best-lambda"], ["--gh", "x"]])
def test_bad_arguments_exit_2(capsys, args):
    code, _out, err = triseek_main(capsys, "bound", *args)
    assert code == 2 and err.strip()


@pytest.mark.parametrize("snaplen", ["0", "65536", "1.5"])
def test_a_capture_snaplen_outside_a_packet_is_a_usage_error(capsys, tmp_path, snaplen):
    code, _out, err = triseek_main(capsys, "run", "--pcap-snaplen", snaplen, "--out", str(tmp_path / "r"))
    assert code == 2 and "--pcap-snaplen" in err and not (tmp_path / "r").exists(), err


@pytest.mark.parametrize("args", [
    ["--batch", "5", "--dt", "1", "--duration", "0.4"],
    ["--batch", "5", "--seed", "-1"],
])
def test_bad_batch_arguments_exit_2(capsys, args):
    code, _out, err = triseek_main(capsys, "ideal", *args)
    assert code == 2 and err.strip()


def test_as_given_orientation_that_breaks_assumption2(capsys, tmp_path, field1_doc):
    """r2* on the other side of x0x1 than x2(0): R(t) must pass through singular."""
    from tests.test_scenario import _dump

    field1_doc["formation"]["orientation"] = "as_given"
    field1_doc["formation"]["r2"] = [0.2, -0.3464101615137755]
    path = tmp_path / "flip.toml"
    path.write_text(_dump(field1_doc))
    code, _out, err = triseek_main(capsys, "ideal", str(path))
    assert code == 2 and "singular" in err and "as_given" in err


def test_lemma1_bound_is_null_without_assumption2(tmp_path, field1_doc):
    from common import ideal
    from common.scenario import parse_scenario

    field1_doc["formation"]["orientation"] = "as_given"
    field1_doc["formation"]["r1"] = [0.0, 0.4]          # not along r1(0) = (1, 0)
    field1_doc["formation"]["r2"] = [-0.3464101615137755, 0.2]
    s = parse_scenario(field1_doc, "x.toml")
    assert not s.assumption2_holds
    rep = ideal.report(s, ideal.simulate(s, duration=20.0), ideal.steady_state(s))
    assert rep["lemma1_lower_bound"] is None


def test_text_output_never_prints_python_none(capsys):
    # 20 s: never within 0.3 m of the source, so time_to_within has an absent value
    out = _main(capsys, "ideal", "paper-field1", "--duration", "20")
    assert "None" not in out and "0.3=-" in out, out


def test_run_ids_are_unique_per_process_in_the_same_second():
    import sys

    code = "from deploy.run.launcher import run_id_for; print(run_id_for('paper-field1'))"
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for _ in range(2)]
    try:
        ids = [p.communicate(timeout=60)[0].strip() for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert len(set(ids)) == 2 and all(i.startswith("paper-field1-") for i in ids), ids


def test_run_refuses_a_folder_that_holds_a_trace(triseek_cmd, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "trace.mcap").write_bytes(b"another run's trace")
    proc = subprocess.run(triseek_cmd + ["run", "--out", str(out), "--duration", "1"], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "already there" in proc.stderr and (out / "trace.mcap").read_bytes() == b"another run's trace"
    assert not (out / "processes.json").exists()  # nothing was started


def _strict(text):
    def refuse(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_bound_text_and_json(capsys):
    """The text output once raised on a numpy float64 (`value == []`); JSON is strict."""
    out = _main(capsys, "bound", "paper-field1", "--gh", "0.01")
    assert "bound_m" in out and "alpha2_star" in out
    rep = _strict(_main(capsys, "bound", "paper-field1", "--json"))
    assert rep["bound_m"] is None and rep["reason"]


def _one_error_line(proc, path):
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return _named(lines[0], path)


def _named(line, path):
    assert str(path) in line and "runs/" not in line.replace(str(path), ""), line
    return line


def _tree(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_run_refuses_before_it_writes_anything(triseek_cmd, tmp_path, field1_doc):
    """A bad name, and a value made invalid by an override: exit 2 naming the user's file (not the
    run folder's scenario.toml), and nothing written, in the run folder or outside runs/."""
    from tests.test_scenario import _dump

    cwd = tmp_path / "a" / "b" / "c"
    cwd.mkdir(parents=True)
    (tmp_path / "bad-name.toml").write_text(_dump({**field1_doc, "name": "../../../x"}))
    (tmp_path / "ok.toml").write_text(_dump(field1_doc))
    before = _tree(tmp_path)
    proc = subprocess.run(triseek_cmd + ["run", str(tmp_path / "bad-name.toml")], capture_output=True, text=True,
                          timeout=120, cwd=cwd, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "name" in _one_error_line(proc, tmp_path / "bad-name.toml")
    for args, key in ((["--duration", "1e12"], "run.duration"), (["--duration", "0.01"], "run.dt"),
                      (["--time-scale", "1e-9", "--clock", "wall"], "run.time_scale")):
        proc = subprocess.run(triseek_cmd + ["run", str(tmp_path / "ok.toml"), *args], capture_output=True, text=True,
                              timeout=120, cwd=cwd, env={**os.environ, "PYTHONPATH": str(ROOT)})
        line = _one_error_line(proc, tmp_path / "ok.toml")
        assert f": {key}: " in line and "(with " in line, line
    assert _tree(tmp_path) == before


def test_what_a_run_refuses_is_refused_before_anything_is_made(tmp_path):
    """One list (deploy.run.launcher.refusals), checked by prepare before the run's folder exists;
    a run it lets through is written once, as its processes read it."""
    from common.scenario import ScenarioError, load_scenario, parse_scenario, to_toml
    from deploy.catalog import load
    from deploy.run.launcher import RunRefused, prepare, refusals

    lossy = load("packet-lossy")  # packet emulation, link faults
    out = tmp_path / "run"
    for overrides, kwargs, words in (
            ({}, {"layout": "router"}, "packet-level link faults need the peer layout"),
            ({"network.transport": "udp"}, {"auth": "password"}, "over UDP a run's processes prove their roles"),
            ({}, {"auth": "password"}, "it needs --layout router")):
        with pytest.raises(RunRefused, match=words):
            prepare(lossy, out, overrides, **kwargs)
        assert not out.exists()
    udp = lossy.raw | {"network": {"emulation": "packet", "transport": "udp"}}
    assert refusals(parse_scenario(udp), "peer", False, "tls") is None  # --insecure accepts it
    quic = parse_scenario(lossy.raw | {"network": {"emulation": "packet", "transport": "quic"}})
    assert refusals(quic, "peer", True, "tls") is None
    assert "QUIC is TLS 1.3" in refusals(quic, "peer", False, "tls")  # no plain QUIC
    assert "prove their roles by certificates" in refusals(quic, "peer", True, "password")
    assert refusals(parse_scenario(udp), "peer", True, "tls") is None  # secured: QUIC's datagrams
    with pytest.raises(ScenarioError, match='"udp" and "quic" need emulation = "packet"'):
        parse_scenario(load("paper-field1").raw | {"network": {"transport": "quic"}})
    assert refusals(load("paper-field1"), "router", True, "password") is None
    sc, path = prepare(lossy, out, {"run.duration": 30.0}, layout="peer")
    assert path == out / "scenario.toml" and sc.path == str(path) and sc.run.duration == 30.0
    again = load_scenario(path)
    assert again.resolved() == sc.resolved() and to_toml(again.raw) == to_toml(sc.raw) and again.path == sc.path


def test_run_refuses_a_password_mesh_before_it_makes_the_run_folder(triseek_cmd, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(triseek_cmd + ["run", "--auth", "password", "--out", str(out), "--duration", "1"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "--layout router" in proc.stderr and not out.exists()


def test_a_run_folder_is_one_plain_path_component():
    from deploy.cli import UsageError
    from deploy.cli.run import _run_folder

    assert str(_run_folder("paper-field1-20261215T181922-12949")) == "runs/paper-field1-20261215T181922-12949"
    for run_id in ("..", ".", ".x", "-x", "a/b", ""):
        with pytest.raises(UsageError):
            _run_folder(run_id)


def test_the_batch_step_is_checked_against_rk4(capsys, tmp_path, field1_doc):
    from tests.test_scenario import _dump

    field1_doc["gains"]["k1"] = 10.0  # k1 dt = 1 at the file's dt: valid
    path = tmp_path / "stiff.toml"
    path.write_text(_dump(field1_doc))
    code, _out, err = triseek_main(capsys, "ideal", str(path), "--batch", "4", "--duration", "5", "--dt", "0.3")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    line = _named(err.strip(), path)
    assert "(with --duration 5, --dt 0.3): gains.k1: expected k1 dt <= 2.785" in line, line
    assert _strict(_main(capsys, "ideal", str(path), "--batch", "4", "--duration", "5", "--dt", "0.2",
                        "--json"))["runs"] == 4


def test_an_ideal_past_its_time_limit_is_one_line(monkeypatch, capsys):
    from common import ideal
    from deploy.cli import main

    monkeypatch.setattr(ideal, "TIME_LIMIT_S", 0.01)  # 1e5 s of DOP853 take ~1e4 evaluations of the law
    assert main(["ideal", "paper-field1", "--duration", "1e5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "paper-field1.toml (with --duration 100000): run.duration: " in err[0], err
    assert "within 0.01 s of wall time" in err[0]


def test_bound_with_delay_and_margin(capsys):
    def run(*args):
        return triseek_main(capsys, "bound", "paper-field1", "--disc-radius", "20", "--json", *args)

    code, out, _ = run("--delay", "0.05", "--compensation", "predict", "--estimator", "aligned")
    r = json.loads(out)
    assert code == 0 and r["compensation"] == "predict" and r["estimator"] == "aligned"
    # Theorem 1 with the 2-norm remainder (the delay-aware bound's epsilon at no delay), and the paper's
    assert r["theorem1_l2_bound_m"] < r["bound_m"] < 10 * r["theorem1_l2_bound_m"]
    assert r["theorem1_l2_bound_m"] < r["theorem1_bound_m"]
    code, out, _ = run("--delay-margin")
    m = json.loads(out)
    assert code == 0 and m["delay_margin_s"] > 0 and m["at_margin"]["bound_m"] is not None
    code, out, err = run("--delay", "-1")
    assert code == 2 and "--delay -1" in err


def test_bound_check_of_a_sweep_and_its_plot(capsys, tmp_path):
    results = ROOT / "deploy" / "sweeps" / "delay-compensation-results" / "results.json"
    code, out, err = triseek_main(capsys, "bound", "paper-field1", "--disc-radius", "20", "--check", str(results),
                                  "--plot", str(tmp_path / "b.png"), "--json")
    r = json.loads(out)
    assert code == 0 and r["outside"] == [] and r["a_priori"]["covered"] > 0, err
    assert (tmp_path / "b.png").stat().st_size > 10_000
    code, _out, err = triseek_main(capsys, "bound", "paper-field1", "--check", str(tmp_path / "none.json"))
    assert code == 2 and "none.json" in err
