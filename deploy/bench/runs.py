"""``triseek bench``: speed of the core, each figure next to a baseline measured in the same run.

The machines are shared and noisy, so these are reported, never asserted in tests.
"""

from __future__ import annotations

import json
import math
import queue
import statistics
import time
from pathlib import Path

import numpy as np

from common import keys, messages, roster
from common.io.clock import wall_span
from common.scenario import with_overrides
from deploy.catalog import SWEEPS_DIR, load


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_core(quick: bool = False) -> dict:
    """Ideal solve (2000 s), batch RK4 (10000 runs x 500 s at dt 0.05), LMI solve time."""
    from common import ideal, theory

    scenario = load("paper-field1")
    repeats = 3 if quick else 7

    # ideal: solve_ivp time; baseline = the same number of right-hand-side calls made directly
    runs = [ideal.simulate(scenario, duration=2000.0) for _ in range(repeats)]
    solve_s = statistics.median(r.solve_s for r in runs)
    rhs = ideal.closed_loop_rhs(scenario.field, scenario.formation, scenario.gains)
    state = scenario.initial.reshape(6)
    nfev = runs[0].n_rhs
    rhs_s = _median_time(lambda: [rhs(0.0, state) for _ in range(nfev)], repeats)

    # batch: ns per system-step; baseline = the 12 exp() calls per step (4 RK4 stages x 3 agents)
    n, duration, dt = (2000, 100.0, 0.05) if quick else (10000, 500.0, 0.05)
    initial = ideal.random_initial_conditions(scenario, n, seed=0, spread=1.0)
    batch = ideal.simulate_batch(scenario, initial, duration, dt)
    ns_step = batch.wall_s / (n * batch.steps) * 1e9
    buf = np.random.default_rng(0).random(3 * n)
    exp_s = _median_time(lambda: [np.exp(buf) for _ in range(4)], 200)
    ns_exp = exp_s / n * 1e9

    # bound: a fresh LmiSolver each time, so cvxpy's compilation is included
    hess = scenario.field.hessian(scenario.source)
    k = scenario.gains
    clarabel = []

    def one_solve():
        solver = theory.LmiSolver(hess, k.k0, k.k1, k.k2)
        res = solver.solve(2 * 0.01 * k.k0, 0.01)
        clarabel.append(solver.last_solver_s)
        if not res.feasible:
            raise RuntimeError(f"the benchmark's LMI should be feasible; the solver says {res.status}")

    lmi_s = _median_time(one_solve, 5 if quick else 21)
    return {
        "ideal_2000s_solve_ms": solve_s * 1e3,
        "ideal_rhs_only_ms": rhs_s * 1e3,
        "ideal_solve_over_rhs": solve_s / rhs_s,
        "batch_runs": n,
        "batch_duration_s": duration,
        "batch_ns_per_system_step": ns_step,
        "batch_exp_baseline_ns_per_system_step": ns_exp,
        "batch_over_exp_baseline": ns_step / ns_exp,
        "bound_solve_median_ms": lmi_s * 1e3,
        "bound_clarabel_only_median_ms": statistics.median(clarabel) * 1e3,
        "bound_over_clarabel": lmi_s / statistics.median(clarabel),
    }


# -- distributed ----------------------------------------------------------------------------


def _pong_main(argv: list[str]) -> int:
    """``python -m deploy.bench.runs --pong PING PONG ENDPOINT``: echo every sample on PING to PONG."""
    import threading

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
    import subprocess
    import sys
    import threading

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
    proc = subprocess.Popen([sys.executable, "-m", "deploy.bench.runs", "--pong", keys.bench("ping"),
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


def _raw_main(argv: list[str]) -> int:
    """``python -m deploy.bench.runs --raw ROLE SETUP_JSON``: one process of the bare skeleton run
    (:func:`raw_run`). An agent steps on the wall grid: its state put, its peers' two states
    taken by a bare callback (waited for until the next step), one field query; the field service
    answers with a sample-sized reply; the recorder takes every state. Each prints what it
    measured as JSON on stdout."""
    import threading

    import zenoh

    from common.io.proc import CpuSpan, ask_realtime, close_session, current_scheduling
    from common.io.transport import zenoh_config

    role, setup = argv[0], json.loads(argv[1])
    start, period, steps, warm = setup["start_wall"], setup["period_s"], setup["steps"], setup["warm_up"]
    if role != roster.RECORDER:  # as in a wall run: agents and field service ask, the recorder does not
        ask_realtime()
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

    end = start + (steps + 2) * period + 3.0  # the agents' last step, their last query and a margin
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
    if role == roster.FIELD:
        time.sleep(max(0.0, end - time.time()))
        out.update(queries=served.n, cpu_ms_per_query=served.ms_per_call())
    elif role == roster.RECORDER:
        time.sleep(max(0.0, end - time.time()))
        out.update(states=taken[0])
    else:
        if not linked.wait(max(0.0, start - time.time())):
            raise SystemExit(f"agent {role}: not linked to {sorted(set(RAW_ROLES) - {role} - seen)} by the start")
        start_mono = time.monotonic() + (start - time.time())
        late = cpu0 = 0
        for k in range(steps):
            if k == warm:
                cpu0 = time.process_time()
            pause = start_mono + k * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            pub.put(messages.encode(messages.State(role, k, k, 0.1 * k, (100.0, 100.0), 999.0, None, time.time())))
            with cond:
                on_time = cond.wait_for(lambda: held.get(k, 0) >= 2, max(0.0, start_mono + (k + 1) * period - time.monotonic()))
            # late as an agent counts it: the step's states not all in, or its work not done, by
            # its deadline (the next step's measurement may still come after it)
            late += int(k >= warm and (not on_time or time.monotonic() > start_mono + (k + 1) * period))
            query = messages.encode(messages.FieldQuery(role, k + 1, 0.1 * (k + 1), (100.0, 100.0), time.time()))
            for r in session.get(keys.field_sample(run), payload=query, timeout=max(period, 0.1)):
                if r.ok is not None:
                    r.ok.payload.to_bytes()
                    break
        cpu_ms = 1e3 * (time.process_time() - cpu0) / (steps - warm)
        with cond:  # the peers' last states (a slow peer's are its slowest deliveries: kept)
            cond.wait_for(lambda: held.get(steps - 1, 0) >= 2, 2.0)
            out.update(cpu_ms_per_step=cpu_ms, late_steps=late, delays=list(delays))
        time.sleep(max(0.0, start + (steps + 1) * period - time.time()))  # peers still taking our last state
    print(json.dumps(out), flush=True)
    for e in reversed(entities):
        e.undeclare()
    close_session(session)
    return 0


def raw_run(period_s: float, steps: int = 1000, secure: bool = True, warm_up: int = 50) -> dict:
    """The baseline for a wall run's delivery and CPU: bare Zenoh doing a run's traffic at the
    run's pace -- three agent processes that each put a state every ``period_s``, take their two
    peers' with a bare callback and query a bare field-service process once per step, and a
    recorder process taking every state -- with a run's Zenoh configuration (``peer.json5``, the
    same mesh), mutual TLS with a run's keystore and ACL (``secure``) and the same scheduling,
    and none of triseek's code. Delivery: receive time minus the sender's stamp, as the agents
    count it, after ``warm_up`` steps; CPU: an agent process's per step after ``warm_up`` steps
    (a run's agents count from their first), the field service's per query from its first
    answer to its last (as a run's)."""
    import subprocess
    import sys
    import tempfile

    from common.io.security import make_keystore
    from deploy.run.topology import plan

    with tempfile.TemporaryDirectory(prefix="triseek-bench-keys-") as tmp:
        keystore = make_keystore(Path(tmp) / "keys", RAW_RUN_ID) if secure else None
        topo = plan("peer", RAW_ROLES, keystore)
        eps = topo.endpoints
        setup = {"config": str(eps[roster.FIELD].zenoh_config), "keystore": str(keystore or ""),
                 "listen": {r: eps[r].listen[0] for r in RAW_ROLES}, "connect": {r: list(eps[r].connect) for r in RAW_ROLES},
                 "period_s": period_s, "steps": steps + warm_up, "warm_up": warm_up,
                 "start_wall": time.time() + 5.0}  # imports, sessions and the mesh's links first
        procs: dict = {}
        outs = {}
        try:
            for r in RAW_ROLES:
                procs[r] = subprocess.Popen([sys.executable, "-m", "deploy.bench.runs", "--raw", r, json.dumps(setup)],
                                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
            limit = time.monotonic() + 5.0 + (steps + warm_up) * period_s + 60
            for r, p in procs.items():
                try:
                    outs[r] = p.communicate(timeout=max(1.0, limit - time.monotonic()))[0]
                except subprocess.TimeoutExpired:
                    raise RuntimeError(f"the bare skeleton run's {roster.process_name(r)} did not finish "
                                       f"({steps + warm_up} steps every {period_s:g} s)") from None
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
    return {"period_s": period_s, "secure": secure, "steps": steps, "samples": len(delays),
            "scheduling": got[roster.AGENTS[0]]["scheduling"],
            "p50_s": float(np.percentile(delays, 50)), "p99_s": float(np.percentile(delays, 99)),
            "agent_cpu_ms_per_step": float(np.median([got[a]["cpu_ms_per_step"] for a in roster.AGENTS])),
            "late_steps": sum(got[a]["late_steps"] for a in roster.AGENTS),
            "field_queries": got[roster.FIELD]["queries"],
            "field_cpu_ms_per_query": got[roster.FIELD]["cpu_ms_per_query"],
            "recorder_states": got[roster.RECORDER]["states"]}


def sleep_stalls(seconds: float = 10.0) -> dict:
    """How often this machine stalls a plain 1 ms sleep by more than 10 ms (a property of the VM)."""
    over = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t0 = time.perf_counter()
        time.sleep(0.001)
        over.append(time.perf_counter() - t0 - 0.001)
    over = np.array(over)
    return {"seconds": seconds, "stalls_over_10ms": int((over > 0.01).sum()), "max_stall_s": float(over.max())}


def wake_penalty(samples: int = 500) -> dict:
    """What this host does to code that has just woken: thread CPU of one small call, hot (back to
    back) and right after a 1 ms and a 3 ms sleep, for pure Python and for a tiny numpy call. On
    a VM whose idle CPU halts, code woken from a sleep runs far slower than hot code -- every
    message of a wall run wakes a sleeping process, so this is the host's share of its CPU."""
    x = np.array((90.0, 95.0))
    calls = {"python": lambda: sum(range(50)), "numpy": lambda: np.exp(-x * x)}
    out = {}
    for name, fn in calls.items():
        row = {}
        for label, pause in (("hot_us", 0.0), ("after_1ms_us", 0.001), ("after_3ms_us", 0.003)):
            total = 0.0
            for _ in range(samples):
                if pause:
                    time.sleep(pause)
                t0 = time.thread_time()
                fn()
                total += time.thread_time() - t0
            row[label] = 1e6 * total / samples
        out[name] = row
    return out


class ThreadCPU:
    """Samples the CPU time of every thread of a run's children (``processes.json`` in
    ``out``) twice a second while the run goes, keeping each thread's last reading: where an
    agent's CPU goes -- its Python main thread, its other Python threads (zenoh-python's callback
    dispatch, ours) and Zenoh's own Rust threads (named ``rx-*``, ``net-*``, ``acc-*``, ``tx-*``)."""

    def __init__(self, out):
        import threading

        self.out = out
        self.last: dict[tuple[str, int], tuple[str, bool, float]] = {}  # (role, tid) -> (name, main, cpu s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="thread-cpu")

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5.0)

    def _loop(self) -> None:
        import json
        import os

        tick = os.sysconf("SC_CLK_TCK")
        while not self._stop.wait(0.5):
            try:
                children = json.loads((self.out / "processes.json").read_text())
            except (OSError, ValueError):
                continue
            for c in children:
                pid = c["pid"]
                try:
                    tids = os.listdir(f"/proc/{pid}/task")
                except OSError:
                    continue
                for tid in tids:
                    try:
                        stat = open(f"/proc/{pid}/task/{tid}/stat").read()
                    except OSError:
                        continue
                    name = stat[stat.index("(") + 1:stat.rindex(")")]
                    fields = stat[stat.rindex(")") + 2:].split()
                    self.last[(c["role"], int(tid))] = (name, int(tid) == pid, (int(fields[11]) + int(fields[12])) / tick)

    def by_role(self, steps: int) -> dict:
        """Per agent, ms of CPU per step in each group of threads."""
        out: dict = {}
        for (role, _tid), (name, main, cpu) in self.last.items():
            if not roster.is_agent(role):
                continue
            group = "main" if main else ("python" if name.startswith("python") else "zenoh")
            row = out.setdefault(role, {"main": 0.0, "python": 0.0, "zenoh": 0.0})
            row[group] += 1e3 * cpu / steps
        return {r: {k: round(v, 3) for k, v in row.items()} for r, row in sorted(out.items())}


def run_lockstep(quick: bool = False) -> dict:
    """The lockstep clock's speed: paper-field1 (500 s; 100 s with ``quick``) as real processes on
    virtual time, against the in-process engine running the same scenario in the same benchmark;
    the agents' CPU per step; and whether the two agree (they must, bit for bit)."""
    import tempfile
    from pathlib import Path

    from agents.inproc import run_inproc
    from common.io.trace import read_trace
    from deploy.run.launcher import Launcher, prepare

    baseline = ping_pong(500 if quick else 2000)
    scenario = load("paper-field1")
    duration = 100.0 if quick else scenario.run.duration
    t0 = time.perf_counter()
    ref = run_inproc(with_overrides(scenario, {"run.duration": duration}))
    inproc_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        out = Path(tmp) / "lockstep"
        sc, path = prepare(scenario, out, {"run.clock": "lockstep", "run.duration": duration})
        with ThreadCPU(out) as threads:
            summary = Launcher(sc, path, out, log=lambda m: None).run().summary
        trace = read_trace(out / "trace.mcap")
        same = all(np.array_equal(np.array(st.position), ref.positions[k, i])
                   for i, r in enumerate(roster.AGENTS) for k, st in trace.states[r].items())
    steps = int(round(duration / scenario.run.dt))
    wall = summary["lockstep"]["lockstep_wall_s"]
    return {
        "duration_s": duration, "steps": steps, "status": summary["status"],
        "lockstep_wall_s": wall, "lockstep_real_time_factor": duration / wall, "lockstep_steps_per_s": steps / wall,
        "inproc_wall_s": inproc_s, "inproc_steps_per_s": steps / inproc_s, "lockstep_over_inproc_time": wall / inproc_s,
        "supersteps": summary["lockstep"]["supersteps"], "launch_to_alive_s": summary["launch_to_alive_s"],
        "agent_cpu_ms_per_step": summary["cpu_ms_per_step"],
        # the same CPU by thread group (sampled, so a little under the total): the Python main
        # thread, the other Python threads, and Zenoh's own (Rust) threads
        "agent_cpu_ms_per_step_by_thread": threads.by_role(steps),
        "field_cpu_ms_per_query": summary["field_cpu_ms_per_query"],
        "raw_pingpong_cpu_ms_per_round_trip": baseline["cpu_ms_per_round_trip"],
        "agent_step_over_round_trip_cpu": _median_cpu(summary) / baseline["cpu_ms_per_round_trip"],
        # a bare Zenoh query between two processes, as the agents' field query: the querier's and
        # the queryable's CPU, and the field service's CPU per query against the bare queryable's
        "raw_query_cpu_ms_querier": baseline["query_cpu_ms_querier"],
        "raw_query_cpu_ms_queryable": baseline["query_cpu_ms_queryable"],
        "field_query_over_raw_queryable_cpu": (summary["field_cpu_ms_per_query"] or math.nan)
                                              / baseline["query_cpu_ms_queryable"],
        "bit_identical_to_inproc": bool(same),
    }


def _median_of(runs: list[dict], key: str) -> float | None:
    values = [r[key] for r in runs if r.get(key)]
    return float(np.median(values)) if values else None


def host_steal(since: tuple[int, int] | None = None):
    """The hypervisor's share of this VM's CPU time (``steal`` in ``/proc/stat``): with no
    argument, the counters now; with the counters of an earlier call, the fraction of CPU time
    stolen since then (the host, measured beside a run: stolen time slows every process of it)."""
    fields = [int(v) for v in open("/proc/stat").readline().split()[1:]]
    now = (fields[7] if len(fields) > 7 else 0, sum(fields[:8]))
    if since is None:
        return now
    total = now[1] - since[1]
    return (now[0] - since[0]) / total if total > 0 else 0.0


def _median_cpu(summary: dict) -> float:
    cpu = summary["cpu_ms_per_step"]
    return float(np.median(list(cpu.values()))) if cpu else float("nan")


def run_security(quick: bool = False) -> dict:
    """What mutual TLS and the ACL cost: the same runs secured (the default) and ``--insecure``,
    alternating, in this benchmark: paper-field1 on the lockstep clock (wall time, CPU per step)
    and on the wall clock at time_scale 10 (state delivery p50/p99, CPU per step), each with its
    launch time."""
    import tempfile
    from pathlib import Path

    from deploy.run.launcher import Launcher, prepare

    scenario = load("paper-field1")
    duration = 50.0 if quick else 200.0
    rows = []
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        for clock in ("lockstep", "wall"):
            for secure in (True, False, True, False):
                out = Path(tmp) / f"{clock}-{secure}-{len(rows)}"
                sc, path = prepare(scenario, out, {"run.clock": clock, "run.time_scale": 10.0, "run.duration": duration},
                                   secure=secure)
                summary = Launcher(sc, path, out, log=lambda m: None, secure=secure).run().summary
                lat = [v["latency_p50_s"] for v in summary["state_latency_s"].values() if v.get("latency_p50_s")]
                lat99 = [v["latency_p99_s"] for v in summary["state_latency_s"].values() if v.get("latency_p99_s")]
                rows.append({"clock": clock, "secure": secure, "status": summary["status"],
                             "wall_s": summary["wall_s"], "launch_to_alive_s": summary["launch_to_alive_s"],
                             "agent_cpu_ms_per_step": _median_cpu(summary),
                             "state_latency_p50_ms": 1e3 * float(np.median(lat)) if lat else None,
                             "state_latency_p99_ms": 1e3 * float(np.median(lat99)) if lat99 else None})

    def med(clock, secure, key):
        vals = [r[key] for r in rows if r["clock"] == clock and r["secure"] == secure and r[key] is not None]
        return float(np.median(vals)) if vals else None

    out = {"duration_s": duration, "runs": rows}
    for clock, keys_ in (("lockstep", ("wall_s", "agent_cpu_ms_per_step", "launch_to_alive_s")),
                         ("wall", ("state_latency_p50_ms", "state_latency_p99_ms", "agent_cpu_ms_per_step",
                                   "launch_to_alive_s"))):
        for key in keys_:
            sec, ins = med(clock, True, key), med(clock, False, key)
            out[f"{clock}_{key}_secure"] = sec
            out[f"{clock}_{key}_insecure"] = ins
            out[f"{clock}_{key}_secure_over_insecure"] = sec / ins if sec and ins else None
    return out


def run_distributed(quick: bool = False, time_scales=(2.0, 5.0, 10.0, 25.0, 50.0, 100.0)) -> dict:
    """Wall-clock runs of paper-field1, 500 s at dt 0.1, by time_scale: the miss rate, state
    delivery, the agents' CPU per step and the field service's per query, each next to a bare
    skeleton run at the same pace just before it (:func:`raw_run`), and the host's wake-up
    lateness and stolen CPU during the run; a hot ping-pong baseline for delivery;
    launch-to-alive; the largest time_scale within the deadline-miss budget (0.1 %)."""
    import tempfile
    from pathlib import Path

    from deploy.run.launcher import Launcher, prepare

    baseline = ping_pong(500 if quick else 2000)
    stalls = sleep_stalls(3.0 if quick else 10.0)
    penalty = wake_penalty(200 if quick else 500)
    scenario = load("paper-field1")
    duration = 100.0 if quick else scenario.run.duration
    runs = []
    with tempfile.TemporaryDirectory(prefix="triseek-bench-") as tmp:
        for ts in (time_scales[2:] if quick else time_scales):
            # bare Zenoh doing the run's traffic at its pace, just before it (about 10 s of it)
            period = wall_span(scenario.run.dt, ts)
            raw = raw_run(period, max(200, min(1000, int((3.0 if quick else 10.0) / period))))
            out = Path(tmp) / f"ts{ts:g}"
            sc, path = prepare(scenario, out, {"run.clock": "wall", "run.time_scale": ts, "run.duration": duration})
            steal0 = host_steal()
            summary = Launcher(sc, path, out, log=lambda m: None).run().summary
            steal = host_steal(steal0)
            steps = summary["steps"] or 0
            lat = [v["latency_p50_s"] for v in summary["state_latency_s"].values() if v.get("latency_p50_s")]
            lat99 = [v["latency_p99_s"] for v in summary["state_latency_s"].values() if v.get("latency_p99_s")]
            misses = summary["deadline_misses"]
            cpu = _median_cpu(summary) if summary["cpu_ms_per_step"] else None
            field_cpu = summary["field_cpu_ms_per_query"]
            runs.append({
                "time_scale": ts, "status": summary["status"], "steps": steps,
                "deadline_misses": misses,
                "miss_fraction": (misses / (3 * steps)) if steps and misses is not None else None,
                "wall_s": summary["wall_s"], "launch_to_alive_s": summary["launch_to_alive_s"],
                "state_latency_p50_s": float(np.median(lat)) if lat else None,
                "state_latency_p99_s": float(np.median(lat99)) if lat99 else None,
                "raw_run_p50_s": raw["p50_s"], "raw_run_p99_s": raw["p99_s"],
                "state_over_raw_run_p50": float(np.median(lat)) / raw["p50_s"] if lat else None,
                "final_error_m": summary["final_error_m"],
                "agent_cpu_ms_per_step": cpu,
                "raw_run_agent_cpu_ms_per_step": raw["agent_cpu_ms_per_step"],
                "agent_cpu_over_raw_run": cpu / raw["agent_cpu_ms_per_step"] if cpu else None,
                "field_cpu_ms_per_query": field_cpu,
                "raw_run_field_cpu_ms_per_query": raw["field_cpu_ms_per_query"],
                "field_cpu_over_raw_run": field_cpu / raw["field_cpu_ms_per_query"] if field_cpu else None,
                "raw_run_late_steps": raw["late_steps"],
                "host_steal_fraction": steal,
                "host_lateness_p99_ms": summary["host_lateness_ms"].get("p99"),
                "host_lateness_max_ms": summary["host_lateness_ms"].get("max"),
            })
    ok = [r["time_scale"] for r in runs if r["miss_fraction"] is not None and r["miss_fraction"] <= 1e-3]
    lat50 = float(np.median([r["state_latency_p50_s"] for r in runs if r["state_latency_p50_s"]]))
    return {
        "raw_pingpong_one_way_p50_s": baseline["p50_s"],
        "raw_pingpong_one_way_p99_s": baseline["p99_s"],
        "state_delivery_p50_s": lat50,
        "state_delivery_p99_s": float(np.median([r["state_latency_p99_s"] for r in runs if r["state_latency_p99_s"]])),
        "state_over_raw_p50": lat50 / baseline["p50_s"],
        # the same, each run against bare Zenoh doing its traffic at its pace (raw_run)
        "state_over_raw_run_p50": _median_of(runs, "state_over_raw_run_p50"),
        "agent_cpu_over_raw_run": _median_of(runs, "agent_cpu_over_raw_run"),
        "field_cpu_over_raw_run": _median_of(runs, "field_cpu_over_raw_run"),
        "raw_run_scheduling": raw["scheduling"],
        "raw_pingpong_cpu_ms_per_round_trip": baseline["cpu_ms_per_round_trip"],
        "launch_to_alive_s_median": float(np.median([r["launch_to_alive_s"] for r in runs])),
        "largest_time_scale_within_budget": max(ok) if ok else None,
        "duration_s": duration,
        "sleep_loop_stalls": stalls,
        "host_wake_penalty": penalty,
        "runs": runs,
    }


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "--pong":
        sys.exit(_pong_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "--raw":
        sys.exit(_raw_main(sys.argv[2:]))
    raise SystemExit("usage: python -m deploy.bench.runs --pong PING PONG ENDPOINT | --raw ROLE SETUP_JSON "
                     "(internal; see triseek bench)")


# -- traces ---------------------------------------------------------------------------------


def _bus_traffic(scenario, run_id: str = "bench") -> list[tuple[str, bytes, float]]:
    """Every message of an in-process run of ``scenario`` as the recorder would receive it."""
    from agents import inproc

    traffic: list[tuple[str, bytes, float]] = []
    inproc.run_inproc(scenario, run_id, tap=lambda key, payload, t: traffic.append((key, payload, t)))
    return traffic


def run_trace(quick: bool = False) -> dict:
    """Recorder throughput (TraceWriter: decode, raw channels, Foxglove views) against the mcap
    writer writing the same payloads directly, and ``review --json`` on a 500 s paper-field1 trace."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from mcap.writer import CompressionType, Writer

    from common.theory import bound_of
    from common.io.trace import TraceWriter

    scenario = load("paper-field1")
    if quick:
        scenario = with_overrides(scenario, {"run.duration": 100.0})
    traffic = _bus_traffic(scenario)
    t0 = time.perf_counter()
    bound = bound_of(scenario)  # computed once, by whoever starts the run (cached in the trace for review)
    bound_s = time.perf_counter() - t0
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def recorder():
            w = TraceWriter(tmp / "rec.mcap", "bench", scenario, engine="inproc")
            for key, payload, t in traffic:
                w.add(key, payload, t)
            w.finish(bound)

        def raw_mcap():
            with (tmp / "raw.mcap").open("wb") as f:
                w = Writer(f, compression=CompressionType.NONE)
                w.start()
                channels: dict[str, int] = {}
                for key, payload, t in traffic:
                    ch = channels.get(key)
                    if ch is None:
                        ch = channels[key] = w.register_channel(key, "msgpack", 0)
                    ns = int(t * 1e9)
                    w.add_message(ch, ns, payload, ns)
                w.finish()

        rec_s = _median_time(recorder, repeats)
        raw_s = _median_time(raw_mcap, repeats)
        review_s = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-m", "deploy.cli", "review", str(tmp / "rec.mcap"), "--json"],
                                 capture_output=True, text=True, timeout=120)
            review_s.append(time.perf_counter() - t0)
            if out.returncode != 0:
                raise RuntimeError(f"review failed: {out.stderr.strip()}")
        size = (tmp / "rec.mcap").stat().st_size
        final = json.loads(out.stdout)["final_error_m"]
    n = len(traffic)
    return {
        "messages": n,
        "duration_s": scenario.run.duration,
        "recorder_msgs_per_s": n / rec_s,
        "mcap_writer_msgs_per_s": n / raw_s,
        "recorder_over_mcap_time_ratio": rec_s / raw_s,
        "trace_mb": size / 1e6,
        "bound_at_finish_s": bound_s,
        "review_json_s": statistics.median(review_s),
        "review_final_error_m": final,
    }


# -- sweeps ---------------------------------------------------------------------------------


def run_sweeps(quick: bool = False, zenoh: bool = True) -> dict:
    """The issue's sweep targets: the shipped delay-loss sweep cut to a 5 x 5 grid x 3 seeds
    (one estimator, ``latest``) in-process with 2 jobs, and a 3 x 3 x 1 grid with the Zenoh
    engine; baseline: the same in-process grid with 1 job."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from deploy.study.sweep import load_sweep, run_sweep

    shipped = load_sweep(SWEEPS_DIR / "delay-loss.toml")
    grid = dataclasses.replace(shipped, estimators=("latest",))
    if quick:
        grid = dataclasses.replace(grid, delays=grid.delays[:2], losses=grid.losses[:2], seeds=grid.seeds[:1],
                                   duration=100.0)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        two = run_sweep(grid, "inproc", jobs=2, out=tmp / "inproc2")
        one = run_sweep(grid, "inproc", jobs=1, out=tmp / "inproc1")
        out["inproc"] = {"runs": two["runs"], "duration_s": grid.duration, "wall_s_2_jobs": two["wall_s"],
                         "wall_s_1_job": one["wall_s"], "speedup_2_jobs": one["wall_s"] / two["wall_s"],
                         "simulated_s_per_wall_s_2_jobs": two["simulated_s_per_wall_s"],
                         "simulated_s_per_wall_s_per_run_1_job": grid.duration / (one["wall_s"] / one["runs"])}
        if zenoh:
            # on the base scenario's clock: lockstep
            z = dataclasses.replace(grid, delays=(0.0, 5.0, 20.0), losses=(0.0, 0.5, 0.9), seeds=grid.seeds[:1])
            if quick:
                z = dataclasses.replace(z, delays=(0.0, 5.0), losses=(0.0,), duration=50.0)
            zr = run_sweep(z, "zenoh", jobs=1, out=tmp / "zenoh")
            out["zenoh"] = {"runs": zr["runs"], "duration_s": z.duration, "clock": zr["clock"],
                            "wall_s": zr["wall_s"],
                            "deadline_misses": [r["deadline_misses"] for r in zr["results"]],
                            "final_error_m": [r["final_error_m"] for r in zr["results"]]}
    return out
