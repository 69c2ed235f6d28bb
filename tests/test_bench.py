"""The benchmark's baselines measure what they say (not how fast: that is `triseek bench`'s job)."""

import math

from deploy.bench import ping_pong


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
