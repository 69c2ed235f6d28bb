"""Security on the wire: real Zenoh sessions on loopback with a run's keystore (mutual TLS,
per-role certificates, the run's ACL in every process), and what an outsider or a process with
another role's credentials can and cannot do."""

import os
import threading
import time

import pytest

from common import keys, messages
from common.io.security import SecurityError, make_keystore
from common.io.transport import zenoh_config
from deploy.run.topology import free_ports

RUN = "sec1"


@pytest.fixture(scope="module")
def keystore(tmp_path_factory):
    return make_keystore(tmp_path_factory.mktemp("ks"), RUN)


class Mesh:
    """Sessions of the given roles in a peer mesh over TLS, each listening on its own port."""

    def __init__(self, ks, roles):
        import zenoh

        self.ports = free_ports(len(roles))
        self.sessions = {}
        try:
            for n, role in enumerate(roles):
                listen = [f"tls/127.0.0.1:{self.ports[n]}"]
                connect = [f"tls/127.0.0.1:{p}" for p in self.ports[:n]]
                self.sessions[role] = zenoh.open(zenoh_config(None, "peer", connect, listen, ks, role))
        except BaseException:
            self.close()
            raise

    def close(self):
        for s in self.sessions.values():
            s.close()


class Inbox:
    def __init__(self, session, expr):
        self.got: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample):
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, key, timeout=3.0) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not any(k == key for k, _ in self.got):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True


def _state(sender: str) -> bytes:
    return messages.encode(messages.State(sender, 1, 1, 0.1, (1.0, 2.0), 3.0, None, 0.0))


def _settle(inbox, session, key, what):
    """Publish on ``key`` until ``inbox`` has it: the mesh and the subscription are up."""
    for _ in range(40):
        session.put(key, _state(what))
        if inbox.wait_for(key, 0.25):
            return
    raise AssertionError(f"{key} never arrived: the mesh did not form")


def test_keys_are_private_and_the_ca_key_is_not_kept(keystore):
    assert oct(os.stat(keystore).st_mode & 0o777) == "0o700"
    assert all(oct(os.stat(p).st_mode & 0o777) == "0o600" for p in keystore.glob("*.key"))
    assert not any("CA" in p.name.upper() and p.suffix == ".key" for p in keystore.iterdir())
    assert "PRIVATE KEY" not in (keystore / "ca.pem").read_text()


def test_each_role_may_put_only_its_own_keys(keystore):
    mesh = Mesh(keystore, ["recorder", "0", "2", "field"])
    try:
        rec = Inbox(mesh.sessions["recorder"], keys.run_root(RUN) + "/**")
        s2 = mesh.sessions["2"]
        _settle(rec, s2, keys.state(RUN, "2"), "2")  # its own state: through
        s2.put(keys.state(RUN, "1"), _state("1"))  # agent 1's state, with agent 2's credentials
        s2.put(keys.control(RUN), messages.encode(messages.Control("launcher", 9, 0.0, "stop", 0.0)))
        s2.put(keys.log(RUN, "0"), b"forged")
        mesh.sessions["0"].put(keys.state(RUN, "0"), _state("0"))  # a legitimate one after them
        assert rec.wait_for(keys.state(RUN, "0"))
        time.sleep(0.3)
        got = {k for k, _ in rec.got}
        assert keys.state(RUN, "1") not in got and keys.control(RUN) not in got and keys.log(RUN, "0") not in got, got
    finally:
        mesh.close()


def test_only_the_field_service_answers_field_queries(keystore):
    mesh = Mesh(keystore, ["0", "2", "field"])
    try:
        key = keys.field_sample(RUN)
        # agent 2 declares a queryable on field/sample first: agent 0 must never hear from it
        mesh.sessions["2"].declare_queryable(key, lambda q: q.reply(q.key_expr, b"forged"))
        mesh.sessions["field"].declare_queryable(key, lambda q: q.reply(q.key_expr, b"real"))
        replies = []
        for _ in range(40):
            replies = [r.ok.payload.to_bytes() for r in mesh.sessions["0"].get(key, timeout=1.0) if r.ok is not None]
            if replies:
                break
            time.sleep(0.1)
        assert replies == [b"real"], replies
        for _ in range(5):
            replies = [r.ok.payload.to_bytes() for r in mesh.sessions["0"].get(key, timeout=1.0) if r.ok is not None]
            assert replies == [b"real"], replies
    finally:
        mesh.close()


def test_an_outsider_cannot_link_without_the_runs_certificate(keystore, tmp_path):
    import zenoh

    mesh = Mesh(keystore, ["recorder", "0"])
    other = make_keystore(tmp_path / "other", RUN)  # same run id, another CA
    outsiders = []
    try:
        rec = Inbox(mesh.sessions["recorder"], keys.run_root(RUN) + "/**")
        _settle(rec, mesh.sessions["0"], keys.state(RUN, "0"), "0")
        port = mesh.ports[0]
        # plain TCP to the run's TLS port, and TLS with a certificate of another CA ("0", even)
        outsiders.append(zenoh.open(zenoh_config(None, "peer", [f"tcp/127.0.0.1:{port}"], [])))
        outsiders.append(zenoh.open(zenoh_config(None, "peer", [f"tls/127.0.0.1:{port}"], [], other, "0")))
        for n, s in enumerate(outsiders):
            for _ in range(10):
                s.put(keys.state(RUN, "1"), _state("1"))
                time.sleep(0.05)
        time.sleep(0.5)
        assert keys.state(RUN, "1") not in {k for k, _ in rec.got}
        assert all(list(s.info.peers_zid()) == [] for s in outsiders)
    finally:
        for s in outsiders:
            s.close()
        mesh.close()


def test_a_keystore_with_a_readable_key_or_a_missing_file_is_refused(keystore, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(keystore, bad)
    os.chmod(bad / "1.key", 0o644)
    with pytest.raises(SecurityError, match="readable by others"):
        zenoh_config(None, "peer", [], [], bad, "1")
    (bad / "2.pem").unlink()
    with pytest.raises(SecurityError, match="2.pem: missing"):
        zenoh_config(None, "peer", [], [], bad, "2")


def test_the_lockstep_clocks_verbatim_keys_pass_between_their_roles(keystore):
    """`**` matches no verbatim chunk: the ACL names the `@clock` keys (a run hung on them once)."""
    mesh = Mesh(keystore, ["launcher", "0", "2"])
    try:
        ticks = Inbox(mesh.sessions["0"], keys.clock_tick(RUN))
        done = Inbox(mesh.sessions["launcher"], keys.all_clock_done(RUN))
        _settle(ticks, mesh.sessions["launcher"], keys.clock_tick(RUN), "launcher")
        _settle(done, mesh.sessions["0"], keys.clock_done(RUN, "0"), "0")
        mesh.sessions["2"].put(keys.clock_tick(RUN), b"forged tick")  # another agent cannot move the clock
        time.sleep(0.3)
        assert b"forged tick" not in {p for _, p in ticks.got}
    finally:
        mesh.close()


def test_only_the_recorder_can_say_it_holds_a_senders_messages(keystore):
    """A sender closes its session on the recorder's ``recorded/<role>`` token: another agent
    that could declare one would make it close with its messages still queued."""
    mesh = Mesh(keystore, ["recorder", "0", "1"])
    tokens = []
    try:
        seen: set[str] = set()
        cond = threading.Condition()

        def on_token(sample):
            with cond:
                seen.add(str(sample.key_expr))
                cond.notify_all()

        watch = mesh.sessions["0"].liveliness().declare_subscriber(keys.all_recorded(RUN), on_token, history=True)
        tokens.append(mesh.sessions["1"].liveliness().declare_token(keys.recorded(RUN, "0")))  # forged
        tokens.append(mesh.sessions["1"].liveliness().declare_token(keys.alive(RUN, "recorder")))  # forged
        tokens.append(mesh.sessions["recorder"].liveliness().declare_token(keys.recorded(RUN, "1")))
        with cond:
            assert cond.wait_for(lambda: keys.recorded(RUN, "1") in seen, 10.0), seen  # the mesh is up
        time.sleep(0.5)
        assert keys.recorded(RUN, "0") not in seen, seen
        alive = []
        probe = mesh.sessions["0"].liveliness().declare_subscriber(
            keys.alive(RUN, "recorder"), lambda s: alive.append(str(s.key_expr)), history=True)
        time.sleep(0.5)
        assert not alive, alive  # nor can it stand in for the recorder
        probe.undeclare()
        watch.undeclare()
    finally:
        for t in tokens:
            t.undeclare()
        mesh.close()


def test_attacks_on_a_running_run_change_nothing(tmp_path):
    """The issue's attacks against a real run (six processes, lockstep clock, made with a
    keystore the test holds): from a plain-TCP outsider and from a session holding agent 2's
    credentials -- forged agent-1 states, a forged stop and start, a second field queryable --
    and every position of every step still equals the in-process run's, bit for bit."""
    import json
    import subprocess
    import sys

    import numpy as np
    import zenoh

    from agents.inproc import run_inproc
    from common.io.trace import read_trace
    from common.scenario import with_overrides
    from deploy.catalog import load
    from tests.conftest import ROOT
    from tests.zenoh_util import kill_run, wait_for

    run_id = "attacked-1"
    ks = make_keystore(tmp_path / "ks", run_id)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", "paper-field1", "--duration", "200",
                             "--keystore", str(ks), "--out", str(out), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    attackers = []
    try:
        wait_for(lambda: (out / "agent0.log").exists() and "alive" in (out / "agent0.log").read_text(), 60, "agent 0")
        pid = next(p["pid"] for p in json.loads((out / "processes.json").read_text()) if p["role"] == "0")
        argv = open(f"/proc/{pid}/cmdline").read().split("\0")
        endpoint = argv[argv.index("--listen") + 1]
        attackers.append(zenoh.open(zenoh_config(None, "peer", [endpoint.replace("tls/", "tcp/")], [])))
        attackers.append(zenoh.open(zenoh_config(None, "peer", [endpoint], [], ks, "2")))
        for s in attackers:
            s.declare_queryable(keys.field_sample(run_id), lambda q: q.reply(q.key_expr, b"forged"))
        stop = messages.encode(messages.Control("launcher", 99, 0.0, "stop", 0.0))
        start = messages.encode(messages.Control("launcher", 98, 0.0, "start", time.time() + 3600))
        deadline = time.monotonic() + 60
        step = 0
        while proc.poll() is None and time.monotonic() < deadline:
            for s in attackers:
                for k in range(step, step + 50):
                    s.put(keys.state(run_id, "1"), messages.encode(
                        messages.State("1", k + 1, k, 0.1 * k, (500.0, -500.0), 1.0, None, 0.0)))
                s.put(keys.control(run_id), stop)
                s.put(keys.control(run_id), start)
            step += 50
            time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        for s in attackers:
            s.close()
        kill_run(proc, out)
    assert proc.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["status"] == "ok" and summary["security"] == "mutual TLS + ACL", summary["reason"]
    assert step > 0, "the attack never ran"
    from common.io.review import review

    assert review(out / "trace.mcap")["sources"]["foreign"] == {}  # every topic only from its own role
    # every position equals the in-process run's, and the trace holds what that run's trace holds:
    # the same states, the same receipts
    ref = run_inproc(with_overrides(load("paper-field1"), {"run.duration": 200.0}), run_id,
                     trace=tmp_path / "inproc.mcap")
    trace = read_trace(out / "trace.mcap")
    for i, r in enumerate("012"):
        assert len(trace.states[r]) == 2001
        for k, st in trace.states[r].items():
            assert np.array_equal(np.array(st.position), ref.positions[k, i]), (r, k)
    other = read_trace(tmp_path / "inproc.mcap")

    def content(tr):
        states = {(r, k, st.position, st.measurement, st.gradient) for r, by in tr.states.items() for k, st in by.items()}
        receipts = {(dst, row.sender, row.seq) for dst, rows in tr.received.items() for row in rows}
        return states, receipts

    assert content(trace) == content(other)


def test_the_router_refuses_plain_tcp_beyond_loopback(tmp_path):
    """(Nothing is bound: the refusal comes before the session. `--insecure` lifts it; not run
    here, since it would listen on every interface.)"""
    import subprocess
    import sys

    from tests.conftest import ROOT

    port = free_ports(1)[0]
    done = subprocess.run([sys.executable, "-m", "deploy.cli", "router", "--listen", f"tcp/0.0.0.0:{port}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "refusing to listen" in done.stderr + done.stdout
    assert "--insecure" in done.stderr + done.stdout


def test_the_password_fallback_admits_only_the_runs_roles_and_their_own_keys(keystore, tmp_path):
    """Where TLS is not wanted: each role's password over TCP, the router checking passwords and
    the ACL (by user name) for all its clients."""
    import shutil

    import zenoh

    port = free_ports(1)[0]
    router = zenoh.open(zenoh_config(None, "router", [], [f"tcp/127.0.0.1:{port}"], keystore, "router", "password"))
    clients = {}
    try:
        for role in ("recorder", "0", "2"):
            clients[role] = zenoh.open(zenoh_config(None, "client", [f"tcp/127.0.0.1:{port}"], [], keystore, role,
                                                    "password"))
        rec = Inbox(clients["recorder"], keys.run_root(RUN) + "/**")
        _settle(rec, clients["2"], keys.state(RUN, "2"), "2")
        clients["2"].put(keys.state(RUN, "1"), _state("1"))  # another agent's key: refused at the router
        clients["0"].put(keys.state(RUN, "0"), _state("0"))
        assert rec.wait_for(keys.state(RUN, "0"))
        time.sleep(0.3)
        assert keys.state(RUN, "1") not in {k for k, _ in rec.got}
        # a wrong password (another keystore's, same role) and no password at all: not admitted
        other = make_keystore(tmp_path / "other", RUN)
        bad = tmp_path / "bad"
        shutil.copytree(keystore, bad)
        (bad / "1.password").write_text((other / "1.password").read_text())
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(None, "client", [f"tcp/127.0.0.1:{port}"], [], bad, "1", "password"))
        conf = zenoh_config(None, "client", [f"tcp/127.0.0.1:{port}"], [])
        conf.insert_json5("connect/timeout_ms", "1000")
        conf.insert_json5("connect/exit_on_failure", "true")
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf)
    finally:
        for s in clients.values():
            s.close()
        router.close()


def test_a_run_with_the_password_fallback_is_exact_and_a_peer_mesh_is_refused(tmp_path):
    import json
    import subprocess
    import sys

    import numpy as np

    from agents.inproc import run_inproc
    from common.io.trace import read_trace
    from common.scenario import with_overrides
    from deploy.catalog import load
    from tests.conftest import ROOT

    cmd = [sys.executable, "-m", "deploy.cli", "run", "paper-field1", "--duration", "30", "--auth", "password", "--json"]
    done = subprocess.run(cmd + ["--layout", "router", "--out", str(tmp_path / "r")], cwd=ROOT, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert summary["status"] == "ok" and summary["security"] == "user/password + ACL at the router"
    ref = run_inproc(with_overrides(load("paper-field1"), {"run.duration": 30.0}))
    states = read_trace(tmp_path / "r" / "trace.mcap").states
    assert all(np.array_equal(np.array(st.position), ref.positions[k, i])
               for i, r in enumerate("012") for k, st in states[r].items())
    mesh = subprocess.run(cmd + ["--out", str(tmp_path / "m")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert mesh.returncode == 2 and "--layout router" in mesh.stderr


def test_a_killed_runs_keystore_is_removed_by_the_next_run_not_a_live_ones():
    import subprocess
    import tempfile

    from deploy.run.launcher import KEYS_PREFIX, remove_stale_keystores

    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tempfile.mkdtemp(prefix=f"{KEYS_PREFIX}{dead.pid}-")
    live = tempfile.mkdtemp(prefix=f"{KEYS_PREFIX}{os.getpid()}-")
    try:
        assert stale in remove_stale_keystores()
        assert not os.path.exists(stale) and os.path.exists(live)
    finally:
        os.rmdir(live)


_PUBLISHING = {"put", "reply", "declare_queryable", "liveliness_token"}


def _published_by_acl(acl: dict) -> dict[str, set[str]]:
    """Per key, the roles the ACL lets publish on it (put, answer queries, hold a token)."""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    out: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        roles = {r for s in policy["subjects"] for r in subjects[s]["cert_common_names"]}
        for rid in policy["rules"]:
            rule = rules[rid]
            if rule["flows"] == ["ingress"] and _PUBLISHING & set(rule["messages"]):
                for key in rule["key_exprs"]:
                    out.setdefault(key, set()).update(roles)
    return out


def test_the_acl_and_the_review_agree_on_who_publishes_every_key_of_a_run():
    from common.keys import owner as _owner
    from common.io.security import ROLES, access_control, new_zid

    published = _published_by_acl(access_control(RUN, {r: new_zid() for r in ROLES}))
    owners = keys.publications(RUN)
    assert set(published) == set(owners)  # the ACL lets publish exactly the table's keys
    for key, roles in published.items():
        assert roles == {owners[key][0]} == {_owner(key)}, (key, roles, owners[key])
    # one key per role in the table: a stray role's key is still that role's (review flags others on it)
    assert _owner(keys.state(RUN, "7")) == "7" and _owner(keys.recorded(RUN, "7")) == "recorder"
    assert _owner(f"{keys.run_root(RUN)}/elsewhere") is None and _owner("triseek") is None


# -- one session per role: the ACL names the sessions, a second one for a role is seen -------------


def _run_argv(out, *args) -> list[str]:
    import sys

    return [sys.executable, "-m", "deploy.cli", "run", "paper-field1", *args, "--out", str(out), "--json"]


def _logged_session(log_file) -> str:
    """The session id a process wrote in its own log file (information only: the judge never reads it)."""
    import re

    return re.search(r"(?:Zenoh session|router) ([0-9a-f]+)", log_file.read_text()).group(1)


def _rewritten_without(src, dst, drop) -> int:
    """Rewrite trace ``src`` into ``dst`` with the repo's trace writer: every raw message with its
    key, payload, receive time and publishing session, except the logs whose text ``drop(text)``
    says; returns how many were left out."""
    import json

    from mcap.reader import make_reader

    from common.io.review import scenario_of
    from common.io.trace import TraceWriter, read_trace

    tr = read_trace(src)
    bound = json.loads(tr.metadata["bound_json"]) if tr.metadata.get("bound_json") else None
    w = TraceWriter(dst, tr.metadata["run_id"], scenario_of(tr, src), bound=bound, views_at_finish=True)
    left_out = 0
    with open(src, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            key = channel.metadata.get("zenoh_key")
            if key is None:  # a Foxglove view: the writer makes its own
                continue
            try:
                msg = messages.decode(message.data)
            except messages.MessageError:
                msg = None
            if isinstance(msg, messages.Log) and drop(msg.text):
                left_out += 1
                continue
            w.add(key, message.data, message.log_time / 1e9, source=channel.metadata.get("zenoh_source"))
    w.finish()
    return left_out


@pytest.mark.parametrize("layout", ["peer", "router"])
def test_each_roles_session_is_known_from_the_keys_it_used_with_no_log_line(tmp_path, layout):
    """Each sample's timestamp carries its publisher's session id, also through the router (which
    relays it, never stamps its own), so the ACL-owned keys give one session per role; a trace
    that lost every "Zenoh session" log line (a recorder that subscribed after they were sent) is
    still ``ok``."""
    import json
    import subprocess

    from common.io.review import review
    from common.io.trace import read_trace
    from tests.conftest import ROOT

    out = tmp_path / "run"
    done = subprocess.run(_run_argv(out, "--duration", "5", "--layout", layout), cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert summary["status"] == "ok", summary["reasons"]
    src = review(out / "trace.mcap")["sources"]
    assert {r: len(z) for r, z in src["sessions"].items()} == dict.fromkeys(
        ("0", "1", "2", "field", "launcher", "recorder"), 1)
    assert src["foreign"] == {} and src["shared"] == {}
    for role, name in (("0", "agent0"), ("1", "agent1"), ("2", "agent2"), ("field", "field"), ("recorder", "recorder")):
        assert src["sessions"][role] == [_logged_session(out / f"{name}.log")], role  # the publisher's own id
    if layout == "router":
        router = _logged_session(out / "router.log")
        assert all(router not in zids for zids in src["sessions"].values())

    bare = tmp_path / "bare.mcap"
    assert _rewritten_without(out / "trace.mcap", bare, lambda text: "Zenoh session" in text) >= 5
    again = review(bare)
    assert not any("Zenoh session" in text for _t, _sender, _level, text in read_trace(bare).logs)
    assert again["status"] == "ok", again["reasons"]
    assert again["sources"]["sessions"] == src["sessions"]
    assert again["final_error_m"] == summary["final_error_m"]


def test_an_insider_with_a_roles_key_gets_nothing_into_a_run_under_its_own_id_or_the_roles(tmp_path):
    """During a real run, an insider holding agent 2's credentials opens a session under an id of
    its own and publishes exact copies of agent 2's states, the same stamped with agent 2's
    genuine id, and a "Zenoh session" line on ``log/2``; a second one opens under agent 2's own
    id and does the same. Neither gets anything in: the run is ``ok``, and every role's keys
    carried exactly the one session id its keystore gave it."""
    import datetime
    import json
    import subprocess

    import zenoh

    from agents.inproc import run_inproc
    from common.io.review import review
    from common.io.security import new_zid, role_ids
    from common.scenario import with_overrides
    from deploy.catalog import load
    from tests.conftest import ROOT
    from tests.zenoh_util import kill_run, wait_for

    run_id, duration = "insider-1", 200.0
    copies = []  # agent 2's states, bit for bit: the lockstep run equals the in-process one
    run_inproc(with_overrides(load("paper-field1"), {"run.duration": duration}), run_id=run_id,
               tap=lambda key, payload, _t: copies.append(payload) if key == keys.state(run_id, "2") else None)
    ks = make_keystore(tmp_path / "ks", run_id)
    ids = role_ids(ks)
    out = tmp_path / "run"
    proc = subprocess.Popen(_run_argv(out, "--duration", str(duration), "--keystore", str(ks)), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    insiders = []
    sent = [0, 0]
    try:
        wait_for(lambda: (out / "agent2.log").exists() and "alive" in (out / "agent2.log").read_text(), 60, "agent 2")
        endpoints = {}
        for p in json.loads((out / "processes.json").read_text()):
            argv = open(f"/proc/{p['pid']}/cmdline").read().split("\0")
            endpoints[p["role"]] = argv[argv.index("--listen") + 1]
        def insider(zid):
            conf = zenoh_config(ROOT / "deploy" / "zenoh" / "peer.json5", "peer",
                                [endpoints["recorder"], endpoints["2"]], [], ks, "2")
            conf.insert_json5("id", json.dumps(zid))
            return zenoh.open(conf)

        insiders.append(insider(new_zid()))  # an id of its own; then agent 2's, while agent 2 is linked
        genuine = bytes.fromhex(ids["2"])[::-1]  # a timestamp id's bytes: the id's, little-endian
        forged = messages.encode(messages.Log("2", 1, 0.0, "INFO", f"Zenoh session {insiders[0].zid()}"))
        while proc.poll() is None:
            for n, session in enumerate(insiders):
                session.put(keys.log(run_id, "2"), forged)
                for payload in copies[::10]:
                    session.put(keys.state(run_id, "2"), payload)
                    session.put(keys.state(run_id, "2"), payload,
                                timestamp=zenoh.Timestamp(datetime.datetime.now(datetime.timezone.utc), genuine))
                    sent[n] += 2
            if len(insiders) == 1:
                insiders.append(insider(ids["2"]))
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        for insider in insiders:
            insider.close()
        kill_run(proc, out)
    assert proc.returncode == 0, stderr[-2000:]
    assert len(insiders) == 2 and all(sent), f"the insiders published {sent} messages: the run ended first"
    assert str(insiders[0].zid()) != ids["2"] == str(insiders[1].zid())
    summary = json.loads(stdout)
    assert summary["status"] == "ok", summary["reasons"]
    src = review(out / "trace.mcap")["sources"]
    assert src["sessions"] == {r: [ids[r]] for r in src["sessions"]}, src["sessions"]
    assert set(src["sessions"]) >= {"0", "1", "2", "field", "recorder", "launcher"}
    assert src["foreign"] == {} and src["shared"] == {}


def test_a_keystore_made_before_the_live_role_still_serves_every_run_but_a_live_view(tmp_path):
    """A role beside the run (roster.ASIDE: the live view) is optional in a keystore: one made
    without it gives every other role its id and ACL, and only the live view is refused."""
    import json as _json

    from common.io.security import SecurityError, access_control, check_keystore, make_keystore, role_ids
    from common.roster import LIVE

    ks = make_keystore(tmp_path / "ks", "old", "peer")
    acl = _json.loads((ks / "acl.json").read_text())
    del acl["zids"][LIVE]
    acl["access_control"] = access_control("old", acl["zids"])
    (ks / "acl.json").write_text(_json.dumps(acl))
    (ks / f"{LIVE}.pem").unlink(missing_ok=True)
    ids = role_ids(ks)
    assert LIVE not in ids and {"launcher", "recorder", "field", "0", "1", "2"} <= set(ids)
    assert all(s["id"] != f"role-{LIVE}" for s in acl["access_control"]["subjects"])
    check_keystore(ks, ("launcher", "recorder", "field", "0", "1", "2"))
    with pytest.raises(SecurityError):
        check_keystore(ks, (LIVE,))

