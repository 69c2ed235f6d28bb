"""`triseek sweep`: the sweep file's validation, and a small grid end to end through the CLI."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from common.scenario import ScenarioError
from common.scenario import parse_scenario
from deploy.study.sweep import load_sweep
from tests.conftest import ROOT, TRISEEK, triseek_main
from tests.reference import differing, faulted_floats

def _write(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


GOOD = """name = "small"
base = "paper-field1"
seeds = [1, 2]
estimators = ["latest", "aligned"]
[grid]
delay = [0.0, 3.0]
loss = [0.5]
[links]
jitter_fraction = 0.1
[run]
duration = 30.0
"""


def test_the_shipped_sweep_loads_and_has_the_issue_grid():
    sweep = load_sweep(ROOT / "deploy" / "sweeps" / "delay-loss.toml")
    assert len(sweep.delays) == 5 and len(sweep.losses) == 5 and len(sweep.seeds) == 3
    assert max(sweep.delays) >= 10 and max(sweep.losses) == 0.9 and len(sweep.points()) == 150


@pytest.mark.parametrize("change,key", [
    (("name = \"small\"", "name = \"my sweep\""), "name"),
    (("loss = [0.5]", "loss = [1.5]"), "grid.loss"),
    (("delay = [0.0, 3.0]", "delay = [-1.0]"), "grid.delay"),
    (("estimators = [\"latest\", \"aligned\"]", "estimators = [\"newest\"]"), "estimators"),
    (("jitter_fraction = 0.1", "jitter = 0.1"), "links.jitter"),
    (("[run]", "[run]\nspeed = 2"), "run"),
    (("base = \"paper-field1\"", "base = \"nowhere\""), "nowhere"),
])
def test_bad_sweep_files_name_the_key(tmp_path, capfd, change, key):
    path = _write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ScenarioError) as err:
        load_sweep(path)
    assert key in str(err.value)
    # the command, in this process (a refusal that failed would run the 30 s sweep here: bounded)
    code, _out, stderr = triseek_main(capfd, "sweep", str(path), "--out", str(tmp_path / "out"))
    assert code == 2 and stderr.startswith("triseek: ") and key in stderr and len(stderr.splitlines()) == 1


def test_a_small_sweep_end_to_end(tmp_path, capsys):
    path = _write(tmp_path, GOOD)
    out_dir = tmp_path / "out"
    out = subprocess.run(TRISEEK + ["sweep", str(path), "--jobs", "2", "--json", "--out", str(out_dir)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["runs"] == 8 and len(summary["results"]) == 8
    assert "ETA" in out.stderr and "8/8" in out.stderr  # the progress line
    rows = [(r["estimator"], r["delay"], r["loss"], r["seed"]) for r in summary["results"]]
    assert rows == sorted(rows, key=lambda r: (["latest", "aligned"].index(r[0]), r[1], r[2], r[3]))
    by = {(r["estimator"], r["delay"], r["seed"]): r for r in summary["results"]}
    # every run ran to its end and moved the leader (it starts 141 m from the source)
    assert all(r["final_error_m"] < 140 and r["status"] == "ok" for r in summary["results"])
    # the seeds change the losses, hence the runs
    assert by[("latest", 3.0, 1)]["final_error_m"] != by[("latest", 3.0, 2)]["final_error_m"]
    for name in ("results.csv", "results.json", "cells.csv", "final_error.png", "time_to_1m.png",
                 "peak_gradient_error.png", "final_error_bands.png"):
        assert (out_dir / name).stat().st_size > 500, name
    header = (out_dir / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["delay", "loss", "estimator", "seed", "final_error_m", "time_to_1m_s"]
    # the same sweep again: identical numbers (in-process runs repeat exactly); without plots, no picture
    code, again, err = triseek_main(capsys, "sweep", str(path), "--json", "--no-plots", "--out", str(tmp_path / "again"))
    assert code == 0, err
    redone = json.loads(again)
    assert [r["final_error_m"] for r in redone["results"]] == [r["final_error_m"] for r in summary["results"]]
    assert redone["plots"] == [] and not list((tmp_path / "again").glob("*.png")) and len(summary["plots"]) >= 4
    assert (tmp_path / "again" / "cells.csv").read_text() == (out_dir / "cells.csv").read_text()
    # once more with plots: the kept rows, nothing run, every figure drawn; then without: none left
    code, text, err = triseek_main(capsys, "sweep", str(path), "--json", "--out", str(tmp_path / "again"))
    drawn = json.loads(text)
    assert code == 0 and drawn["resumed"] == 8 and drawn["results"] == redone["results"], err
    assert sorted(Path(p).name for p in drawn["plots"]) == sorted(Path(p).name for p in summary["plots"])
    assert all(Path(p).is_file() for p in drawn["plots"])
    assert triseek_main(capsys, "sweep", str(path), "--json", "--no-plots", "--out", str(tmp_path / "again"))[0] == 0
    assert not list((tmp_path / "again").glob("*.png"))
    # two sweeps of the same grid side by side; another grid is refused
    code, _, err = triseek_main(capsys, "compare", f"a={out_dir / 'results.json'}", f"b={tmp_path / 'again' / 'results.json'}",
                                "--out", str(tmp_path / "cmp"))
    assert code == 0, err
    lines = (tmp_path / "cmp" / "comparison.csv").read_text().splitlines()
    assert len(lines) == 1 + 16 and (tmp_path / "cmp" / "comparison.png").stat().st_size > 500
    other = json.loads((out_dir / "results.json").read_text())
    other["results"] = other["results"][:3]
    (tmp_path / "other.json").write_text(json.dumps(other))
    code, _, err = triseek_main(capsys, "compare", f"a={out_dir / 'results.json'}", f"b={tmp_path / 'other.json'}",
                                "--out", str(tmp_path / "cmp2"))
    assert code == 2 and "same grid" in err and err.count("\n") == 1, err


AXES = """name = "axes"
base = "paper-field1"
seeds = [1, 2]
[grid]
delay = [0.0, 3.0]
"network.min_sine" = [0.0, 0.3]
[grid.gains]
k1 = [0.05, 0.1]
[links]
jitter_fraction = 0.1
[run]
duration = 30.0
"""


def test_any_scenario_key_is_an_axis(tmp_path):
    sweep = load_sweep(_write(tmp_path, AXES))
    assert sweep.columns == ("loss", "delay", "network.min_sine", "gains.k1", "estimator")
    points = sweep.points()
    assert len(points) == 2 * 2 * 2 * 2 and len({json.dumps(p) for p in points}) == len(points)
    assert all(list(p) == [*sweep.columns, "seed"] for p in points)
    names = [sweep.scenario_doc(p, "inproc")["name"] for p in points]
    assert len(set(names)) == len(names)
    for p in points:  # each point's scenario has its values, and parses
        sc = parse_scenario(sweep.scenario_doc(p, "inproc"))
        assert (sc.min_sine, sc.gains.k1, sc.run.seed) == (p["network.min_sine"], p["gains.k1"], p["seed"])
        assert sc.faults.empty == (p["delay"] == 0.0)
    # the same axes as quoted keys, a nested table or an unquoted dotted key: the same points
    other = AXES.replace('"network.min_sine" = [0.0, 0.3]\n[grid.gains]\nk1', 'network.min_sine = [0.0, 0.3]\n"gains.k1"')
    assert load_sweep(_write(tmp_path, other)).points() == points
    # the estimator as a grid axis is the same as the top-level list
    est = load_sweep(_write(tmp_path, GOOD.replace('estimators = ["latest", "aligned"]\n', "")
                            .replace("loss = [0.5]", 'loss = [0.5]\n"network.estimator" = ["latest", "aligned"]')))
    old = load_sweep(_write(tmp_path, GOOD))
    assert est.columns == old.columns and sorted(map(json.dumps, est.points())) == sorted(map(json.dumps, old.points()))


def test_a_formation_axis_is_oriented_as_the_file_says(tmp_path):
    sweep = load_sweep(_write(tmp_path, GOOD.replace("loss = [0.5]", 'loss = [0.5]\n"formation.r1" = [[0.4, 0.0], [0.0, 0.4]]')))
    base = sweep.base
    for p in sweep.points():
        sc = parse_scenario(sweep.scenario_doc(p, "inproc"))
        assert sc.orientation == base.orientation and sc.formation_as_given[0].tolist() == p["formation.r1"]
        if p["formation.r1"] == base.formation_as_given[0].tolist():
            assert sc.formation.tolist() == base.formation.tolist()


def test_the_scale_axis_scales_the_formation_and_the_followers_start_together(tmp_path):
    """``formation.scale``: the formation's rows as written and each follower's start offset from
    the leader, times the factor -- the shape, the orientation and the start in formation kept."""
    sweep = load_sweep(_write(tmp_path, GOOD.replace("loss = [0.5]", 'loss = [0.5]\n"formation.scale" = [1.0, 2.5]')))
    base, seen = sweep.base, set()
    for p in sweep.points():
        sc = parse_scenario(sweep.scenario_doc(p, "inproc"))
        s = p["formation.scale"]
        seen.add(s)
        assert np.array_equal(sc.formation_as_given, s * base.formation_as_given), (s, sc.formation_as_given)
        assert np.allclose(sc.initial[1:] - sc.initial[0], s * (base.initial[1:] - base.initial[0]), atol=1e-12)
        assert np.array_equal(sc.initial[0], base.initial[0]) and sc.orientation == base.orientation
        assert np.allclose(sc.formation, s * base.formation, atol=1e-12)  # oriented as the base was
        assert f"scale_{s:g}" in sc.name
    assert seen == {1.0, 2.5}


@pytest.mark.parametrize("grid,key", [
    ('"formation.scale" = [0.0]', "grid.formation.scale"),
    ('"formation.scale" = ["big"]', "grid.formation.scale"),
    ('"formation.scale" = [2.0]\n"initial.x1" = [[1.0, 1.0]]', "grid.formation.scale"),
    ('"formation.scale" = [2.0]\n"initial.x0" = [[50.0, 50.0]]', "grid.formation.scale"),
    ('"gains.k1" = [0.05, -1.0]', "grid.gains.k1"),
    ('"network.min_sine" = [1.5]', "grid.network.min_sine"),
    ('"network.nope" = [1]', "grid.network.nope"),
    ('"gains.k1" = 0.05', "grid.gains.k1"),
    ('"gains.k1" = [0.05, 0.05]', "grid.gains.k1"),
    ('"run.seed" = [1, 2]', "grid.run.seed"),
    ('"faults.links" = [[]]', "grid.faults.links"),
    ('speed = [1]', "grid.speed"),
    ('"network.estimator" = ["latest"]', "estimators"),  # given twice
    ('"formation.r1" = [0.4, 0.0]', "grid.formation.r1"),  # one r1 written as two values
])
def test_a_bad_axis_names_the_file_and_the_grid_key(tmp_path, grid, key):
    path = _write(tmp_path, GOOD.replace("loss = [0.5]", "loss = [0.5]\n" + grid))
    with pytest.raises(ScenarioError) as err:
        load_sweep(path)
    assert str(err.value).startswith(f"{path}: {key}: "), str(err.value)


@pytest.mark.parametrize("name", ["delay-loss", "delay-loss-gated"])
def test_the_shipped_sweeps_give_their_committed_rows(tmp_path, name):
    """The committed results are the reference: the same points give the same rows -- bit for bit
    where this machine's arithmetic is the one that wrote them, else as tests/reference.py says."""
    from deploy.study.sweep import run_point, sweep_tasks

    sweep = load_sweep(ROOT / "deploy" / "sweeps" / f"{name}.toml")
    doc = json.loads((ROOT / "deploy" / "sweeps" / f"{name}-results" / "results.json").read_text())
    committed = doc["results"]
    points, tasks, _refs = sweep_tasks(sweep, tmp_path)
    assert [{k: r[k] for k in ("delay", "loss", "estimator", "seed")} for r in committed] == points
    chosen = (0, 61, len(points) - 1)  # no faults; delay 20 s, no loss; delay 20 s, loss 0.9
    assert [(points[n]["delay"], points[n]["loss"]) for n in chosen] == [(0.0, 0.0), (20.0, 0.0), (20.0, 0.9)]
    rows = {n: run_point(tasks[n]) for n in chosen}
    rule = faulted_floats(doc, rows[0], committed[0])
    for n in chosen:
        # every column the committed rows have (later versions add columns, never change one)
        floats = rule if n != 0 else ("exact" if rule == "exact" else "close")
        assert not differing(rows[n], committed[n], floats), (n, floats, differing(rows[n], committed[n], floats))


def test_the_bootstrap_interval_of_the_median_matches_its_large_sample_width():
    """Independent check: for n normal samples the median's standard error is sigma sqrt(pi / 2n)."""
    from deploy.study.stats import median_interval

    rng = np.random.default_rng(7)
    widths = []
    for _ in range(20):  # one sample's bootstrap width is itself noisy (~ n^-1/4): their mean
        values = rng.normal(3.0, 1.0, 400)
        med, lo, hi = median_interval(values)
        assert lo < med < hi and med == np.median(values)
        widths.append((hi - lo) / 2)
    assert np.mean(widths) == pytest.approx(1.96 * np.sqrt(np.pi / 2 / 400), rel=0.1)
    assert median_interval(values) == (med, lo, hi)  # seeded: the same numbers every time
    assert median_interval([2.5, 2.5, 2.5]) == (2.5, 2.5, 2.5) and median_interval([]) is None
    with pytest.raises(ValueError, match="finite"):
        median_interval([1.0, float("nan")])


def _summary(rows):
    return {"sweep": "t", "axes": ["delay", "loss", "estimator"], "ideal": {"final_error_m": 0.2}, "results": rows}


def test_cells_count_divergence_and_never_within_1m():
    from deploy.study.stats import cells

    rows = [{"delay": 1.0, "loss": 0.0, "estimator": "latest", "seed": s, "final_error_m": e, "time_to_1m_s": t,
             "status": st} for s, e, t, st in ((1, 0.3, 100.0, "ok"), (2, 50.0, None, "ok"), (3, None, None, "error: X"),
                                                (4, 0.5, 300.0, "ok"))]
    (cell,) = cells(_summary(rows))
    assert (cell["n"], cell["n_final"], cell["seeds"]) == (4, 3, [1, 2, 3, 4])
    assert cell["median_final_error_m"] == 0.5 and cell["ci_low"] <= 0.5 <= cell["ci_high"]
    assert cell["diverged_fraction"] == 0.5 and cell["never_within_1m_fraction"] == 0.5
    assert cell["median_time_to_1m_s"] == 200.0 and cell["ideal_final_error_m"] == 0.2


def test_a_run_that_is_still_approaching_is_neither_converged_nor_diverged():
    """The outcome of rows that record where the leader started and the flown triangle: ran
    away (farther than it started), flat (|sin θ12| < 0.05 after 10 s), converged (within 1 m),
    or still on its way -- a slow run 130 m out of 141 m is approaching, not diverged."""
    from deploy.study.stats import cells, outcome

    def row(seed, final, sine=0.8, start=141.4, status="ok"):
        return {"delay": 1.0, "loss": 0.0, "estimator": "latest", "seed": seed, "final_error_m": final,
                "time_to_1m_s": None, "status": status, "initial_error_m": start, "min_sine_after_10s": sine}

    rows = [row(1, 0.23), row(2, 130.0), row(3, 150.0), row(4, 0.23, sine=0.03), row(5, None, status="error: X"),
            row(6, 0.9, sine=0.05), row(7, 0.24, start=0.1)]  # the last began nearer than the ideal's error
    assert [outcome(r) for r in rows] == ["converged", "approaching", "diverged", "diverged", "diverged", "converged",
                                          "converged"]
    (cell,) = cells(_summary(rows[:6]))
    assert (cell["converged_fraction"], cell["approaching_fraction"], cell["diverged_fraction"]) == (2 / 6, 1 / 6, 3 / 6)
    assert cell["flattened_fraction"] == 1 / 6
    # rows from before those columns: the old rule, beyond 10 m
    old = [{k: v for k, v in r.items() if k not in ("initial_error_m", "min_sine_after_10s")} for r in rows]
    assert [outcome(r) for r in old] == ["converged", "diverged", "diverged", "converged", "diverged", "converged",
                                         "converged"]


def test_compare_pairs_cells_by_seed_and_says_when_the_interval_excludes_zero():
    from deploy.study.stats import compare

    rng = np.random.default_rng(3)
    rows = []
    for delay in (0.0, 5.0):
        for seed in range(8):
            base = float(rng.uniform(0.2, 0.4))
            shift = 1.0 if delay else 0.0  # aligned is worse by 1 m at delay 5, the same at 0
            rows += [{"delay": delay, "loss": 0.0, "estimator": "latest", "seed": seed, "final_error_m": base},
                     {"delay": delay, "loss": 0.0, "estimator": "aligned", "seed": seed, "final_error_m": base + shift}]
    got = {c["delay"]: c for c in compare(_summary(rows), "network.estimator", "latest", "aligned")}
    assert set(got) == {0.0, 5.0} and all(c["paired"] for c in got.values())
    assert got[5.0]["difference"] == pytest.approx(1.0) and got[5.0]["ci_low"] == pytest.approx(1.0)
    assert got[5.0]["excludes_zero"] and not got[0.0]["excludes_zero"] and got[0.0]["difference"] == 0.0
    # other seeds in one cell: resampled on their own, the shift still found
    for r in rows:
        if r["estimator"] == "aligned":
            r["seed"] += 100
    unpaired = {c["delay"]: c for c in compare(_summary(rows), "estimator", "latest", "aligned")}
    assert not unpaired[5.0]["paired"] and unpaired[5.0]["excludes_zero"] and not unpaired[0.0]["excludes_zero"]


def test_sweep_stats_reads_the_committed_results(tmp_path, capfd):
    path = ROOT / "deploy" / "sweeps" / "delay-loss-results" / "results.json"
    committed = json.loads(path.read_text())
    code, stdout, stderr = triseek_main(capfd, "sweep-stats", str(path), "--compare", "network.estimator=latest,aligned",
                                        "--json", "--out", str(tmp_path))
    assert code == 0, stderr
    got = json.loads(stdout)
    assert len(got["cells"]) == 2 * 5 * 5 and all(c["n"] == 3 for c in got["cells"])
    for c in got["cells"]:
        runs = [r for r in committed["results"] if (r["delay"], r["loss"], r["estimator"]) == (c["delay"], c["loss"], c["estimator"])]
        assert c["median_final_error_m"] == np.median([r["final_error_m"] for r in runs])
        assert c["diverged_fraction"] == np.mean([r["final_error_m"] > 10 for r in runs])
    assert len(got["comparison"]) == 25 and all(c["paired"] for c in got["comparison"])
    assert (tmp_path / "cells.csv").read_text().splitlines()[0].startswith("delay,loss,estimator,n,")
    assert (tmp_path / "final_error_bands.png").stat().st_size > 500
    for bad, key in (("gains.k9=1,2", "gains.k9"), ("estimator=latest,newest", "newest"), ("estimator", "AXIS=A,B")):
        code, _out, stderr = triseek_main(capfd, "sweep-stats", str(path), "--compare", bad)
        assert code == 2 and str(path) in stderr and key in stderr and len(stderr.splitlines()) == 1, stderr


def test_points_of_many_axes_get_distinct_run_ids_within_the_limit(tmp_path):
    from common.keys import check_run_id
    from common.scenario import NAME_MAX

    f = tmp_path / "a-sweep-with-a-rather-long-name.toml"
    f.write_text('name = "a-sweep-with-a-rather-long-name"\nbase = "paper-field1"\nseeds = [1, 2]\n'
                 '[grid]\ndelay = [0.0, 12.5]\n"network.min_sine" = [0.0, 0.25]\n'
                 '"network.compensation" = ["none", "predict"]\n"gains.k1" = [0.05, 0.0625]\n')
    sweep = load_sweep(f)
    names = [sweep.scenario_doc(p, "inproc")["name"] for p in sweep.points()]
    assert len(set(names)) == len(names) == 32
    for n in names:
        check_run_id(n)
        assert len(n) <= NAME_MAX


def test_a_killed_sweep_leaves_no_worker_running(tmp_path, triseek_cmd):
    """SIGKILL the sweep while its two workers run points: they end with it (they used to run
    their queued points on as orphans)."""
    import os
    import signal
    import subprocess
    import time

    f = tmp_path / "long.toml"
    f.write_text('name = "long"\nbase = "paper-field1"\nseeds = [1, 2, 3, 4, 5, 6, 7, 8]\n'
                 '[grid]\ndelay = [0.0, 1.0]\nloss = [0.0, 0.5]\n')
    proc = subprocess.Popen(triseek_cmd + ["sweep", str(f), "--jobs", "2", "--out", str(tmp_path / "out")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def children():
        out = []
        for pid in os.listdir("/proc"):
            try:
                with open(f"/proc/{pid}/stat") as st:
                    fields = st.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == proc.pid and fields[0] != "Z":
                    out.append(int(pid))
            except (OSError, ValueError, IndexError):
                continue
        return out

    workers: list[int] = []
    try:
        assert proc.stderr.readline()  # the first point is done: the workers are running
        workers = children()
        assert len(workers) >= 2, workers
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 15
        alive = workers
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [w for w in alive if os.path.exists(f"/proc/{w}") and
                     open(f"/proc/{w}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"]
        assert not alive, alive
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in set(workers + children()):
            try:
                os.kill(w, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_the_study_page_holds_the_reports_tables_of_the_committed_results():
    """docs/degradation-study.md's tables of the compensation study are what
    ``python -m deploy.study.report`` prints from the committed results, verbatim."""
    from deploy.study.report import report

    results = json.loads((ROOT / "deploy" / "sweeps" / "delay-compensation-results" / "results.json").read_text())
    page = (ROOT / "docs" / "degradation-study.md").read_text()
    assert report(results) in page


def test_the_radio_page_holds_the_stretch_loss_tables_of_the_committed_results(capsys):
    """docs/radio.md's tables and counts of the stretch-loss study are what
    ``python -m deploy.study.radio_loop`` prints from the three committed sweeps, verbatim."""
    from deploy.study.radio_loop import main

    assert main([]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    page = (ROOT / "docs" / "radio.md").read_text().splitlines()
    assert len(printed) > 40 and [line for line in printed if line not in page] == []
