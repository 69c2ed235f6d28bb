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
