"""Bare Zenoh, the baseline of every distributed figure: a ping-pong between two processes
(:func:`ping_pong`) and a run's traffic at a run's pace with none of triseek's code
(:func:`raw_run`). Their second processes are this module run as
``python -m deploy.bench.bare --pong ...`` and ``--raw ...``."""

from __future__ import annotations

import json
import queue
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import keys, messages, roster


def _pong_main(argv: list[str]) -> int:
    """``python -m deploy.bench.bare --pong PING PONG ENDPOINT``: echo every sample on PING to PONG."""
    import zenoh

    from common.io.proc import CpuSpan, close_session
    from common.io.transport import ZenohTransport, zenoh_config

    ping_key, pong_key, endpoint = argv
    session = zenoh.open(zenoh_config(None, "peer", [endpoint], []))
    transport = ZenohTransport(session)
    transport.declare_publisher(pong_key)
    transport.subscribe(ping_key, lambda _k, payload: transport.publish(pong_key, payload))
    # a bare queryable, as the field service's (a sample-sized reply): its CPU from the first
    # query answered to the last
    reply = messages.encode(messages.FieldSample(roster.FIELD, 1, 0.1, (100.0, 100.0), 999.0, time.time()))
    served = CpuSpan()

    def on_query(query) -> None:
        query.reply(query.key_expr, reply)
        served.mark()

    queryable = session.declare_queryable(keys.bench("query"), on_query)
    token = session.liveliness().declare_token(keys.bench("alive/pong"))
    done = threading.Event()
    transport.subscribe(keys.bench("stop"), lambda _k, _p: done.set())
    done.wait(120)
    if served.n > 1:
        transport.publish(keys.bench("served"), json.dumps({"queries": served.n, "cpu_s": served.cpu_s}).encode())
    queryable.undeclare()
    token.undeclare()
    transport.undeclare_all()
    close_session(session)
    return 0


def ping_pong(samples: int = 2000) -> dict:
    """One-way latency (RTT / 2) of Zenoh pub/sub between two processes, state-sized payloads,
    and the pinging process's CPU per round trip (one put and one received sample, each with its
    thread wake-up: the least a message can cost a triseek process on this host); then as many
    queries to a bare queryable in the other process, and the CPU per query on either side (the
    least a field query can cost the agent and the field service)."""
    import zenoh

    from common.io.proc import close_session
    from common.io.transport import ZenohTransport, zenoh_config
    from deploy.run.topology import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(zenoh_config(None, "peer", [], [endpoint]))
    transport = ZenohTransport(session)
    got = threading.Event()
    alive = threading.Event()
    transport.subscribe(keys.bench("pong"), lambda _k, _p: got.set())
    sub = session.liveliness().declare_subscriber(keys.bench("alive/*"), lambda s: alive.set(), history=True)
    proc = subprocess.Popen([sys.executable, "-m", "deploy.bench.bare", "--pong", keys.bench("ping"),
                             keys.bench("pong"), endpoint], stdin=subprocess.DEVNULL)
    try:
        if not alive.wait(30):
            raise RuntimeError("pong process not alive after 30 s")
        payload = messages.encode(messages.State(roster.LEADER, 1, 1, 0.1, (100.0, 100.0), 999.0, None, time.time()))
        transport.declare_publisher(keys.bench("ping"))
        rtts = []
        cpu0 = None
        for i in range(samples + 50):
            if i == 50:  # warm-up over
                cpu0 = time.process_time()
            got.clear()
            t0 = time.perf_counter()
            transport.publish(keys.bench("ping"), payload)
            if not got.wait(1.0):
                continue
            if i >= 50:  # warm-up
                rtts.append(time.perf_counter() - t0)
        cpu_s = time.process_time() - cpu0
        served = queue.SimpleQueue()
        transport.subscribe(keys.bench("served"), lambda _k, payload: served.put(json.loads(payload)))
        query = messages.encode(messages.FieldQuery(roster.LEADER, 1, 0.1, (100.0, 100.0), time.time()))
        for _ in range(50):  # warm-up
            transport.query(keys.bench("query"), query, 5.0)
        q0 = time.process_time()
        for _ in range(samples):
            if transport.query(keys.bench("query"), query, 5.0) is None:
                raise RuntimeError("the bench queryable did not answer within 5 s")
        query_cpu_s = time.process_time() - q0
        transport.publish(keys.bench("stop"), b"")
        answer = served.get(timeout=10)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        sub.undeclare()
        transport.undeclare_all()
        close_session(session)
    one_way = np.array(rtts) / 2
    return {"p50_s": float(np.percentile(one_way, 50)), "p99_s": float(np.percentile(one_way, 99)),
            "samples": len(rtts), "cpu_ms_per_round_trip": 1e3 * cpu_s / samples,
            "query_cpu_ms_querier": 1e3 * query_cpu_s / samples,
            # from the first answer to the last: one query fewer than answered
            "query_cpu_ms_queryable": 1e3 * answer["cpu_s"] / (answer["queries"] - 1)}


#: The run id of the bare skeleton run (:func:`raw_run`): its keystore and ACL are a run's.
RAW_RUN_ID = "bench-raw"
#: The skeleton's processes, in start order (each connects to those before it, as in a run).
RAW_ROLES = (roster.FIELD, roster.RECORDER, *roster.AGENTS)
#: Wall seconds a skeleton process may take to be linked to the others (imports, TLS, the mesh).
RAW_LINK_TIMEOUT_S = 60.0
#: Wall seconds between the last process linked and the first step.
RAW_START_AFTER_S = 0.5
#: Chained (``period_s`` 0, as on the lockstep clock): wall seconds an agent waits for its peers'
#: states of a step, or for its query's reply, before it counts the step late and goes on.
RAW_CHAIN_WAIT_S = 10.0
#: Chained: the longest a whole skeleton run may take (wall s).
RAW_CHAIN_LIMIT_S = 300.0
#: Chained: how long (wall s) a process that is done stays up, its last messages on their way.
RAW_CHAIN_LINGER_S = 0.2


def _raw_main(argv: list[str]) -> int:
    """``python -m deploy.bench.bare --raw ROLE SETUP_JSON``: one process of the bare skeleton run
    (:func:`raw_run`). An agent steps on the wall grid: its state put, its peers' two states
    taken by a bare callback (waited for until the next step), one field query; chained (period
    0), each step as soon as the last one's peer states and reply are in. The field service
    answers with a sample-sized reply; the recorder takes every state. Each prints what it
    measured as JSON on stdout."""
    import zenoh

    from common.io.proc import WALL_PRIORITY, CpuSpan, ask_realtime, close_session, current_scheduling
    from common.io.transport import zenoh_config

    role, setup = argv[0], json.loads(argv[1])
    period, steps, warm = setup["period_s"], setup["steps"], setup["warm_up"]
    if role != roster.RECORDER:  # as in a wall run: agents and field service ask, the recorder does not
        ask_realtime(WALL_PRIORITY)
    session = zenoh.open(zenoh_config(setup["config"], "peer", setup["connect"][role], [setup["listen"][role]],
                                      setup["keystore"] or None, role))
    run, out = RAW_RUN_ID, {"role": role, "scheduling": current_scheduling()}
    entities: list = []
    seen: set[str] = set()
    linked = threading.Event()

    def on_alive(sample) -> None:  # the others' tokens: each declared once its entities were
        seen.add(keys.role_of(str(sample.key_expr)))
        if seen >= set(RAW_ROLES) - {role}:
            linked.set()

    if role == roster.FIELD:
        reply = messages.encode(messages.FieldSample(roster.FIELD, 1, 0.1, (100.0, 100.0), 999.0, time.time()))
        served = CpuSpan()

        def on_query(query) -> None:
            query.reply(query.key_expr, reply)
            served.mark()

        entities.append(session.declare_queryable(keys.field_sample(run), on_query))
    elif role == roster.RECORDER:
        taken = [0]

        def on_state(sample) -> None:
            sample.payload.to_bytes()
            taken[0] += 1

        entities.append(session.declare_subscriber(keys.all_states(run), on_state))
    else:
        cond = threading.Condition()
        held: dict[int, int] = {}  # step -> peer states taken
        delays: list[float] = []

        def on_state(sample) -> None:  # what an agent's receive costs before our code: a bare callback
            recv = time.time()
            _sender, step, wall = messages.peek(sample.payload.to_bytes())
            with cond:
                if step >= warm:
                    delays.append(recv - wall)
                held[step] = held.get(step, 0) + 1
                cond.notify()

        for peer in roster.AGENTS:  # as an agent: its two peers' states, not its own
            if peer != role:
                entities.append(session.declare_subscriber(keys.state(run, peer), on_state))
        pub = session.declare_publisher(keys.state(run, role), congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        entities.append(pub)
    # the token last, as in a run: a peer that sees it sees this process's subscribers and queryable
    entities.append(session.liveliness().declare_subscriber(keys.all_alive(run), on_alive, history=True))
    entities.append(session.liveliness().declare_token(keys.alive(run, role)))
    # as a run's launcher does, the parent starts the steps once every process is linked to the
    # others: it says when on stdin, after each has said so on stdout
    if not linked.wait(RAW_LINK_TIMEOUT_S):
        raise SystemExit(f"{role}: not linked to {sorted(set(RAW_ROLES) - {role} - seen)} "
                         f"within {RAW_LINK_TIMEOUT_S:g} s")
    print(json.dumps({"linked": role}), flush=True)
    start = float(sys.stdin.readline())
    chained = period == 0
    # the agents' last step, their last query and a margin; chained, until all of it is in
    end = start + (RAW_CHAIN_LIMIT_S if chained else (steps + 2) * period + 3.0)
    if role == roster.FIELD:
        _idle_until(end, (lambda: served.n >= len(roster.AGENTS) * steps) if chained else None)
        if chained:
            time.sleep(RAW_CHAIN_LINGER_S)
        out.update(queries=served.n, cpu_ms_per_query=served.ms_per_call())
    elif role == roster.RECORDER:
        _idle_until(end, (lambda: taken[0] >= len(roster.AGENTS) * steps) if chained else None)
        out.update(states=taken[0])
    else:
        start_mono = time.monotonic() + (start - time.time())
        late = cpu0 = replies = 0
        wall0 = start_mono
        for k in range(steps):
            if k == warm:
                cpu0, wall0 = time.process_time(), time.monotonic()
            pause = start_mono + k * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            pub.put(messages.encode(messages.State(role, k, k, 0.1 * k, (100.0, 100.0), 999.0, None, time.time())))
            wait = RAW_CHAIN_WAIT_S if chained else max(0.0, start_mono + (k + 1) * period - time.monotonic())
            with cond:
                on_time = cond.wait_for(lambda: held.get(k, 0) >= 2, wait)
            # late as an agent counts it: the step's states not all in, or its work not done, by
            # its deadline (the next step's measurement may still come after it); chained, a
            # step whose states did not all come within the wait, the warm-up's too
            overdue = not chained and time.monotonic() > start_mono + (k + 1) * period
            late += int((chained or k >= warm) and (not on_time or overdue))
            query = messages.encode(messages.FieldQuery(role, k + 1, 0.1 * (k + 1), (100.0, 100.0), time.time()))
            for r in session.get(keys.field_sample(run), payload=query, timeout=wait if chained else max(period, 0.1)):
                if r.ok is not None:
                    r.ok.payload.to_bytes()
                    replies += 1
                    break
        cpu_ms = 1e3 * (time.process_time() - cpu0) / (steps - warm)
        wall_ms = 1e3 * (time.monotonic() - wall0) / (steps - warm)  # chained: a step's wall time, as the CPU's
        with cond:  # the peers' last states (a slow peer's are its slowest deliveries: kept)
            cond.wait_for(lambda: held.get(steps - 1, 0) >= 2, 2.0)
            out.update(cpu_ms_per_step=cpu_ms, late_steps=late, delays=list(delays), replies=replies,
                       wall_ms_per_step=wall_ms)
        # peers still taking our last state
        time.sleep(RAW_CHAIN_LINGER_S if chained else max(0.0, start + (steps + 1) * period - time.time()))
    print(json.dumps(out), flush=True)
    for e in reversed(entities):
        e.undeclare()
    close_session(session)
    return 0


def _idle_until(end: float, done=None) -> None:
    """Sleep until the Unix time ``end``, or until ``done()`` holds, looking every 50 ms; without
    ``done``, in one sleep (a paced baseline wakes for nothing of its own)."""
    if done is None:
        time.sleep(max(0.0, end - time.time()))
        return
    while time.time() < end and not done():
        time.sleep(min(0.05, max(0.0, end - time.time())))


def _start_when_linked(procs: dict, timeout_s: float) -> None:
    """Wait until every skeleton process says it is linked (a line on its stdout), then tell them
    all the start's wall time (a line on their stdin)."""
    deadline = time.monotonic() + timeout_s
    for r, p in procs.items():
        ready, _, _ = select.select([p.stdout], [], [], max(0.0, deadline - time.monotonic()))
        line = p.stdout.readline() if ready else ""
        if not line:
            raise RuntimeError(f"the bare skeleton run's {roster.process_name(r)} was not linked to the others "
                               f"within {timeout_s:g} s (exit {p.poll()})")
    start = time.time() + RAW_START_AFTER_S
    for p in procs.values():
        p.stdin.write(f"{start!r}\n")
        p.stdin.flush()


def raw_run(period_s: float, steps: int = 1000, secure: bool = True, warm_up: int = 50) -> dict:
    """The baseline for a wall run's delivery and CPU: bare Zenoh doing a run's traffic at the
    run's pace -- three agent processes that each put a state every ``period_s``, take their two
    peers' with a bare callback and query a bare field-service process once per step, and a
    recorder process taking every state -- with a run's Zenoh configuration (``peer.json5``, the
    same mesh), mutual TLS with a run's keystore and ACL (``secure``) and the same scheduling,
    and none of triseek's code. Delivery: receive time minus the sender's stamp, as the agents
    count it, after ``warm_up`` steps; CPU: an agent process's per step after ``warm_up`` steps
    (a run's agents count from their first), the field service's per query from its first
    answer to its last (as a run's). ``period_s`` 0: chained, as on the lockstep clock -- each
    step as soon as the peers' states and the reply of the last one are in -- and the steps'
    wall time (the slowest agent's, per step) is the lockstep clock's floor."""
    from common.io.security import make_keystore
    from deploy.run.topology import plan

    with tempfile.TemporaryDirectory(prefix="triseek-bench-keys-") as tmp:
        keystore = make_keystore(Path(tmp) / "keys", RAW_RUN_ID) if secure else None
        topo = plan("peer", RAW_ROLES, keystore)
        eps = topo.endpoints
        setup = {"config": str(eps[roster.FIELD].zenoh_config), "keystore": str(keystore or ""),
                 "listen": {r: eps[r].listen[0] for r in RAW_ROLES}, "connect": {r: list(eps[r].connect) for r in RAW_ROLES},
                 "period_s": period_s, "steps": steps + warm_up, "warm_up": warm_up}
        procs: dict = {}
        outs = {}
        try:
            for r in RAW_ROLES:
                procs[r] = subprocess.Popen([sys.executable, "-m", "deploy.bench.bare", "--raw", r, json.dumps(setup)],
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            _start_when_linked(procs, RAW_LINK_TIMEOUT_S + 30)
            span = RAW_CHAIN_LIMIT_S if period_s == 0 else (steps + warm_up) * period_s
            limit = time.monotonic() + RAW_START_AFTER_S + span + 60
            for r, p in procs.items():
                try:
                    outs[r] = p.communicate(timeout=max(1.0, limit - time.monotonic()))[0]
                except subprocess.TimeoutExpired:
                    pace = "chained" if period_s == 0 else f"every {period_s:g} s"
                    raise RuntimeError(f"the bare skeleton run's {roster.process_name(r)} did not finish "
                                       f"({steps + warm_up} steps {pace})") from None
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait(5)
    got = {}
    for r, text in outs.items():
        try:
            got[r] = json.loads(text)
        except ValueError:
            raise RuntimeError(f"the bare skeleton run's {roster.process_name(r)} ended without its numbers "
                               f"(exit {procs[r].returncode})") from None
    delays = np.array([d for a in roster.AGENTS for d in got[a]["delays"]])
    if not len(delays) or got[roster.FIELD]["queries"] < 2:
        raise RuntimeError(f"the bare skeleton run delivered nothing: {got}")
    sent = len(roster.AGENTS) * (steps + warm_up)  # states, and queries, each sent
    out = {"period_s": period_s, "secure": secure, "steps": steps, "samples": len(delays),
           "scheduling": got[roster.AGENTS[0]]["scheduling"],
           "p50_s": float(np.percentile(delays, 50)), "p99_s": float(np.percentile(delays, 99)),
           "agent_cpu_ms_per_step": float(np.median([got[a]["cpu_ms_per_step"] for a in roster.AGENTS])),
           "late_steps": sum(got[a]["late_steps"] for a in roster.AGENTS),
           "field_queries": got[roster.FIELD]["queries"],
           "field_cpu_ms_per_query": got[roster.FIELD]["cpu_ms_per_query"],
           "recorder_states": got[roster.RECORDER]["states"],
           # states a peer (after the warm-up) or the recorder did not take, replies an agent did not get
           "messages_missing": (2 * len(roster.AGENTS) * steps - len(delays) + sent - got[roster.RECORDER]["states"]
                                + sent - sum(got[a]["replies"] for a in roster.AGENTS))}
    if period_s == 0:  # chained: the slowest agent's wall time a step after the warm-up (paced, it is the period)
        out["wall_ms_per_step"] = max(got[a]["wall_ms_per_step"] for a in roster.AGENTS)
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--pong":
        sys.exit(_pong_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "--raw":
        sys.exit(_raw_main(sys.argv[2:]))
    raise SystemExit("usage: python -m deploy.bench.bare --pong PING PONG ENDPOINT | --raw ROLE SETUP_JSON "
                     "(internal; see triseek bench)")
