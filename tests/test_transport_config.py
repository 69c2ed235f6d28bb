"""The shipped Zenoh configurations never pair the low-latency transport with one runtime thread
a process: that pair deadlocks a session that declares while it receives (docs/robustness.md,
*A session wedged by its own declaration*; docs/repro/declare_deadlock.py reproduces it)."""

from pathlib import Path

import pytest

from common.io.transport import ZENOH_RUNTIME, zenoh_config
from deploy.catalog import ZENOH_DIR

CONFIGS = sorted(Path(ZENOH_DIR).glob("*.json5"))


def test_every_config_is_checked():
    assert {p.stem for p in CONFIGS} >= {"peer", "router", "client"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_no_low_latency_transport_with_one_runtime(path):
    conf = zenoh_config(path)  # as every process makes it, with ZENOH_RUNTIME's one thread
    assert "(handover: app)" in ZENOH_RUNTIME
    assert conf.get_json("transport/unicast/lowlatency") == "false", path
