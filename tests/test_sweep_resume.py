"""`triseek sweep`'s bounds and resumption: caps refused in one line before any work, rows
appended as points end, an interrupted or killed sweep resumed to the rows of one never
interrupted."""

import json
import os
import signal
import subprocess
import time

import pytest

from deploy.cli import main
from deploy.study import sweepfile
from deploy.study.journal import ROWS_FILE
from deploy.study.sweep import (JOBS_PER_CORE, MAX_POINTS, ResumeError, SweepInterrupted, check_jobs, load_sweep,
                                run_point, run_sweep, sweep_tasks)
from tests.conftest import ROOT

SMALL = """name = "rs"
base = "paper-field1"
seeds = [1, 2]
estimators = ["latest", "aligned"]
traces = {traces}
[grid]
delay = [0.0, 3.0]
loss = [0.5]
[links]
jitter_fraction = 0.1
[run]
duration = {duration}
"""


def _sweep_file(tmp_path, duration=10.0, traces=False):
    path = tmp_path / "rs.toml"
    path.write_text(SMALL.format(duration=duration, traces=str(traces).lower()))
    return path


def _rows(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def _last_line(text):
    return text.strip().splitlines()[-1]


def test_jobs_above_the_cap_are_refused_in_one_line(tmp_path, capsys):
    cap = JOBS_PER_CORE * (os.cpu_count() or 1)
    check_jobs(cap)
    assert main(["sweep", str(_sweep_file(tmp_path)), "--jobs", str(cap + 1), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"triseek: --jobs {cap + 1}: at most {cap} ") and "per core" in err
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="at most"):
        run_sweep(load_sweep(_sweep_file(tmp_path)), jobs=cap + 1, out=tmp_path / "o")


def test_a_million_points_are_refused_at_once_without_building_them(tmp_path, capsys, monkeypatch):
    delays = ",".join(f"{i * 0.01:.2f}" for i in range(1000))
    losses = ",".join(f"{i / 1000:.3f}" for i in range(1000))
    path = tmp_path / "big.toml"
    path.write_text(f'name = "big"\nbase = "paper-field1"\n[grid]\ndelay = [{delays}]\nloss = [{losses}]\n')
    assert path.stat().st_size < 13_000

    def no_points(_self):
        raise AssertionError("points built")

    monkeypatch.setattr(sweepfile.Sweep, "points", no_points)
    t0 = time.perf_counter()
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < 0.5
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"triseek: {path}: grid: 1000000 points (1000 delay x 1000 loss")
    assert f"limit of {MAX_POINTS}" in err and "--force" in err and not (tmp_path / "o").exists()


def test_force_lifts_the_point_limit(tmp_path, capsys, monkeypatch):
    side = 101  # 101 x 101 > MAX_POINTS
    assert side * side > MAX_POINTS
    path = tmp_path / "over.toml"
    path.write_text('name = "over"\nbase = "paper-field1"\n[grid]\n'
                    f'delay = [{", ".join(str(float(i)) for i in range(side))}]\n'
                    f'loss = [{", ".join(f"{i / side:.4f}" for i in range(side))}]\n')
    with pytest.raises(sweepfile.ScenarioError, match="more than the limit"):
        load_sweep(path)
    assert len(load_sweep(path, max_points=None).points()) == side * side
    seen = {}

    def fake_run_sweep(sweep, **kw):  # the CLI's part only: the points are not run
        seen["points"] = len(sweep.points())
        raise SweepInterrupted(7, seen["points"], tmp_path / "o" / ROWS_FILE)

    monkeypatch.setattr("deploy.study.sweep.run_sweep", fake_run_sweep)
    assert main(["sweep", str(path), "--force", "--out", str(tmp_path / "o")]) == 130
    assert seen["points"] == side * side
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and line.startswith(f"triseek: sweep interrupted: 7 of {side * side} points done")
    assert "resumes" in line


def test_an_interrupted_sweep_resumes_to_the_rows_of_an_uninterrupted_one(tmp_path):
    sweep = load_sweep(_sweep_file(tmp_path))
    whole = run_sweep(sweep, out=tmp_path / "whole", plots=False)
    out = tmp_path / "cut"

    def stop_after_three(done, total, elapsed, row):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as stop:
        run_sweep(sweep, out=out, progress=stop_after_three, plots=False)
    assert (stop.value.done, stop.value.total, stop.value.rows) == (3, 8, out / ROWS_FILE)
    assert not (out / "results.json").exists()
    lines = (out / ROWS_FILE).read_text().splitlines()
    assert len(lines) == 1 + 3 and json.loads(lines[0])["points"] == 8
    with (out / ROWS_FILE).open("a") as f:  # a kill in the middle of a row: that point runs again
        f.write('{"key": "[0.0, 0.5')
    said = []
    again = run_sweep(sweep, out=out, log=said.append, plots=False)
    assert said == [f"resuming {out}: 3 of 8 points done, 5 to run"]
    assert again["resumed"] == 3 and "resumed" not in whole
    assert _rows(again["results"]) == _rows(whole["results"])
    assert again["results"][:3] == [json.loads(l)["row"] for l in lines[1:]]  # kept as written, wall_s too
    assert len((out / ROWS_FILE).read_text().splitlines()) == 1 + 8
    skip = {"wall_s", "simulated_s_per_wall_s", "out", "results", "resumed", "plots"}
    a, b = (json.loads((d / "results.json").read_text()) for d in (tmp_path / "whole", out))
    assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}
    assert (out / "cells.csv").read_text() == (tmp_path / "whole" / "cells.csv").read_text()
    assert [l.rsplit(",", 1)[0] for l in (out / "results.csv").read_text().splitlines()] == \
        [l.rsplit(",", 1)[0] for l in (tmp_path / "whole" / "results.csv").read_text().splitlines()]
    # everything done: nothing runs again, the same rows
    assert run_sweep(sweep, out=out, plots=False)["results"] == again["results"]


def test_parallel_workers_stop_on_ctrl_c_and_a_killed_points_leftovers_are_removed(tmp_path):
    sweep = load_sweep(_sweep_file(tmp_path, traces=True))
    (tmp_path / "ref").mkdir()
    _points, tasks, _refs = sweep_tasks(sweep, tmp_path / "ref")
    reference = _rows(run_point(t) for t in tasks)
    out = tmp_path / "cut"
    interrupted = []

    def stop_at_once(done, total, elapsed, row):
        if not interrupted:  # one Ctrl-C, at the first row
            interrupted.append(done)
            raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as stop:
        run_sweep(sweep, jobs=2, out=out, progress=stop_at_once, plots=False)
    done = stop.value.done
    assert 1 <= done < 8  # the first row, and the points running then: never a queued one after them
    assert len((out / ROWS_FILE).read_text().splitlines()) == 1 + done
    names = [t[0]["name"] for t in tasks]
    # what a point killed mid-run leaves: a trace of its own, a Zenoh run folder with one
    pending = [n for n in names if not (out / "traces" / f"{n}.mcap").exists()]
    assert pending
    (out / "traces" / f"{pending[0]}.mcap").write_bytes(b"\x89MCAP0\r\n")
    (out / "runs" / pending[0]).mkdir(parents=True)
    (out / "runs" / pending[0] / "trace.mcap").write_bytes(b"\x89MCAP0\r\n")
    said = []
    again = run_sweep(sweep, out=out, log=said.append, plots=False)
    assert said[1] == f"removed what 2 unfinished points' runs left in {out} (run folders, traces)"
    assert not (out / "runs" / pending[0]).exists()
    assert _rows(again["results"]) == reference and all(r["status"] == "ok" for r in again["results"])
    assert all((out / "traces" / f"{n}.mcap").stat().st_size > 1000 for n in names)


def test_a_folder_it_cannot_resume_is_refused_in_one_line(tmp_path, capsys):
    path = _sweep_file(tmp_path)
    out = tmp_path / "o"
    run_sweep(load_sweep(path), out=out, plots=False)
    # another setup's rows: refused, nothing run; --fresh starts over
    other = _sweep_file(tmp_path, duration=12.0)
    assert main(["sweep", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another sweep setup" in err and "--fresh" in err
    assert main(["sweep", str(other), "--out", str(out), "--fresh", "--json", "--no-plots"]) == 0
    fresh = json.loads(capsys.readouterr().out)
    assert "resumed" not in fresh and fresh["duration_s"] == 12.0
    # leftovers of the sweep's points but no rows file (not a resumable sweep's folder): refused
    (out / ROWS_FILE).unlink()
    name = sweep_tasks(load_sweep(other), out)[1][0][0]["name"]
    (out / "runs" / name).mkdir(parents=True)
    with pytest.raises(ResumeError, match="no results.jsonl"):
        run_sweep(load_sweep(other), out=out, plots=False)
    assert (out / "runs" / name).exists()
    # a damaged rows file: refused, naming the line
    (out / ROWS_FILE).write_text(json.dumps({"format": "nope"}) + "\n")
    with pytest.raises(ResumeError, match="not a sweep's rows file"):
        run_sweep(load_sweep(other), out=out, plots=False)


def test_ctrl_c_on_a_real_sweep_exits_130_with_one_line_then_it_resumes(tmp_path, triseek_cmd):
    """A terminal's Ctrl-C reaches the whole process group: the sweep and its workers."""
    path = _sweep_file(tmp_path, duration=30.0)
    out = tmp_path / "o"
    proc = subprocess.Popen(triseek_cmd + ["sweep", str(path), "--jobs", "2", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stderr.readline()  # the first point is done
        os.killpg(proc.pid, signal.SIGINT)
        err = proc.stderr.read()
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    line = _last_line(err)
    assert line.startswith("triseek: sweep interrupted: ") and f"{out / ROWS_FILE}" in line and "resumes" in line
    assert "Traceback" not in err
    done = int(line.split("interrupted: ")[1].split(" of ")[0])
    assert len((out / ROWS_FILE).read_text().splitlines()) == 1 + done
    sweep = load_sweep(path)
    resumed = run_sweep(sweep, out=out, plots=False)
    assert resumed.get("resumed") == done
    assert _rows(resumed["results"]) == _rows(run_point(t) for t in sweep_tasks(sweep, tmp_path / "ref")[1])
