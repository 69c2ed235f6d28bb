"""An insider holding one role's key against the role's Zenoh session id (issue 29, section 1).

Every role has a session id drawn when the keystore is made, and the ACL admits a role's
messages only from a peer with both the role's certificate (or password) and that id. Real
Zenoh sessions on loopback, random free ports, multicast scouting off: a session with agent 2's
key under another id gets nothing in, even with timestamps forged to agent 2's id; a second
session under agent 2's id is refused its link while agent 2 is linked, and one that takes the
id first keeps the genuine agent 2 out.
"""

import contextlib
import datetime
import json
import threading
import time

import pytest

from common import keys, messages
from common.io.security import ROLES, SecurityError, access_control, make_keystore, new_zid, role_ids
from common.io.transport import zenoh_config
from deploy.run.topology import free_ports
from tests.test_bad_input import RUN as INPROC_RUN
from tests.test_bad_input import inproc_trace  # noqa: F401 (a fixture: an in-process run's trace)

RUN = "insider-ids"
#: Wall seconds a message that should arrive is waited for (loopback: milliseconds).
ARRIVES_S = 5.0
#: Wall seconds one that must not arrive is given, after a later one that did.
SETTLE_S = 0.3


@pytest.fixture(scope="module")
def keystore(tmp_path_factory):
    return make_keystore(tmp_path_factory.mktemp("ks"), RUN)


def _open(ks, role, connect=(), listen=(), zid=None, mode="peer", auth="tls"):
    """A session with ``role``'s credentials, under the role's id or ``zid``."""
    import zenoh

    conf = zenoh_config(None, mode, list(connect), list(listen), ks, role, auth)  # (stamped: secure())
    if zid is not None:
        conf.insert_json5("id", json.dumps(zid))
    return zenoh.open(conf)


@contextlib.contextmanager
def _recorder(ks, key_expr):
    """A recorder's session listening on a free TLS port, with an inbox on ``key_expr``:
    ``(endpoint, session, inbox, opened)``; every session put in ``opened`` is closed after."""
    (port,) = free_ports(1)
    ep = f"tls/127.0.0.1:{port}"
    opened = []
    try:
        rec = _open(ks, "recorder", listen=[ep])
        opened.append(rec)
        yield ep, rec, _Inbox(rec, key_expr), opened
    finally:
        for s in reversed(opened):
            s.close()


class _Inbox:
    """What a subscriber got: (key, payload, the publisher's id from the sample's timestamp)."""

    def __init__(self, session, expr):
        self.got: list[tuple[str, bytes, str | None]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample):
        ts = sample.timestamp
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(), str(ts.get_id()) if ts else None))
            self.cond.notify_all()

    def wait_for(self, payload: bytes, timeout: float = ARRIVES_S) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not any(p == payload for _k, p, _s in self.got):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True


def _settle(inbox, session, key, tag, timeout=ARRIVES_S) -> bool:
    """Put ``tag`` on ``key`` until it arrives (the link and the subscription are up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.put(key, tag.encode())
        if inbox.wait_for(tag.encode(), 0.2):
            return True
    return False


def test_every_role_has_its_own_id_and_the_acl_binds_each_subject_to_it(keystore):
    ids = role_ids(keystore)
    assert set(ids) == set(ROLES) and len(set(ids.values())) == len(ROLES)
    assert all(len(z) == 32 and z[0] != "0" and int(z, 16) > 0 for z in ids.values())
    acl = json.loads((keystore / "acl.json").read_text())["access_control"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert all(subjects[f"role-{r}"]["zids"] == [ids[r]] and subjects[f"role-{r}"]["cert_common_names"] == [r]
               for r in ROLES)
    assert all(set(s) == {"id", "cert_common_names", "zids"} for s in acl["subjects"])  # never a name alone
    assert make_keystore(keystore.parent / "other", RUN) and role_ids(keystore.parent / "other") != ids
    # the password fallback's subjects are the same, by user name
    pw = access_control(RUN, ids, "usernames")
    assert all(set(s) == {"id", "usernames", "zids"} for s in pw["subjects"])


@pytest.mark.parametrize("damage,says", [
    (lambda doc: doc.pop("zids"), "no Zenoh session ids"),
    (lambda doc: doc["zids"].update({"2": "0" + doc["zids"]["2"][1:]}), "for role '2'"),
    (lambda doc: doc["zids"].update({"2": "xyz"}), "for role '2'"),
    (lambda doc: doc["zids"].update({"2": doc["zids"]["1"]}), "same Zenoh session id"),
])
def test_a_keystore_whose_roles_have_no_ids_of_their_own_is_refused(tmp_path, damage, says):
    ks = make_keystore(tmp_path / "ks", RUN)
    doc = json.loads((ks / "acl.json").read_text())
    damage(doc)
    (ks / "acl.json").write_text(json.dumps(doc))
    with pytest.raises(SecurityError, match=says):
        zenoh_config(None, "peer", [], [], ks, "2")


def test_a_session_with_a_roles_key_under_another_id_gets_nothing_in(keystore):
    """Agent 2's key, a fresh id: its states (plain, and with timestamps forged to the genuine
    agent 2's id) and its ``alive/2`` token never reach the recorder, and its subscriber gets
    nothing; the genuine agent 2's states do, under its assigned id."""
    import zenoh

    ids = role_ids(keystore)
    with _recorder(keystore, keys.run_root(RUN) + "/**") as (ep, rec, inbox, opened):
        alive: list[str] = []
        rec.liveliness().declare_subscriber(keys.all_alive(RUN), lambda s: alive.append(str(s.key_expr)))
        genuine = _open(keystore, "2", connect=[ep])
        opened.append(genuine)
        assert _settle(inbox, genuine, keys.state(RUN, "2"), "genuine-first"), "agent 2 never linked"
        insider = _open(keystore, "2", connect=[ep], zid=new_zid())
        opened.append(insider)
        deadline = time.monotonic() + ARRIVES_S  # linked: the recorder sees its id among its peers
        while str(insider.zid()) not in {str(z) for z in rec.info.peers_zid()} and time.monotonic() < deadline:
            time.sleep(0.02)
        assert str(insider.zid()) in {str(z) for z in rec.info.peers_zid()}, "the insider never linked"
        def forged_stamp():  # the genuine agent 2's id (anyone with the keystore's acl.json knows it)
            return zenoh.Timestamp(datetime.datetime.now(datetime.timezone.utc), bytes(genuine.zid()))

        assert str(forged_stamp().get_id()) == ids["2"]
        insider.liveliness().declare_token(keys.alive(RUN, "2"))
        overheard = _Inbox(insider, keys.run_root(RUN) + "/**")  # an agent may listen to the states: not it
        for _ in range(20):
            insider.put(keys.state(RUN, "2"), b"forged-plain")
            insider.put(keys.state(RUN, "2"), b"forged-stamped",
                        timestamp=forged_stamp())
            insider.put(keys.log(RUN, "2"), b"forged-log")
        genuine.put(keys.state(RUN, "2"), b"genuine-after")
        assert inbox.wait_for(b"genuine-after")
        time.sleep(SETTLE_S)
        with inbox.cond:
            got = list(inbox.got)
        assert {p for _k, p, _s in got} == {b"genuine-first", b"genuine-after"}, {p for _k, p, _s in got}
        assert {s for _k, _p, s in got} == {ids["2"]}
        assert alive == [], alive  # not even its token: a subject is a name and an id, never a name alone
        rec.put(keys.state(RUN, "0"), b"for-agents")  # (as if relayed: the recorder may send anything out)
        time.sleep(SETTLE_S)
        heard = {p for _k, p, _s in overheard.got} - {b"forged-plain", b"forged-stamped", b"forged-log"}  # (its own)
        assert heard == set(), heard  # nor anything out: its subscriber was refused


def test_a_second_session_under_a_roles_id_is_refused_its_link_while_the_role_is_linked(keystore):
    """Agent 2's key and agent 2's id, while agent 2 is linked: its open() returns (a peer's
    connect failures do not fail it), but with no link; nothing it puts arrives, and agent 2's
    link goes on."""
    ids = role_ids(keystore)
    with _recorder(keystore, keys.state(RUN, "2")) as (ep, rec, inbox, opened):
        genuine = _open(keystore, "2", connect=[ep])
        opened.append(genuine)
        assert _settle(inbox, genuine, keys.state(RUN, "2"), "genuine-first")
        twin = _open(keystore, "2", connect=[ep])
        opened.append(twin)
        assert str(twin.zid()) == ids["2"]
        for _ in range(20):
            twin.put(keys.state(RUN, "2"), b"twin")
        genuine.put(keys.state(RUN, "2"), b"genuine-after")
        assert inbox.wait_for(b"genuine-after")
        time.sleep(SETTLE_S)
        assert list(twin.info.peers_zid()) == []
        assert [str(z) for z in rec.info.peers_zid()] == [ids["2"]]
        assert all(p != b"twin" for _k, p, _s in inbox.got)


def test_a_session_that_takes_a_roles_id_first_keeps_the_role_out_and_gets_nothing_in_without_its_key(keystore):
    """Agent 1's key under agent 2's id, linked first: the genuine agent 2 gets no link (its run
    cannot start: never ``ok``), and what the squatter puts on either agent's keys is refused."""
    ids = role_ids(keystore)
    with _recorder(keystore, keys.run_root(RUN) + "/**") as (ep, rec, inbox, opened):
        squatter = _open(keystore, "1", connect=[ep], zid=ids["2"])
        opened.append(squatter)
        deadline = time.monotonic() + ARRIVES_S
        while not list(rec.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [str(z) for z in rec.info.peers_zid()] == [ids["2"]], "the squatter never linked"
        genuine = _open(keystore, "2", connect=[ep])
        opened.append(genuine)
        for _ in range(10):
            squatter.put(keys.state(RUN, "1"), b"squat-1")
            squatter.put(keys.state(RUN, "2"), b"squat-2")
        assert not _settle(inbox, genuine, keys.state(RUN, "2"), "genuine", timeout=1.5)
        assert list(genuine.info.peers_zid()) == [] and inbox.got == []
        squatter.close()
        opened.remove(squatter)
        # the id free again, the genuine agent 2 links (Zenoh retries its connect)
        assert _settle(inbox, genuine, keys.state(RUN, "2"), "genuine-later", timeout=15.0)
        assert {s for _k, _p, s in inbox.got} == {ids["2"]}


def test_through_the_router_with_passwords_a_roles_password_under_another_id_gets_nothing_in(tmp_path):
    """The router layout with ``auth="password"``: the router carries the ACL, its subjects are
    user names and ids; agent 2's password under another id is refused at the router."""
    ks = make_keystore(tmp_path / "ks", RUN, layout="router")
    ids = role_ids(ks)
    (port,) = free_ports(1)
    ep = f"tcp/127.0.0.1:{port}"
    opened = []
    try:
        router = _open(ks, "router", listen=[ep], mode="router", auth="password")
        opened.append(router)
        rec = _open(ks, "recorder", connect=[ep], mode="client", auth="password")
        opened.append(rec)
        inbox = _Inbox(rec, keys.run_root(RUN) + "/**")
        genuine = _open(ks, "2", connect=[ep], mode="client", auth="password")
        opened.append(genuine)
        assert _settle(inbox, genuine, keys.state(RUN, "2"), "genuine-first"), "agent 2 never reached the recorder"
        insider = _open(ks, "2", connect=[ep], mode="client", auth="password", zid=new_zid())
        opened.append(insider)
        for _ in range(20):
            insider.put(keys.state(RUN, "2"), b"forged")
        time.sleep(SETTLE_S)
        genuine.put(keys.state(RUN, "2"), b"genuine-after")
        assert inbox.wait_for(b"genuine-after")
        time.sleep(SETTLE_S)
        assert all(p != b"forged" for _k, p, _s in inbox.got)
        assert {s for _k, _p, s in inbox.got} == {ids["2"]}
    finally:
        for s in reversed(opened):
            s.close()


def test_a_role_opened_again_is_the_same_session_to_its_peers(keystore):
    """A role's process opened again after its first session closed (started by hand again,
    ``triseek start``; a keystore used again, ``triseek run --keystore``) opens under its role's
    id again: the first session and the second are one session on the role's keys."""
    ids = role_ids(keystore)
    with _recorder(keystore, keys.run_root(RUN) + "/**") as (ep, rec, inbox, opened):
        for attempt in ("first", "second"):
            field = _open(keystore, "field", connect=[ep])
            try:
                assert _settle(inbox, field, keys.diag(RUN, "field"), attempt), attempt
            finally:
                field.close()
        assert {s for _k, _p, s in inbox.got} == {ids["field"]}


def _judged_with_sources(scenario, tr0, sources: dict, zids: dict | None):
    import copy

    from common import roster
    from common.io.judge import judge, launch_outcome

    tr = copy.copy(tr0)
    tr.sources = {**tr0.sources, **sources}
    tr.service_diags = {**tr0.service_diags,
                        roster.LAUNCHER: launch_outcome("finished", None, [], 1.0, None, None, zids)}
    return judge(tr, scenario, ideal=False)


def test_the_judge_fails_a_run_whose_roles_keys_carried_a_session_not_given_to_it(inproc_trace):
    """The launcher says each role's id (``zenoh_ids``); a session on a role's keys with another
    id means the ACL did not hold: ``failed``, naming the role and both ids. The same trace with
    only the given ids, or with no ids said (an ``--insecure`` run), is not judged on them."""
    scenario, tr0 = inproc_trace
    state2 = keys.state(INPROC_RUN, "2")
    given = {r: new_zid() for r in ROLES}
    ok = _judged_with_sources(scenario, tr0, {state2: {given["2"]}}, given)
    assert not any("Zenoh session" in r for r in ok.reasons), ok.reasons
    stranger = new_zid()
    for zids in (None, {}):
        v = _judged_with_sources(scenario, tr0, {state2: {stranger}}, zids)
        assert not any("not agent 2's own" in r for r in v.reasons), v.reasons
    bad = _judged_with_sources(scenario, tr0, {state2: {given["2"], stranger}}, given)
    assert bad.status == "failed"
    assert f"a Zenoh session not agent 2's own (id {stranger}, not {given['2']}) published on agent 2's keys" \
        in bad.reasons, bad.reasons
    alone = _judged_with_sources(scenario, tr0, {state2: {stranger}}, given)  # one session, but not the given one
    assert alone.status == "failed" and any("not agent 2's own" in r for r in alone.reasons), alone.reasons
