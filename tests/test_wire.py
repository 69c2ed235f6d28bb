"""ZenohTransport on real sessions over loopback."""

import threading

import pytest

from common import keys, messages
from common.io.transport import ZenohTransport
from deploy.catalog import load
from field_service.service import FieldService
from tests.zenoh_util import loopback_pair


@pytest.fixture
def pair():
    a, b = loopback_pair()
    try:
        yield ZenohTransport(a), ZenohTransport(b)
    finally:
        for s in (a, b):
            s.close()


def _matched(transport, key, timeout=5.0):
    transport.declare_publisher(key)
    pub = transport._publishers[key]
    ev = threading.Event()
    for _ in range(int(timeout / 0.01)):
        if pub.matching_status.matching:
            return True
        ev.wait(0.01)
    return False


def test_publish_subscribe_across_sessions(pair):
    ta, tb = pair
    got, done = [], threading.Event()

    def on(key, payload):
        got.append((key, messages.decode(payload)))
        if len(got) == 3:
            done.set()

    tb.subscribe(keys.all_states("w"), on)
    assert _matched(ta, keys.state("w", 1))
    for k in range(3):
        ta.publish(keys.state("w", 1), messages.encode(messages.State("1", k, k, 0.1 * k, (k, 0.0), 1.0)))
    assert done.wait(5)
    assert [m.step for _, m in got] == [0, 1, 2] and got[0][0] == keys.state("w", 1)


def test_field_query_and_error_reply(pair):
    ta, tb = pair
    service = FieldService(load("paper-field1"))
    ta.serve(keys.field_sample("w"), service.reply)
    q = messages.encode(messages.FieldQuery("0", 1, 0.0, (100.0, 100.0)))
    # the queryable's declaration reaches b asynchronously: wait for a querier to match it
    querier = tb.session.declare_querier(keys.field_sample("w"))
    ev = threading.Event()
    for _ in range(500):
        if querier.matching_status.matching:
            break
        ev.wait(0.01)
    querier.undeclare()
    reply = tb.query(keys.field_sample("w"), q, timeout=2.0)
    assert messages.decode(reply).value == pytest.approx(1000.0)
    bad = tb.query(keys.field_sample("w"), b"junk", timeout=2.0)
    with pytest.raises(messages.MessageError, match="bad query"):
        messages.decode(bad)
    assert tb.query(keys.field_sample("nobody"), q, timeout=0.2) is None


def test_liveliness_token_seen_and_withdrawn(pair):
    import zenoh

    ta, tb = pair
    seen, cond = [], threading.Condition()

    def on(sample):
        with cond:
            seen.append((keys.role_of(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT))
            cond.notify_all()

    sub = tb.session.liveliness().declare_subscriber(keys.all_alive("w"), on, history=True)
    token = ta.session.liveliness().declare_token(keys.alive("w", "field"))
    with cond:
        assert cond.wait_for(lambda: ("field", True) in seen, 5)
    token.undeclare()
    with cond:
        assert cond.wait_for(lambda: ("field", False) in seen, 5)
    sub.undeclare()


def test_shared_memory_is_off_whatever_the_config_file_says(tmp_path):
    """Zenoh's shared-memory path (on by default) lost reports to a recorder that fell behind:
    every session triseek opens sends through its link, even if a config file turns it on."""
    from common.io.transport import zenoh_config

    conf_file = tmp_path / "zenoh.json5"
    conf_file.write_text('{ transport: { shared_memory: { enabled: true } } }')
    for conf in (zenoh_config(None, "peer"), zenoh_config(conf_file, "peer")):
        assert conf.get_json("transport/shared_memory/enabled") == "false"


def test_two_processes_choosing_ports_at_once_never_choose_the_same():
    """Each triseek process locks the ports it chooses until it exits, so a sweep's parallel
    points (or the tests' concurrent runs) cannot both take a port that was "free now". 400 of
    the 12000 ports each: without the locks ~13 would be chosen by both."""
    import json
    import subprocess
    import sys

    from tests.conftest import ROOT

    chooser = ("import json, sys\nfrom deploy.run.topology import free_ports\n"
               "print(json.dumps(free_ports(400)), flush=True)\nsys.stdin.read()\n")
    procs = []
    try:
        chosen = []
        for _ in range(2):  # the first still holds its ports while the second chooses
            p = subprocess.Popen([sys.executable, "-c", chooser], cwd=ROOT, stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True)
            procs.append(p)
            chosen.append(set(json.loads(p.stdout.readline())))
        assert len(chosen[0]) == len(chosen[1]) == 400
        assert not chosen[0] & chosen[1], sorted(chosen[0] & chosen[1])
    finally:
        for p in procs:
            p.kill()
            p.wait(10)


#: A child that holds a liveliness token on a session listening on argv[1]'s endpoint, then waits.
_TOKEN_HOLDER = """
import sys, time
import zenoh
from common.io.transport import zenoh_config
with zenoh.open(zenoh_config(None, "peer", [], [sys.argv[1]])) as s:
    token = s.liveliness().declare_token("triseek-test/lease/holder")
    print("ready", flush=True)
    time.sleep(60)
"""


def _lease_ms(conf) -> int:
    return int(conf.get_json("transport/link/tx/lease"))


def test_the_lease_the_environment_sets_is_what_a_stopped_peer_is_measured_against(monkeypatch):
    """``TRISEEK_ZENOH_LEASE_S`` (the campaign's short stops outlast it, tests/test_campaign.py)
    is the lease of real links: a peer stopped for three such leases is seen gone, which with
    Zenoh's 10 s lease it would not be; a session that asks for patience keeps its own."""
    import os
    import queue
    import signal
    import subprocess
    import sys
    import time

    import zenoh

    from common.io.transport import LEASE_ENV, base_lease_s, zenoh_config
    from deploy.run.topology import free_port
    from tests.conftest import ROOT

    monkeypatch.delenv(LEASE_ENV, raising=False)
    assert base_lease_s() is None and _lease_ms(zenoh_config()) == 10000
    for bad in ("0", "-1", "nan", "inf", "1e9", "soon"):
        with pytest.raises(ValueError, match=LEASE_ENV):
            base_lease_s({LEASE_ENV: bad})
    monkeypatch.setenv(LEASE_ENV, "1")
    assert _lease_ms(zenoh_config()) == 1000
    assert _lease_ms(zenoh_config(patience_s=60.0)) == 60000

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen([sys.executable, "-c", _TOKEN_HOLDER, endpoint], cwd=ROOT, stdout=subprocess.PIPE,
                             text=True, env={**os.environ, LEASE_ENV: "1"})
    try:
        assert child.stdout.readline().strip() == "ready"
        events = queue.Queue()
        with zenoh.open(zenoh_config(None, "peer", [endpoint], [])) as s:
            sub = s.liveliness().declare_subscriber("triseek-test/lease/**", lambda sample: events.put(sample.kind),
                                                    history=True)
            assert events.get(timeout=10) == zenoh.SampleKind.PUT
            os.kill(child.pid, signal.SIGSTOP)
            t0 = time.monotonic()
            assert events.get(timeout=3.0) == zenoh.SampleKind.DELETE  # three leases of 1 s
            assert time.monotonic() - t0 >= 0.5  # the lease's doing, not an exit
            sub.undeclare()
            # gone before the session closes: a stopped peer's listener takes the connection our
            # session retries, never answers its handshake, and the close waits on that
            child.kill()
            child.wait(10)
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGCONT)
            child.kill()
            child.wait(10)
