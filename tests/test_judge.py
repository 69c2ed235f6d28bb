"""One judge: ``triseek review`` of a trace carries :func:`common.io.judge.judge`'s verdict.

Hand-written traces: the review's verdict, the launcher's outcome, the miss budget. That a
whole-system run's summary is the judge's verdict of the trace it left is checked where those
runs are made (tests/test_lockstep.py, tests/test_system.py, tests/test_campaign.py)."""

from __future__ import annotations

import json

import pytest

from common import keys, messages, roster
from common.io.judge import VERDICT_FIELDS, judge, launch_outcome
from common.io.trace import TraceWriter, read_trace
from common.scenario import load_scenario
from deploy import cli
from tests.conftest import SCENARIOS

def test_review_prints_the_verdict_the_judge_gives_and_opens_with_it(tmp_path, capsys):
    """``triseek review`` of a trace: its JSON carries :func:`judge`'s verdict field by field, and
    its text output opens with the verdict in one sentence naming the trace. (That the verdict
    of a whole-system run's trace is its summary's: tests/test_lockstep.py's crash, pause and
    lossy runs, tests/test_system.py's clean run, and every case of tests/test_campaign.py.)"""
    sc = load_scenario(SCENARIOS / "paper-field1.toml")
    path = tmp_path / "f.mcap"
    verdict = judge(_trace(path, sc, launch_outcome("failed", "agent 2 exited with code -9", [], 1.0)), sc).as_dict()
    capsys.readouterr()
    assert cli.main(["review", str(path), "--json"]) == 0
    review = json.loads(capsys.readouterr().out)
    assert {k: review[k] for k in VERDICT_FIELDS} == {k: verdict[k] for k in VERDICT_FIELDS}
    assert review["status"] == "failed" and review["reasons"][0] == "agent 2 exited with code -9"
    assert cli.main(["review", str(path)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("failed") and str(path) in first, first


def _trace(path, scenario, outcome: dict | None, engine: str = "zenoh"):
    w = TraceWriter(path, "r1", scenario, engine=engine)
    for step in range(3):
        for r in roster.AGENTS:
            w.add(keys.state("r1", r), messages.encode(messages.State(r, step + 1, step, 0.1 * step, (1.0, float(r)),
                                                                      1.0, None, 0.0)), None)
    if outcome is not None:
        w.add(keys.diag("r1", roster.LAUNCHER), messages.encode(messages.Diag(roster.LAUNCHER, 1, 0.0, outcome)), None)
    w.finish()
    return read_trace(path)


def test_the_launchers_outcome_decides_failed_and_interrupted(tmp_path):
    sc = load_scenario(SCENARIOS / "paper-field1.toml")
    failed = judge(_trace(tmp_path / "f.mcap", sc, launch_outcome("failed", "agent 2 exited with code -9", [], 1.0)), sc)
    assert failed.status == "failed" and failed.reasons[0] == "agent 2 exited with code -9" and failed.wall_s == 1.0
    stopped = judge(_trace(tmp_path / "i.mcap", sc, launch_outcome("interrupted", "stopped by Ctrl-C", [], 0.5)), sc)
    assert stopped.status == "interrupted"
    # a trace of separate processes without the launcher's word was not seen to its end
    silent = judge(_trace(tmp_path / "s.mcap", sc, None), sc)
    assert silent.status == "failed" and "no outcome from the launcher" in silent.reasons[0]
    # the in-process world has no launcher: its trace is judged on its content
    inproc = judge(_trace(tmp_path / "p.mcap", sc, None, engine="inproc"), sc)
    assert not any("launcher" in r for r in inproc.reasons), inproc.reasons
    with pytest.raises(ValueError, match="outcome must be one of"):
        launch_outcome("fine", None, [], None)


def _wall_trace(path, scenario, steps: int, misses: tuple[int, int, int], planned: int | None):
    """A wall-clock run of ``steps`` steps whose agents say they missed ``misses`` deadlines and
    whose launcher says the fault plan explains ``planned`` of them."""
    w = TraceWriter(path, "r1", scenario, engine="zenoh")
    for step in range(steps + 1):
        for r in roster.AGENTS:
            w.add(keys.state("r1", r), messages.encode(messages.State(r, step + 1, step, 0.1 * step, (1.0, float(r)),
                                                                      1.0, None, 0.0)), None)
    for r, n in zip(roster.AGENTS, misses):
        w.add(keys.diag("r1", r), messages.encode(messages.Diag(r, steps + 2, 0.1 * steps, {
            "status": "ok", "steps": steps, "deadline_misses": n})), None)
    w.add(keys.diag("r1", roster.LAUNCHER), messages.encode(messages.Diag(
        roster.LAUNCHER, 1, 0.0, launch_outcome("finished", None, [], 1.0, planned_misses=planned))), None)
    w.finish()
    return read_trace(path)


def test_the_miss_budget_counts_the_misses_the_plan_does_not_explain(tmp_path):
    """On the wall clock, deadline misses beyond those the fault plan explains measure the host:
    more than MISS_BUDGET of the agent-steps is degraded, up to it is not; the lockstep clock has
    no budget (its agents wait for each instant)."""
    from common.io.judge import MISS_BUDGET
    from common.scenario import with_overrides

    sc = with_overrides(load_scenario(SCENARIOS / "paper-field1.toml"), {"run.clock": "wall", "run.duration": 100.0})
    steps = 1000
    budget = int(MISS_BUDGET * 3 * steps)  # 3 of 3000 agent-steps

    def verdict(name, misses, planned):
        return judge(_wall_trace(tmp_path / f"{name}.mcap", sc, steps, misses, planned), sc, ideal=False)

    at = verdict("at", (budget, 0, 0), 0)
    assert at.deadline_misses == budget and not any("missed their deadline" in r for r in at.reasons), at.reasons
    over = verdict("over", (budget, 1, 0), 0)
    assert over.status == "degraded" and any(f"{budget + 1} of {3 * steps} agent-steps" in r for r in over.reasons), \
        over.reasons
    # the misses the plan explains are not the host's
    explained = verdict("explained", (budget + 40, 0, 0), 40)
    assert not any("missed their deadline" in r for r in explained.reasons), explained.reasons
    lockstep = with_overrides(sc, {"run.clock": "lockstep"})
    calm = judge(_wall_trace(tmp_path / "lockstep.mcap", lockstep, steps, (500, 500, 500), 0), lockstep, ideal=False)
    assert not any("missed their deadline" in r for r in calm.reasons), calm.reasons
