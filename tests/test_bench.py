"""The benchmark's baselines measure what they say (not how fast: that is `triseek bench`'s job)."""

import contextlib
import json
import math
import os
import signal
import subprocess

import pytest

from deploy.bench import ping_pong
from deploy.cli.bench import PARTS
from tests.conftest import CPU_GROUP, PACKET_GROUP, TRISEEK


def test_the_raw_baselines_come_from_a_second_process_and_are_per_message():
    """Pub/sub round trips and bare queries against a real second process on loopback: every
    number finite and positive, and a query costs its querier more than nothing but less than a
    second (a per-query figure, not a total)."""
    out = ping_pong(200)
    assert out["samples"] == 200
    for key in ("p50_s", "p99_s", "cpu_ms_per_round_trip", "query_cpu_ms_querier", "query_cpu_ms_queryable"):
        assert math.isfinite(out[key]) and out[key] > 0, (key, out)
    assert out["p50_s"] <= out["p99_s"]
    assert out["query_cpu_ms_querier"] < 1000 and out["query_cpu_ms_queryable"] < 1000, out


def test_the_skeleton_baseline_is_a_runs_processes_over_its_tls():
    """Bare Zenoh doing a run's traffic: five real processes over mutual TLS with a run's
    keystore and ACL (agents put states and query, the field service answers, the recorder
    takes every state). Every state reaches both peers and the recorder, every step's query is
    answered, the delays are stamps to receipt -- positive, ordered, below the period -- and the
    CPU figures are per step and per query (more than nothing, far less than a period each)."""
    from deploy.bench import raw_run

    steps, warm = 100, 20
    out = raw_run(0.01, steps, warm_up=warm)
    assert out["secure"] is True and out["scheduling"].startswith("SCHED_"), out
    assert out["samples"] == 3 * 2 * steps, out  # after the warm-up: each agent takes its two peers' states
    assert out["recorder_states"] == 3 * (steps + warm), out
    assert out["field_queries"] == 3 * (steps + warm), out
    assert 0 < out["p50_s"] <= out["p99_s"] and out["p50_s"] < out["period_s"], out
    assert 0 < out["agent_cpu_ms_per_step"] < 10 and 0 < out["field_cpu_ms_per_query"] < 10, out
    assert out["messages_missing"] == 0, out


def test_host_steal_is_a_fraction_of_the_cpu_time_between_two_readings():
    from deploy.bench import host_steal

    before = host_steal()
    sum(i * i for i in range(200_000))  # some CPU time passes
    assert 0.0 <= host_steal(before) <= 1.0


def test_the_wake_penalty_is_per_call_cpu_hot_and_after_sleeps():
    """Thread CPU per call, in microseconds, for each workload and each wait: positive and far
    below the sleeps themselves (a per-call figure, not the sleep counted in)."""
    from deploy.bench import wake_penalty

    out = wake_penalty(50)
    assert set(out) == {"python", "numpy"}, out
    for row in out.values():
        assert set(row) == {"hot_us", "after_1ms_us", "after_3ms_us"}, row
        assert all(0 < v < 1000 for v in row.values()), row


#: What each part must report: the ratios of docs/benchmarks.md, each beside its baseline.
REPORTED = {
    "core": ("ideal_solve_over_rhs", "ideal_rhs_only_ms", "batch_over_exp_baseline", "bound_over_clarabel"),
    "trace": ("recorder_over_mcap_time_ratio", "recorder_during_run_over_mcap_time", "mcap_writer_msgs_per_s",
              "mcap_writer_floor_over_mcap_time", "recorder_over_floor_time"),
    "lockstep": ("lockstep_over_inproc_time", "inproc_wall_s", "agent_step_over_round_trip_cpu",
                 "bare_chain_over_inproc_time", "lockstep_over_bare_chain_time", "agent_step_over_bare_chain_cpu",
                 "field_query_over_bare_chain_cpu", "bare_chain_field_cpu_ms_per_query",
                 "raw_pingpong_cpu_ms_per_round_trip", "field_query_over_raw_queryable_cpu", "raw_query_cpu_ms_queryable"),
    "zenoh": ("agent_cpu_over_raw_run", "field_cpu_over_raw_run", "state_over_raw_run_p50", "raw_pingpong_one_way_p50_s"),
    "security": ("lockstep_wall_s_secure_over_insecure", "wall_agent_cpu_ms_per_step_secure_over_insecure"),
    "netem": ("floor_rtt_p50_over_veth", "capacity_over_veth", "capture_cpu_over_plain"),
    "sweep": ("inproc", "zenoh"),
    "reading": ("traces", "per_simulated_hour"),
}


#: Figures named ``x_over_y`` that are counts past a threshold, not ratios (they may be 0).
NOT_RATIOS = {"stalls_over_10ms"}


def _numbers(value, path=""):
    """Every number and every null in a JSON value, with its path (JSON has no NaN: triseek's
    JSON writes a NaN or an infinity as null)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{path}[{i}]")
    elif value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        yield path, value


def _bench(part: str) -> subprocess.Popen:
    """``triseek bench PART --smoke --json``, in a process group of its own."""
    return subprocess.Popen([*TRISEEK, "bench", part, "--smoke", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.mark.slow
@pytest.mark.parametrize("part", [
    pytest.param(p, marks=[pytest.mark.root, pytest.mark.packet, pytest.mark.xdist_group(PACKET_GROUP)] if p == "netem"
                 # wall-clock runs on SCHED_FIFO: never beside the runs that count missed deadlines
                 else [pytest.mark.xdist_group(CPU_GROUP)] if p in ("zenoh", "security") else [])
    for p in PARTS])
def test_every_bench_part_runs_and_reports_its_ratios(part):
    """``triseek bench PART --smoke --json`` as a user runs it: exit 0, every figure the part
    promises present, every number finite, every ratio (``*_over_*``) a positive number; the
    lockstep run equal to the in-process one."""
    proc = _bench(part)
    try:
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:  # a Ctrl-C first, so the benchmark's own clean-up runs
            proc.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.communicate(timeout=15)
        # what is left of its group (its runs' children die with it: PR_SET_PDEATHSIG)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        if part == "netem":
            from deploy.netem import netns

            netns.cleanup()
    assert proc.returncode == 0, stderr[-3000:]
    result = json.loads(stdout)[part]
    if "skipped" in result:
        pytest.skip(result["skipped"])
    missing = [k for k in REPORTED[part] if result.get(k) in (None, {}, [])]
    assert not missing, (missing, result)
    for path, v in _numbers(result):
        name = path.rsplit(".", 1)[-1]
        if "_over_" in name and name not in NOT_RATIOS:
            assert v is not None and v > 0, (path, v)
        else:
            assert v is None or math.isfinite(v), (path, v)
    if part == "lockstep":
        assert result["status"] == "ok" and result["bit_identical_to_inproc"] is True, result
        # the bare chain stepped as the run does: every state and reply taken, no step left waiting
        assert result["bare_chain_late_steps"] == 0 and result["bare_chain_messages_missing"] == 0, result
    if part == "trace":  # the floor read the recorder's trace back: its raw messages and views
        assert result["view_messages"] > 0, result
