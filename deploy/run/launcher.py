"""``triseek run``: start the distributed system, run it, stop it, summarise it from its trace.

Three parts, each with one concern: the :mod:`deploy.run.topology` (who listens where), the
:mod:`deploy.run.supervisor` (the child processes, their signals and exits) and the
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

from common import keys, messages, roster
from common.io.clock import WallClock
from common.io.proc import close_session
from common.io.trace import TRACE_FILE, TraceError, read_trace
from common.io.transport import LOCKSTEP_PATIENCE_S, zenoh_config
from common.process_faults import ProcessSchedule
from common.scenario import Scenario
from deploy.netem import netns
from deploy.netem.pcap import DEFAULT_SNAPLEN, PCAP_FILE
from deploy.run import topology
from deploy.run.coordinator import Coordinator, LockstepFailed
from deploy.run.prepare import RunRefused, prepare, private_file, refusals, run_id_for, write_summary  # noqa: F401 (the run's API)
from deploy.run.protocol import ALIVE_TIMEOUT_S, LaunchError, RunControl
from deploy.run.supervisor import ChildFailed, Supervisor

#: After the agents: wall seconds the field service and the recorder have, once told ``stop``,
#: to send their last words and finish the trace by themselves (a recorder that fell behind --
#: stopped, starved -- catches up here); then SIGTERM.
FINISH_TIMEOUT_S = 20.0
#: A recorder still at work then is waited for as long as its trace grows -- building the views
#: at the finish, it ends a chunk every ``VIEW_BATCH`` messages -- until the trace has not grown
#: for :data:`FINISH_STALL_S`, or :data:`FINISH_LIMIT_S` after the stop message; then SIGTERM.
FINISH_STALL_S = 10.0
FINISH_LIMIT_S = 900.0


@dataclass
class RunResult:
    """What a run ended with: its summary (also in ``summary.json``) and the exit code for
    ``triseek run`` (0 ok or degraded, 1 failed, 130 interrupted)."""

    summary: dict
    exit_code: int

    @property
    def status(self) -> str:
        return self.summary["status"]


#: Wall seconds the live view has to serve before the run starts without it.
LIVE_UP_S = 15.0


class Launcher:
    """One distributed run of ``scenario`` (its file ``scenario_file``) into ``out_dir``.

    Parameters
    ----------
    scenario : Scenario
        As :func:`~deploy.run.prepare.prepare` returned it.
    scenario_file : Path
        The resolved file every process reads.
    out_dir : Path
        The run's folder.
    layout : str
        ``"peer"`` (a mesh) or ``"router"`` (:data:`deploy.run.topology.LAYOUTS`).
    run_id : str, optional
        Default: :func:`~deploy.run.prepare.run_id_for` the scenario (or the keystore's).
    log : callable
        Where progress lines go.
    secure : bool
        Mutual TLS and the run's ACL (False: ``--insecure``).
    keystore : Path, optional
        A keystore made ahead (``triseek keystore``), used as it is.
    auth : str
        ``"tls"`` or ``"password"`` (router layout only).
    """

    def __init__(self, scenario: Scenario, scenario_file: Path, out_dir: Path, layout: str = "peer",
                 run_id: str | None = None, log=print, secure: bool = True, keystore: Path | None = None,
                 auth: str = "tls", pcap_snaplen: int | None = DEFAULT_SNAPLEN, live: tuple[str, int] | None = None,
                 pace: float | None = None):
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
        self._session = None
        self.lockstep: dict | None = None  # the coordinator's counts, on the lockstep clock
        self.netem: dict | None = None  # the link emulator's final counters (packet emulation)
        self._netem_seq = 0
        self._zids: dict[str, str] | None = None  # a secured run's session id per role (its keystore's)
        #: mutual TLS with a per-run CA and the run's ACL (common.io.security); False: plain TCP
        self.secure = secure or keystore is not None
        self._given_keystore = keystore  # made ahead (triseek keystore): used as it is, kept
        self.auth = auth  # "tls" (mutual TLS) or "password" (the fallback, router layout)
        self.pcap_snaplen = pcap_snaplen  # packet emulation: packets.pcapng's bytes a packet (None: no capture)
        self._relay = None  # the subscriber that relays the agents' positions to the link emulator (radio)
        self._relay_dropped = 0  # messages on the agents' state keys that were no state of theirs
        self.live = live  # (host, port) of the live view's WebSocket server (deploy.nodes.live), or None
        self.pace = pace  # lockstep: at most this many simulated seconds a wall second (None: as fast as it goes)
        self._keys_dir: Path | None = None
        # what the run's steps hand on to each other (Launcher.run)
        self._bound_args: list[str] = []
        self._t_launch = self._start_wall = self._launch_to_alive = self._ended_wall_s = None
        self._session = self._clock = self._coordinator = self._emulator = None
        self._control: RunControl | None = None
        self._nodes: dict = {}

    # -- the run --------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Start, run and stop the run; its summary is judged from the trace (:meth:`summarise`)."""
        import zenoh

        if self.trace.exists():  # never another run's folder (prepare() says so to the command line)
            raise TraceError(f"{self.trace}: a trace is already there; a run never writes into another run's folder")
        outcome, error = "finished", None
        try:
            try:
                self._bound_ahead()  # in the try: a Ctrl-C while it is computed ends a run that began
                self._t_launch = time.monotonic()
                self._start_processes()
                self._start_clock()
                self._follow()
            except KeyboardInterrupt:
                outcome, error = "interrupted", "stopped by Ctrl-C"
            except (LaunchError, ChildFailed, topology.TopologyError, LockstepFailed, netns.NetnsError) as err:
                outcome, error = "failed", str(err)
                self._say_safely(f"run failed: {err}", "ERROR")
            except zenoh.ZError as err:
                outcome, error = "failed", f"cannot open the launcher's Zenoh session: {err}"
            self._end(outcome, error)
        finally:
            self._tear_down()
        summary = self.summarise(outcome, error, self._ended_wall_s, self._launch_to_alive)
        write_summary(self.out_dir / "summary.json", summary)
        code = 130 if outcome == "interrupted" else (1 if summary["status"] == "failed" else 0)
        return RunResult(summary, code)

    def _bound_ahead(self) -> None:
        """Theorem 1's bound into ``bound.json`` before anything runs: the recorder caches it in
        the trace, so neither the run nor the recorder's shutdown pays for it."""
        from common.io.memo import bound_of

        try:
            with open(self.out_dir / "bound.json", "w", opener=private_file) as f:
                f.write(json.dumps(bound_of(self.scenario)))
            self._bound_args = ["--bound", str(self.out_dir / "bound.json")]
        except Exception as err:  # no cache: review computes the bound from the trace's scenario
            self.log(f"warning: Theorem 1's bound not computed ahead ({type(err).__name__}: {err})")

    def _start_processes(self) -> None:
        """The recorder, then the field service and the agents (and a router), each alive and
        linked to its peers; the launcher's own session, its watchers and its control publisher."""
        import zenoh

        sup = self.supervisor
        if self.scenario.emulation == "packet":
            self._nodes, self._emulator = self._start_emulator()
            nodes = self._nodes
            keystore = self._make_keystore({r: [n.address] for r, n in nodes.items()})
            topo = topology.plan_packet(self.layout, {r: n.address for r, n in nodes.items()},
                                        self.scenario.transport, keystore=keystore)
            sup.prefix = {r: n.exec_prefix() for r, n in nodes.items()}
        else:
            roles = (roster.LAUNCHER, *roster.CHILDREN, *((roster.LIVE,) if self.live else ()))
            topo = topology.plan(self.layout, roles, keystore=self._make_keystore(), auth=self.auth)
        common = ["--scenario", str(self.scenario_file), "--run", self.run_id]
        if topo.router_listen is not None:
            ks = topo.endpoints[roster.LAUNCHER].keystore
            router = sup.spawn(roster.ROUTER, "deploy.nodes.router", ["--listen", topo.router_listen,
                                                                "--clock", self.scenario.run.clock]
                               + (["--keystore", str(ks), "--auth", self.auth] if ks else []))
            topology.wait_listening(topo.router_port, ALIVE_TIMEOUT_S, router.proc, topo.router_host,
                                    udp=topo.router_over_udp)
        le = topo.endpoints[roster.LAUNCHER]
        if le.keystore is not None:  # the ids the ACL admits, for the judge to hold the trace's senders to
            from common.io.security import role_ids

            self._zids = role_ids(le.keystore)
        self._session = zenoh.open(zenoh_config(le.zenoh_config, le.mode, list(le.connect), list(le.listen),
                                                le.keystore, roster.LAUNCHER, self.auth,
                                                LOCKSTEP_PATIENCE_S if self.scenario.run.clock == "lockstep" else None))
        self._control = control = RunControl(self._session, self.run_id)
        if self._emulator is not None and self.scenario.radio is not None:
            self._relay = self._session.declare_subscriber(keys.all_states(self.run_id), self._relay_position)
        # the recorder first, alive (subscribed) before anyone else starts: the trace then has
        # every process's log from its first line sent over Zenoh
        sup.spawn(roster.RECORDER, "deploy.nodes.recorder",
                  common + ["--out", str(self.trace), *self._bound_args] + topo.endpoints[roster.RECORDER].flags())
        control.wait(control.alive, {roster.RECORDER}, "alive", check=sup.check)
        sup.spawn(roster.FIELD, "field_service", common + topo.endpoints[roster.FIELD].flags())
        for a in roster.AGENTS:
            sup.spawn(a, "agents", ["--id", a] + common + topo.endpoints[a].flags())
        control.wait_linked(check=sup.check)  # a child not alive in time fails the run, named (LaunchError)
        self._launch_to_alive = time.monotonic() - self._t_launch
        if self.live:
            self._start_live(topo.endpoints[roster.LIVE], common)

    def _start_live(self, endpoint, common: list[str]) -> None:
        """The live view, beside the run: linked to every process (the last of the mesh) and
        listening on its port before the clock starts, so a viewer sees the run from its first
        step; if it does not come up, the run goes on without it (said)."""
        from deploy.nodes.live import SERVING

        host, port = self.live
        child = self.supervisor.spawn(roster.LIVE, "deploy.nodes.live",
                                      common + ["--host", host, "--port", str(port)] + endpoint.flags())
        deadline = time.monotonic() + LIVE_UP_S
        while time.monotonic() < deadline and child.exit_code is None:
            if SERVING in child.log_path.read_text(errors="replace"):  # its own word: serving, subscribed
                self._say(f"live view: ws://{host}:{port} (Foxglove: Open connection, Foxglove WebSocket)")
                return
            time.sleep(0.05)
        self._say(f"live view not serving on {host}:{port} after {LIVE_UP_S:.0f} s (its log: {child.log_path}); "
                  "the run goes on without it", "WARNING")

    def _start_clock(self) -> None:
        """The common start time, broadcast (and the link emulator's clock set to it)."""
        if self.scenario.run.clock == "lockstep":
            self._coordinator = Coordinator(self._session, self.run_id, self.scenario.faults, self.supervisor,
                                            self._say_safely, self._zids, radio=self.scenario.radio,
                                            dt=self.scenario.run.dt, pace=self.pace)
        self._start_wall = self._control.start()
        if self._emulator is not None:
            self._emulator.start_at(self._start_wall)
        self._say(f"run {self.run_id}: all alive after {self._launch_to_alive:.2f} s; started "
                  f"({self.scenario.run.clock} clock)")

    def _follow(self) -> None:
        """The run's clock -- the lockstep coordinator, or the wall clock with the process faults
        on it -- until every agent has finished."""
        sup = self.supervisor
        if self._coordinator is not None:
            self.lockstep = self._coordinator.run()
            # the agents only report and exit after the final tick -- once the recorder holds
            # their messages, then their close sends what they still queued for a process that
            # fell behind (LOCKSTEP_PATIENCE_S each)
            limit = 30.0 + 2 * LOCKSTEP_PATIENCE_S
        else:
            self._clock = WallClock(self._start_wall, self.scenario.run.time_scale, "launcher-clock")
            sup.schedule_process_faults(self.scenario.faults, self._clock, self._say_safely)
            limit = 2 * self._clock.wall_remaining(self.scenario.run.duration) + 30.0
        running = sup.wait_finished(frozenset(roster.AGENTS), limit)
        if running:
            raise LaunchError(f"{', '.join(sup.describe(r) for r in sorted(running))} still running "
                              f"{limit:.0f} s after the start")

    def _end(self, outcome: str, error: str | None) -> None:
        """The launcher's outcome into the trace, then ``stop``; after a run that finished, the
        field service and the recorder are given time to end by themselves (:func:`wait_finishing`)."""
        self._ended_wall_s = self._wall_s()
        if self._control is None:
            return
        sup = self.supervisor
        try:
            if outcome == "interrupted":
                self._say_safely("interrupted (Ctrl-C or SIGTERM): stopping the run", "WARNING")
            if self._relay_dropped:
                self._say_safely(f"dropped {self._relay_dropped} messages on the agents' state keys that were no "
                                 "state of that agent: not relayed to the link emulator's radio", "WARNING")
            injected = self.supervisor.injected + (self._coordinator.injected if self._coordinator is not None else [])
            # SIGTERM follows at once after a run that did not finish: the outcome must be in first
            self._control.end(outcome, error, injected, self._ended_wall_s, self.scenario,
                              wait_recorded=outcome != "finished",
                              protocol=self._coordinator.protocol() if self._coordinator is not None else None,
                              zids=self._zids)
            if outcome != "finished":
                return  # SIGTERM follows (tear-down); the recorder finishes the file on it
            t0 = time.monotonic()
            behind = wait_finishing(sup, self.trace)
            if behind:
                self.log(f"warning: {', '.join(sup.describe(r) for r in sorted(behind))} still running "
                         f"{time.monotonic() - t0:.0f} s after the run's stop message: ended by SIGTERM")
        except KeyboardInterrupt:  # a second Ctrl-C: the tear-down stops everything
            pass
        except ChildFailed as err:  # died while it finished (a killed recorder: the trace says so)
            self.log(f"warning: {err}")
        except Exception as err:  # the session is going down: the tear-down stops everything
            self.log(f"warning: the run's end not told over Zenoh ({type(err).__name__}: {err})")

    def _wall_s(self) -> float | None:
        """The run's wall time so far: the lockstep coordinator's, else from the common start time."""
        if self.lockstep is not None:
            return self.lockstep["lockstep_wall_s"]
        return time.time() - self._start_wall if self._start_wall else None

    def _tear_down(self) -> None:
        """Stop every child, the clocks, the session, the emulator; remove the run's keys and
        namespaces -- whatever state the run got to."""
        if self._clock is not None:
            self._clock.close()  # process faults not yet due are not injected
        if self._coordinator is not None:
            with contextlib.suppress(Exception):  # the session may be going down
                self._coordinator.close()
        with _signals_deferred():  # a second Ctrl-C must not abandon children mid-stop
            if self._emulator is not None and self._session is not None:
                self._emulator.snapshot(2.0)  # the counters up to now, into the trace before the recorder stops
            self.supervisor.stop_all()
            if self._control is not None:
                self._control.close()
            if self._session is not None:
                close_session(self._session)
                self._session = None
            if self._emulator is not None:
                self.netem = self._emulator.stop()
            if self._keys_dir is not None:
                shutil.rmtree(self._keys_dir, ignore_errors=True)  # the run's keys die with it
            if self._nodes:
                errors = netns.remove(self._nodes)
                if errors:
                    self.log("warning: network namespaces not removed (triseek netem cleanup removes them): "
                             + "; ".join(errors))

    def _make_keystore(self, hosts: dict | None = None) -> Path | None:
        """A secure run's keystore, in a private temporary folder removed when the run ends
        (never in the run folder: the keys are secrets, the folder is shared)."""
        from common.io.security import made_env, make_keystore

        if not self.secure:
            return None
        if self._given_keystore is not None:
            return Path(self._given_keystore)  # checked by each process that uses it
        remove_stale_keystores()
        self._keys_dir = Path(tempfile.mkdtemp(prefix=f"{KEYS_PREFIX}{os.getpid()}-"))  # mode 0700
        made = make_keystore(self._keys_dir, self.run_id, self.layout, hosts)
        self.supervisor.env.update(made_env(made))
        return made

    def _start_emulator(self):
        """Packet emulation: a namespace per child, the link emulator between them (the launcher
        stays on the host, behind a TUN device of its own). Stale namespaces of killed runs go first."""
        from deploy.netem.control import EmulatorProcess

        missing = netns.missing_privilege()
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
                    "nodes": [vars(n) for n in nodes.values()],
                    "pcap": None if self.pcap_snaplen is None else {"path": str(self.out_dir / PCAP_FILE),
                                                                     "snaplen": self.pcap_snaplen}}
            emulator = EmulatorProcess(spec, self.out_dir, self._publish_netem)
            emulator.wait_ready(ALIVE_TIMEOUT_S)
        except BaseException:
            if emulator is not None:
                emulator.stop()
            netns.remove(nodes)
            raise
        return nodes, emulator

    def _relay_position(self, sample) -> None:
        """An agent's state: where it was, to the link emulator's radio (packet plane). Its link
        to us is never faulted, so a position is as old as the state's step and its transit;
        what is no state of the agent its key names is counted and dropped (the ACL lets only
        that agent publish there); the emulator refuses a stamp ahead of its clock."""
        try:
            msg = keys.state_on(self.run_id, str(sample.key_expr), sample.payload.to_bytes())
        except messages.MessageError:
            self._relay_dropped += 1  # said in the trace's log at the end (Launcher._end)
            return
        self._emulator.position(msg.sender, msg.stamp, msg.position)

    def _publish_netem(self, stats: dict) -> None:
        """The emulator's counters, into the trace (``netem/stats``); from its reader thread."""
        if self._session is None:
            return
        self._netem_seq += 1
        self._session.put(keys.netem(self.run_id), messages.encode(
            messages.Netem("netem", self._netem_seq, float(stats.get("sim", 0.0)), stats)))

    def _say(self, text: str, level: str = "INFO") -> None:
        """Print ``text`` and put it in the trace's log (``log/launcher``)."""
        self.log(text)
        self._control.log(text, level)

    def _say_safely(self, text: str, level: str = "INFO") -> None:
        if self._control is None:
            self.log(text)
            return
        try:
            self._say(text, level)
        except Exception as err:  # the session is going down: the text is still printed
            self.log(f"{text} (not in the trace: {type(err).__name__}: {err})")

    # -- summary --------------------------------------------------------------------------
    def summarise(self, outcome: str, error: str | None, wall_s: float | None, launch_to_alive: float | None) -> dict:
        """The run's verdict (:func:`common.io.judge.judge` of its trace) and what only the
        launcher knows: how it was run, the wall time, the start-up, the processes' exit codes,
        ``launch_wall_s`` (the wall time as the launcher measured it: the verdict's ``wall_s`` is
        the same number when the launcher's outcome reached the trace), and ``launch_error`` --
        the launcher's error when its outcome did not reach the trace (the recorder was gone),
        which ``reason`` then also gives."""
        from common.io.judge import failed, judge

        sc = self.scenario
        if not self.trace.exists():
            verdict = failed(error or "no trace was written")
        else:
            try:
                verdict = judge(read_trace(self.trace), sc)
            except TraceError as err:
                verdict = failed(f"trace unreadable: {err}")
        planned = set(ProcessSchedule(sc.faults).injected)
        for text in verdict.reasons:  # what the plan asked for is no surprise; the rest is said
            if text not in planned and verdict.status != "failed":
                print(f"triseek: warning: {text}", file=sys.stderr)
        launch_error = error if error and not any(error in r for r in verdict.reasons) else None
        return {
            "scenario": sc.name,
            "run_id": self.run_id,
            "trace": str(self.trace),
            **verdict.as_dict(),
            "reason": "; ".join([*verdict.reasons, *([launch_error] if launch_error else [])]) or None,
            "launch_error": launch_error,
            "launch_wall_s": wall_s,
            "clock": sc.run.clock,
            "time_scale": sc.run.time_scale if sc.run.clock == "wall" else None,
            **({"lockstep": self.lockstep} if self.lockstep is not None else {}),
            "layout": self.layout,
            "security": ("none (--insecure)" if not self.secure
                         else "user/password + ACL at the router" if self.auth == "password" else "mutual TLS + ACL"),
            "emulation": sc.emulation,
            "transport": sc.transport,
            **({"netem": self.netem} if self.netem is not None else {}),
            "gradient": sc.gradient_mode,
            "launch_to_alive_s": launch_to_alive,
            "processes": self.supervisor.processes(),
        }


def wait_finishing(sup: Supervisor, trace: Path, first_s: float = FINISH_TIMEOUT_S, stall_s: float = FINISH_STALL_S,
                   limit_s: float = FINISH_LIMIT_S) -> set[str]:
    """Wait for the field service and the recorder to end by themselves after the stop message:
    ``first_s``, then, while the recorder is still running, as long as ``trace`` grew in the last
    wait (its own progress), in waits of ``stall_s``, at most ``limit_s`` in all. Returns the
    roles still running."""
    roles, done = frozenset({roster.FIELD, roster.RECORDER}), frozenset(roster.AGENTS)
    deadline = time.monotonic() + limit_s
    size = _size(trace)
    behind = sup.wait_finished(roles, min(first_s, limit_s), done=done)
    while roster.RECORDER in behind:
        grown, left = _size(trace), deadline - time.monotonic()
        if grown <= size or left <= 0:
            break
        size = grown
        behind = sup.wait_finished(roles, min(stall_s, left), done=done)
    return behind


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:  # not made (yet), or gone: no progress
        return -1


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
