"""``triseek run``: start the distributed system, run it, stop it, summarise it from its trace.

Three parts, each with one concern: the :mod:`deploy.topology` (who listens where), the
:mod:`deploy.supervisor` (the child processes, their signals and exits) and the
:class:`Launcher` here: it starts the recorder, then the field service and the three agents
(plus a router in the router layout), waits on liveliness until all are up and linked,
broadcasts a common start time, injects the process faults on the run's clock, waits for the
agents to finish, stops every child, and returns a :class:`RunResult` whose summary is computed
from ``trace.mcap``. A child that dies ends the run with a reason naming it; Ctrl-C stops
everything and leaves a finished trace.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys, messages, roster
from common.io import audit
from common.io.jsonout import dumps
from common.io.clock import WallClock
from common.io.proc import TokenWatcher, close_session
from common.io.trace import TRACE_FILE, TraceError, host_lateness, read_trace
from common.io.transport import LOCKSTEP_PATIENCE_S, zenoh_config
from common.scenario import Scenario, as_run_reads_it, load_scenario, to_toml, with_overrides
from deploy import netns, topology
from deploy.lockstep import Coordinator, LockstepFailed
from deploy.supervisor import ChildFailed, Supervisor

ALIVE_TIMEOUT_S = 30.0
#: A child not alive this long after it was started is started once more (see Launcher._wait_alive).
RESPAWN_AFTER_S = 10.0
#: Wall seconds between the start broadcast and the common start time t = 0.
START_LEAD_S = 0.5
#: Wall-time limit of a lockstep run: this plus so much per simulated second (a run far slower
#: than this machine's ~1 ms per step is stuck, not slow).
LOCKSTEP_WALL_LIMIT_S, LOCKSTEP_WALL_PER_SIM_S = 60.0, 0.5
#: A wall-clock run whose unexplained deadline misses exceed this fraction of agent-steps is degraded.
MISS_BUDGET = 1e-3
#: After the agents: wall seconds the field service and the recorder have, once told ``stop``,
#: to send their last words and finish the trace by themselves (a recorder that fell behind --
#: stopped, starved -- catches up here); then SIGTERM.
FINISH_TIMEOUT_S = 20.0


class LaunchError(RuntimeError):
    """The run could not be started or did not finish; the text says which process and why."""


@dataclass
class RunResult:
    """What a run ended with: its summary (also in ``summary.json``) and the exit code for
    ``triseek run`` (0 ok or degraded, 1 failed, 130 interrupted)."""

    summary: dict
    exit_code: int

    @property
    def status(self) -> str:
        return self.summary["status"]


def run_id_for(name: str) -> str:
    """A run id unique on this host: the scenario's name, the UTC time and this process's PID."""
    return keys.check_run_id(f"{name}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}")


def prepare(scenario: Scenario, out_dir: Path, overrides: dict | None = None) -> tuple[Scenario, Path]:
    """Write the resolved scenario (with ``overrides``, dotted keys, see
    :func:`common.scenario.with_overrides`) to ``out_dir/scenario.toml`` and reload it.

    Raises :class:`~common.io.trace.TraceError` if ``out_dir`` already holds a trace: a run never
    writes into another run's folder."""
    if (out_dir / TRACE_FILE).exists():
        raise TraceError(f"{out_dir / TRACE_FILE}: a trace is already there; a run never writes into "
                         "another run's folder (give another --out)")
    # validated as the run's processes will read it, before the folder exists: an error names
    # the user's file (and the overrides), never a half-made run folder
    scenario = as_run_reads_it(with_overrides(scenario, overrides or {}))
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "scenario.toml"
    path.write_text(to_toml(scenario.resolved()))
    return load_scenario(path), path


class Launcher:
    """One distributed run of ``scenario`` (its file ``scenario_file``) into ``out_dir``."""

    def __init__(self, scenario: Scenario, scenario_file: Path, out_dir: Path, layout: str = "peer",
                 run_id: str | None = None, log=print, secure: bool = True, keystore: Path | None = None,
                 auth: str = "tls"):
        if layout not in topology.LAYOUTS:
            raise ValueError(f"layout must be one of {topology.LAYOUTS}, got {layout!r}")
        self.scenario, self.scenario_file, self.out_dir, self.layout = scenario, scenario_file, out_dir, layout
        if keystore is not None:  # its ACL is for one run id: that is this run's
            from common.io.security import keystore_run

            made_for = keystore_run(keystore)
            if run_id is not None and run_id != made_for:
                raise ValueError(f"the keystore {keystore} was made for run {made_for!r}, not {run_id!r}")
            run_id = made_for
        self.run_id = keys.check_run_id(run_id or run_id_for(scenario.name))
        self.supervisor = Supervisor(out_dir)
        self.log = log
        self.trace = out_dir / TRACE_FILE
        self._log_seq = 0
        self._session = None
        self.lockstep: dict | None = None  # the coordinator's counts, on the lockstep clock
        self.netem: dict | None = None  # the link emulator's final counters (packet emulation)
        self._netem_seq = 0
        self.respawned: list[str] = []  # children started a second time (never came alive)
        #: mutual TLS with a per-run CA and the run's ACL (common.io.security); False: plain TCP
        self.secure = secure or keystore is not None
        self._given_keystore = keystore  # made ahead (triseek keystore): used as it is, kept
        self.auth = auth  # "tls" (mutual TLS) or "password" (the fallback, router layout)
        self._keys_dir: Path | None = None

    # -- the run --------------------------------------------------------------------------
    def run(self) -> RunResult:
        import zenoh

        from common.theory import bound_of

        if self.trace.exists():  # never another run's folder (prepare() says so to the command line)
            raise TraceError(f"{self.trace}: a trace is already there; a run never writes into another run's folder")
        # Theorem 1's bound (~1 s, mostly importing cvxpy) before anything runs: the recorder
        # caches it in the trace, so neither the run nor the recorder's shutdown pays for it
        bound_args = []
        try:
            (self.out_dir / "bound.json").write_text(json.dumps(bound_of(self.scenario)))
            bound_args = ["--bound", str(self.out_dir / "bound.json")]
        except Exception as err:  # no cache: review computes the bound from the trace's scenario
            self.log(f"warning: Theorem 1's bound not computed ahead ({type(err).__name__}: {err})")
        t_launch = time.monotonic()
        status, reason = "ok", None
        start_wall = launch_to_alive = None
        interrupted = False
        control = clock = coordinator = emulator = None
        nodes: dict = {}
        watchers: list[TokenWatcher] = []
        sup = self.supervisor
        try:
            try:
                refused = insecure_transport(self.scenario, self.secure) or password_needs_router(self.auth, self.layout)
                if refused:
                    raise LaunchError(refused)
                if self.scenario.emulation == "packet":
                    nodes, emulator = self._start_emulator()
                    keystore = self._make_keystore({r: [n.address] for r, n in nodes.items()})
                    topo = topology.plan_packet(self.layout, {r: n.address for r, n in nodes.items()},
                                                self.scenario.transport, keystore=keystore)
                    sup.prefix = {r: n.exec_prefix() for r, n in nodes.items()}
                else:
                    topo = topology.plan(self.layout, keystore=self._make_keystore(), auth=self.auth)
                common = ["--scenario", str(self.scenario_file), "--run", self.run_id]
                if topo.router_listen is not None:
                    ks = topo.endpoints[roster.LAUNCHER].keystore
                    router = sup.spawn(roster.ROUTER, "deploy.router", ["--listen", topo.router_listen,
                                                                        "--clock", self.scenario.run.clock]
                                       + (["--keystore", str(ks), "--auth", self.auth] if ks else []))
                    topology.wait_listening(topo.router_port, ALIVE_TIMEOUT_S, router.proc, topo.router_host)
                le = topo.endpoints[roster.LAUNCHER]
                self._session = zenoh.open(zenoh_config(le.zenoh_config, le.mode, list(le.connect), list(le.listen),
                                                        le.keystore, roster.LAUNCHER, self.auth,
                                                        LOCKSTEP_PATIENCE_S if self.scenario.run.clock == "lockstep" else None))
                alive = TokenWatcher(self._session, keys.all_alive(self.run_id))
                ready = TokenWatcher(self._session, keys.all_ready(self.run_id))
                watchers = [alive, ready]
                control = self._session.declare_publisher(keys.control(self.run_id))
                # the recorder first, alive (subscribed) before anyone else starts: the trace
                # then has every process's log from its first line sent over Zenoh
                sup.spawn(roster.RECORDER, "deploy.recorder",
                          common + ["--out", str(self.trace), *bound_args] + topo.endpoints[roster.RECORDER].flags())
                self._wait_tokens(alive, {roster.RECORDER}, "alive")
                sup.spawn(roster.FIELD, "field_service", common + topo.endpoints[roster.FIELD].flags())
                for a in roster.AGENTS:
                    sup.spawn(a, "agents", ["--id", a] + common + topo.endpoints[a].flags())
                self._wait_alive(alive)
                self._wait_tokens(ready, set(roster.LINKED), "linked to their peers")
                launch_to_alive = time.monotonic() - t_launch
                start_wall = time.time() + START_LEAD_S
                if self.scenario.run.clock == "lockstep":
                    coordinator = Coordinator(self._session, self.run_id, self.scenario.faults, sup, self._say_safely)
                if emulator is not None:
                    emulator.start_at(start_wall)
                control.put(messages.encode(messages.Control(roster.LAUNCHER, 1, 0.0, "start", start_wall)))
                self._say(f"run {self.run_id}: all alive after {launch_to_alive:.2f} s; started "
                          f"({self.scenario.run.clock} clock)")
                self._trace_log(f"Zenoh session {self._session.zid()}")
                if coordinator is not None:
                    self.lockstep = coordinator.run(LOCKSTEP_WALL_LIMIT_S + LOCKSTEP_WALL_PER_SIM_S * self.scenario.run.duration)
                    # the agents only report and exit after the final tick -- once the recorder
                    # holds their messages, then their close sends what they still queued for a
                    # process that fell behind (LOCKSTEP_PATIENCE_S each)
                    limit = 30.0 + 2 * LOCKSTEP_PATIENCE_S
                else:
                    clock = WallClock(start_wall, self.scenario.run.time_scale, "launcher-clock")
                    sup.schedule_process_faults(self.scenario.faults, clock, self._say_safely)
                    limit = 2 * clock.wall_remaining(self.scenario.run.duration) + 30.0
                running = sup.wait_finished(frozenset(roster.AGENTS), limit)
                if running:
                    raise LaunchError(f"{', '.join(sup.describe(r) for r in sorted(running))} still running "
                                      f"{limit:.0f} s after the start")
                control.put(messages.encode(messages.Control(roster.LAUNCHER, 2, 0.0, "stop", 0.0)))
                behind = sup.wait_finished(frozenset({roster.FIELD, roster.RECORDER}), FINISH_TIMEOUT_S,
                                           done=frozenset(roster.AGENTS))
                if behind:
                    self.log(f"warning: {', '.join(sup.describe(r) for r in sorted(behind))} still running "
                             f"{FINISH_TIMEOUT_S:.0f} s after the run's stop message: ended by SIGTERM")
            except KeyboardInterrupt:
                interrupted = True
                status, reason = "interrupted", "stopped by Ctrl-C"
                if control is not None:
                    with contextlib.suppress(Exception):  # the session may be going down; SIGTERM follows
                        self._say("interrupted (Ctrl-C or SIGTERM): stopping the run", "WARNING")
                        control.put(messages.encode(messages.Control(roster.LAUNCHER, 2, 0.0, "stop", 0.0)))
            except (LaunchError, ChildFailed, topology.TopologyError, LockstepFailed, netns.NetnsError) as err:
                status, reason = "failed", str(err)
                self._say_safely(f"run failed: {err}", "ERROR")
            except zenoh.ZError as err:
                status, reason = "failed", f"cannot open the launcher's Zenoh session: {err}"
        finally:
            if clock is not None:
                clock.close()  # process faults not yet due are not injected
            if coordinator is not None:
                with contextlib.suppress(Exception):  # the session may be going down
                    coordinator.close()
            with _signals_deferred():  # a second Ctrl-C must not abandon children mid-stop
                if emulator is not None and self._session is not None:
                    emulator.snapshot(2.0)  # the counters up to now, into the trace before the recorder stops
                sup.stop_all()
                for w in watchers:
                    w.close()
                if control is not None:
                    control.undeclare()
                if self._session is not None:
                    close_session(self._session)
                    self._session = None
                if emulator is not None:
                    self.netem = emulator.stop()
                if self._keys_dir is not None:
                    shutil.rmtree(self._keys_dir, ignore_errors=True)  # the run's keys die with it
                if nodes:
                    errors = netns.remove(nodes)
                    if errors:
                        self.log("warning: network namespaces not removed (triseek netem cleanup removes them): "
                                 + "; ".join(errors))
        wall_s = time.time() - start_wall if start_wall else None
        if self.lockstep is not None:
            wall_s = self.lockstep["lockstep_wall_s"]
        injected = sup.injected + (coordinator.injected if coordinator is not None else [])
        if status == "ok" and injected:
            status, reason = "degraded", "; ".join(injected)
        summary = self.summarise(status, reason, wall_s, launch_to_alive)
        write_summary(self.out_dir / "summary.json", summary)
        code = 130 if interrupted else (0 if status in ("ok", "degraded") else 1)
        return RunResult(summary, code)

    def _make_keystore(self, hosts: dict | None = None) -> Path | None:
        """A secure run's keystore, in a private temporary folder removed when the run ends
        (never in the run folder: the keys are secrets, the folder is shared)."""
        from common.io.security import make_keystore

        if not self.secure:
            return None
        if self._given_keystore is not None:
            return Path(self._given_keystore)
        remove_stale_keystores()
        self._keys_dir = Path(tempfile.mkdtemp(prefix=f"{KEYS_PREFIX}{os.getpid()}-"))  # mode 0700
        return make_keystore(self._keys_dir, self.run_id, self.layout, hosts)

    def _start_emulator(self):
        """Packet emulation: a namespace per child, the link emulator between them (the launcher
        stays on the host, behind a TUN device of its own). Stale namespaces of killed runs go first."""
        from deploy.emulator import EmulatorProcess

        missing = netns.missing_privilege() or router_with_link_faults(self.scenario, self.layout)
        if missing:
            raise LaunchError(missing)
        removed, _errors = netns.cleanup()
        if removed:
            self.log(f"removed {len(removed)} network namespaces left by killed runs: {', '.join(removed)}")
        roles = [roster.LAUNCHER, *roster.CHILDREN] + ([roster.ROUTER] if self.layout == "router" else [])
        net = netns.choose_subnet(os.getpid())
        nodes = netns.plan_nodes(roles, os.getpid(), net)
        emulator = None
        try:
            netns.create(nodes)
            spec = {"scenario": str(self.scenario_file), "prefix_len": net.prefixlen,
                    "nodes": [vars(n) for n in nodes.values()]}
            emulator = EmulatorProcess(spec, self.out_dir, self._publish_netem)
            emulator.wait_ready(ALIVE_TIMEOUT_S)
        except BaseException:
            if emulator is not None:
                emulator.stop()
            netns.remove(nodes)
            raise
        return nodes, emulator

    def _publish_netem(self, stats: dict) -> None:
        """The emulator's counters, into the trace (``netem/stats``); from its reader thread."""
        if self._session is None:
            return
        self._netem_seq += 1
        self._session.put(keys.netem(self.run_id), messages.encode(
            messages.Netem("netem", self._netem_seq, float(stats.get("sim", 0.0)), stats)))

    def _wait_alive(self, alive: TokenWatcher) -> None:
        """Every child alive. Now and then (seen twice in ~15 full test runs here) a freshly started
        agent printed nothing and never declared its token: its Zenoh open() never returned. A
        child not alive after :data:`RESPAWN_AFTER_S` has done nothing yet -- no token, no start
        -- so it is started once more (its first log kept as ``<role>.stuck.log``), and the run
        says so in its summary (``respawned``)."""
        missing = alive.wait(set(roster.CHILDREN), RESPAWN_AFTER_S, check=self.supervisor.check)
        for role in sorted(missing):
            self._say(f"{roster.name(role)} not alive after {RESPAWN_AFTER_S:.0f} s: started once more", "WARNING")
            self.supervisor.respawn(role)
            self.respawned.append(role)
        self._wait_tokens(alive, set(roster.CHILDREN), "alive")

    def _wait_tokens(self, watcher: TokenWatcher, roles: set[str], what: str) -> None:
        missing = watcher.wait(roles, ALIVE_TIMEOUT_S, check=self.supervisor.check)
        if missing:
            raise LaunchError(f"not {what} after {ALIVE_TIMEOUT_S:.0f} s: "
                              + ", ".join(roster.name(r) for r in sorted(missing)))

    def _say(self, text: str, level: str = "INFO") -> None:
        """Print ``text`` and put it in the trace's log (``log/launcher``)."""
        self.log(text)
        self._trace_log(text, level)

    def _trace_log(self, text: str, level: str = "INFO") -> None:
        """Put ``text`` in the trace's log only."""
        self._log_seq += 1
        self._session.put(keys.log(self.run_id, roster.LAUNCHER),
                          messages.encode(messages.Log(roster.LAUNCHER, self._log_seq, 0.0, level, text)))

    def _say_safely(self, text: str, level: str = "INFO") -> None:
        if self._session is None:
            self.log(text)
            return
        try:
            self._say(text, level)
        except Exception as err:  # the session is going down: the text is still printed
            self.log(f"{text} (not in the trace: {type(err).__name__}: {err})")

    # -- summary --------------------------------------------------------------------------
    def summarise(self, status: str, reason: str | None, wall_s: float | None, launch_to_alive: float | None) -> dict:
        from common import ideal

        sc = self.scenario
        final_error = steps = misses = None
        latency, host, realtime, cpu, field_cpu = {}, {}, {}, {}, None
        if self.trace.exists():
            try:
                tr = read_trace(self.trace)
                leader = tr.states.get(roster.LEADER, {})
                n_steps = int(round(sc.run.duration / sc.run.dt))
                held = [k for k in leader if 0 <= k <= n_steps]  # a state beyond the run's last step is no end of it
                if held:
                    last = max(held)
                    steps = last
                    final_error = float(np.linalg.norm(np.array(leader[last].position) - sc.source))
                if tr.diags:
                    misses = int(sum(v for d in tr.diags.values() if isinstance(d, dict)
                                     for v in [d.get("deadline_misses")] if type(v) is int and v >= 0))
                    host = host_lateness(tr.diags)
                    realtime = {r: d.get("realtime") for r, d in sorted({**tr.diags, **tr.service_diags}.items())}
                    cpu = {r: 1e3 * d["cpu_s"] / d["steps"] for r, d in sorted(tr.diags.items())
                           if isinstance(d.get("cpu_s"), float) and isinstance(d.get("steps"), int) and d["steps"] > 0}
                    fd = tr.service_diags.get(roster.FIELD, {})
                    if isinstance(fd.get("serving_cpu_s"), float) and isinstance(fd.get("served"), int) and fd["served"] > 1:
                        field_cpu = 1e3 * fd["serving_cpu_s"] / (fd["served"] - 1)  # first reply to last
                    suspect = {r: (d.get("implausible") or 0, d.get("conflicts") or 0) for r, d in sorted(tr.diags.items())
                               if d.get("implausible") or d.get("conflicts")}
                    if suspect and status in ("ok", "degraded"):  # the run's data was not all its own
                        status = "degraded"
                        reason = (reason + "; " if reason else "") + "; ".join(
                            f"{roster.name(r)} dropped {n} implausible and {c} conflicting states" for r, (n, c) in suspect.items())
                    from common.io.review import sources

                    foreign = sources(tr)["foreign"]
                    if foreign and status in ("ok", "degraded"):  # someone else published on a role's keys
                        status = "degraded"
                        reason = (reason + "; " if reason else "") + "messages from a session that is not the role's on " + \
                            ", ".join(t.rsplit("/", 2)[-2] + "/" + t.rsplit("/", 1)[-1] for t in sorted(foreign))
                    unfaulted = {r: d["unfaulted"] for r, d in sorted(tr.diags.items()) if d.get("unfaulted")}
                    if unfaulted and status == "ok":  # the plan was not applied to those: not what was asked
                        status = "degraded"
                        reason = "; ".join(f"{n} messages reached {roster.name(r)} before the start and met no "
                                           "link fault" for r, n in unfaulted.items())
                    latency = {r: {k: d.get(k) for k in ("latency_p50_s", "latency_p99_s", "latency_max_s")}
                               for r, d in sorted(tr.diags.items())}
                # a record with less than its senders sent, or agents that could not measure or
                # step, is not the run the numbers above claim to describe
                if tr.integrity.status == "damaged":  # what the numbers above were read from is not whole
                    damaged = f"trace {tr.integrity.headline()}"
                    print(f"triseek: warning: {damaged}", file=sys.stderr)
                    if status in ("ok", "degraded"):
                        status, reason = "degraded", (reason + "; " if reason else "") + damaged
                lacks = audit.missing(tr, sc)
                if lacks:
                    incomplete = "trace incomplete: " + "; ".join(lacks)
                    print(f"triseek: warning: {incomplete}", file=sys.stderr)
                short = audit.shortfalls(tr, sc)
                if status in ("ok", "degraded") and (lacks or short):
                    status = "degraded"
                    reason = "; ".join([*([reason] if reason else []), *([incomplete] if lacks else []), *short])
            except TraceError as err:  # a damaged trace is reported, not fatal to the summary -- nor ok
                reason = (reason + "; " if reason else "") + f"trace unreadable: {err}"
                if status == "ok":
                    status = "degraded"
        try:  # bounded in time (ideal.TIME_LIMIT_S): a stiff but valid scenario gets no number, and says why
            ideal_error = float(ideal.simulate(sc).error[-1])
        except ideal.IdealError as err:
            ideal_error = None
            reason = (reason + "; " if reason else "") + f"no ideal run to compare with: {err}"
        # with packet-level link faults, TCP turns losses into delays the in-process world cannot
        # predict: misses are then what the run measures, not the host's
        packet_faults = sc.emulation == "packet" and bool(sc.faults.links or sc.faults.partitions)
        if sc.run.clock == "wall" and not packet_faults and steps and misses is not None and status in ("ok", "degraded"):
            # on the wall clock a miss the plan does not explain is the host's, not the network's
            expected = _misses_the_plan_explains(sc)
            excess, agent_steps = max(0, misses - expected), len(roster.AGENTS) * steps
            if excess > MISS_BUDGET * agent_steps:
                text = (f"{excess} of {agent_steps} agent-steps missed their deadline beyond the {expected} the "
                        f"fault plan explains, at time_scale {sc.run.time_scale:g} (host wake-up lateness p99 "
                        f"{_ms(host.get('p99'))} ms, max {_ms(host.get('max'))} ms): the run measured the host, "
                        "not only the network; use --clock lockstep or a smaller --time-scale")
                status, reason = "degraded", (reason + "; " if reason else "") + text
                print(f"triseek: warning: {text}", file=sys.stderr)
        return {
            "scenario": sc.name,
            "run_id": self.run_id,
            "trace": str(self.trace),
            "final_error_m": final_error,
            "ideal_final_error_m": ideal_error,
            "steps": steps,
            "deadline_misses": misses,
            "wall_s": wall_s,
            "clock": sc.run.clock,
            "time_scale": sc.run.time_scale if sc.run.clock == "wall" else None,
            **({"lockstep": self.lockstep} if self.lockstep is not None else {}),
            "status": status,
            "reason": reason,
            "layout": self.layout,
            "security": ("none (--insecure)" if not self.secure
                         else "user/password + ACL at the router" if self.auth == "password" else "mutual TLS + ACL"),
            "emulation": sc.emulation,
            "transport": sc.transport,
            **({"netem": self.netem} if self.netem is not None else {}),
            "gradient": sc.gradient_mode,
            "launch_to_alive_s": launch_to_alive,
            "respawned": self.respawned,
            "host_lateness_ms": host,
            "realtime": realtime,
            "cpu_ms_per_step": cpu,
            "field_cpu_ms_per_query": field_cpu,
            "state_latency_s": latency,
            "processes": self.supervisor.processes(),
        }


def write_summary(path: Path, summary: dict) -> bool:
    """Write ``summary`` as JSON to ``path`` whole or not at all (a reader never sees half a
    file); when the disk refuses, say so on stderr -- the command prints the summary anyway."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(dumps(summary))
        tmp.replace(path)
        return True
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        print(f"triseek: error: cannot write {path}: {err.strerror or err}; the summary is only printed", file=sys.stderr)
        return False


#: A run's own keystore: ``<tmp>/triseek-keys-<launcher pid>-<random>``, removed when it ends.
KEYS_PREFIX = "triseek-keys-"


def remove_stale_keystores() -> list[str]:
    """Remove the keystores of runs whose launcher is gone (a SIGKILLed launcher cannot)."""
    removed = []
    for d in Path(tempfile.gettempdir()).glob(f"{KEYS_PREFIX}*-*"):
        pid = d.name[len(KEYS_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or Path(f"/proc/{pid}").exists():
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(str(d))
    return removed


def insecure_transport(scenario: Scenario, secure: bool) -> str | None:
    """Why a secure run of ``scenario`` cannot be made, or ``None``."""
    if secure and scenario.transport == "udp":
        return ("Zenoh has no TLS over UDP, so a UDP run cannot authenticate its processes: run it with "
                "--insecure to accept that")
    return None


def password_needs_router(auth: str, layout: str) -> str | None:
    """Why ``auth`` cannot secure ``layout``, or ``None``."""
    if auth == "password" and layout != "router":
        return ("user/password authentication (--auth password) is checked only on the listening side of a link, so "
                "in a peer mesh half the links would not know who is at the other end: it needs --layout router")
    return None


def router_with_link_faults(scenario: Scenario, layout: str) -> str | None:
    """Why a packet-mode run in ``layout`` cannot apply the plan's link faults, or ``None``."""
    if layout == "router" and scenario.emulation == "packet" and (scenario.faults.links or scenario.faults.partitions):
        return ("packet-level link faults need the peer layout: through a router every message crosses the "
                "agent-router and router-agent links, not the agent-to-agent link the plan names")
    return None


def _misses_the_plan_explains(scenario: Scenario) -> int:
    """The deadline misses of the same scenario in virtual time: those the faults cause."""
    if scenario.faults.empty:
        return 0
    from agents.inproc import run_inproc

    return int(sum(a.stats.deadline_misses for a in run_inproc(scenario).agents))


def _ms(v) -> str:
    return "-" if v is None else f"{v:.3g}"


@contextlib.contextmanager
def _signals_deferred():
    """Ignore SIGINT and SIGTERM inside the block (restored after), in the main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def start_external(session, run_id: str, scenario: Scenario, timeout: float = ALIVE_TIMEOUT_S, log=print) -> dict:
    """Coordinate a run whose processes were started by hand (e.g. on several hosts).

    Waits until the field service, the recorder and the three agents are alive and linked,
    broadcasts the start, follows the leader's states, waits until the agents' tokens go away
    (they exit when done), then broadcasts ``stop`` so the field service and the recorder
    finish. Returns a short report with the leader's final error."""
    alive = TokenWatcher(session, keys.all_alive(run_id))
    ready = TokenWatcher(session, keys.all_ready(run_id))
    control = session.declare_publisher(keys.control(run_id))
    last_state: dict[str, messages.State] = {}

    def on_leader(sample) -> None:
        try:
            msg = messages.decode(sample.payload.to_bytes())
        except messages.MessageError:
            return
        if isinstance(msg, messages.State) and msg.sender == roster.LEADER:
            held = last_state.get(roster.LEADER)
            if held is None or msg.step >= held.step:
                last_state[roster.LEADER] = msg

    leader_sub = session.declare_subscriber(keys.state(run_id, roster.LEADER), on_leader)
    try:
        t0 = time.monotonic()
        for watcher, roles, what in ((alive, set(roster.CHILDREN), "alive"), (ready, set(roster.LINKED), "linked to their peers")):
            missing = watcher.wait(roles, timeout)
            if missing:
                raise LaunchError(f"not {what} after {timeout:.0f} s: " + ", ".join(roster.name(r) for r in sorted(missing)))
        start_wall = time.time() + START_LEAD_S
        lockstep = None
        if scenario.run.clock == "lockstep":
            coordinator = Coordinator(session, run_id, scenario.faults, None, lambda text, _level="INFO": log(text))
        control.put(messages.encode(messages.Control(roster.LAUNCHER, 1, 0.0, "start", start_wall)))
        log(f"run {run_id}: all alive after {time.monotonic() - t0:.2f} s; started ({scenario.run.clock} clock)")
        if scenario.run.clock == "lockstep":
            try:
                lockstep = coordinator.run(LOCKSTEP_WALL_LIMIT_S + LOCKSTEP_WALL_PER_SIM_S * scenario.run.duration)
            except LockstepFailed as err:
                raise LaunchError(str(err)) from None
            finally:
                coordinator.close()
            limit = 30.0
        else:
            limit = 2 * WallClock(start_wall, scenario.run.time_scale).wall_remaining(scenario.run.duration) + 30.0
        deadline = time.monotonic() + limit
        with alive.cond:
            while alive.roles & set(roster.AGENTS):
                if time.monotonic() > deadline:
                    left = ", ".join(roster.name(r) for r in sorted(alive.roles & set(roster.AGENTS)))
                    raise LaunchError(f"{left} still alive (liveliness) {limit:.0f} s after the start")
                alive.cond.wait(0.1)
        final = last_state.get(roster.LEADER)
        injected = coordinator.injected if lockstep is not None else []
        return {"run_id": run_id, "status": "degraded" if injected else "ok", "reason": "; ".join(injected) or None,
                "clock": scenario.run.clock, "wall_s": time.time() - start_wall,
                "steps": None if final is None else final.step,
                "final_error_m": None if final is None else float(np.linalg.norm(np.array(final.position) - scenario.source))}
    finally:
        # whatever happened, tell the hand-started processes that the run is over
        try:
            control.put(messages.encode(messages.Control(roster.LAUNCHER, 2, 0.0, "stop", 0.0)))
        except Exception:  # the session may be going down: nothing more can be told
            pass
        leader_sub.undeclare()
        alive.close()
        ready.close()
        control.undeclare()
