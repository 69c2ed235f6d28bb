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


def test_the_paced_baseline_is_two_real_processes_over_a_runs_tls():
    """Raw Zenoh at a run's pace: a sink in one process takes every state another sends over
    mutual TLS with a run's keystore (the ACL lets agent 0 put and agent 1 take), and the delays
    are stamps to receipt -- positive, ordered, and far below the period they were sent at."""
    from deploy.bench import paced_delivery

    out = paced_delivery(0.01, 100)
    assert out["samples"] == 100 and out["secure"] is True, out
    assert 0 < out["p50_s"] < out["period_s"] and out["p50_s"] <= out["p99_s"], out
    assert out["scheduling"].startswith("SCHED_"), out
