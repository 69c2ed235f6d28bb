"""``triseek run``: start the distributed system, run it, stop it, summarise it from its trace.

Spawns (``subprocess``, a fresh interpreter each: never ``fork`` around Zenoh) the field service,
the recorder and the three agents — plus a router in the router layout — each with its own log
file; waits on liveliness until all are up; broadcasts a common start time; waits for the agents
to finish; stops every child (SIGTERM, then SIGKILL after a timeout); and writes
``summary.json`` computed from ``trace.mcap``. A child that dies ends the run with a message
naming it and a non-zero exit code; Ctrl-C stops everything and leaves a finished trace.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import keys, messages
from common.proc import TokenWatcher, close_session
from common.scenario import Scenario, load_scenario, to_toml
from common.trace import read_trace
from common.transport import zenoh_config

ZENOH_DIR = Path(__file__).resolve().parent / "zenoh"
LAYOUTS = ("peer", "router")
ALIVE_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
#: Wall seconds between the start broadcast and the common start time t = 0.
START_LEAD_S = 0.5


class LaunchError(RuntimeError):
    """The run could not be started or did not finish; the text says which process and why."""


@dataclass
class Child:
    role: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def exit_code(self):
        return self.proc.poll()


#: Listen ports are drawn below the kernel's ephemeral range (32768-60999 here): a port the OS
#: hands out for bind(0) is also what it hands out as the source port of outgoing connections,
#: and during a launch five processes open a dozen of those; and successive bind(0) calls can
#: return the same port (5 of 3000 sets of six did here).
_PORTS = (20000, 32000)
_random = random.Random()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now, outside the ephemeral range."""
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports on 127.0.0.1, each free (bindable) now, outside the ephemeral range."""
    chosen: list[int] = []
    for _ in range(200 * n):
        port = _random.randrange(*_PORTS)
        if port in chosen:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        chosen.append(port)
        if len(chosen) == n:
            return chosen
    raise LaunchError(f"no {n} free TCP ports in {_PORTS[0]}-{_PORTS[1]} on 127.0.0.1")


def _wait_port(port: int, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise LaunchError(f"router exited with code {proc.returncode} before listening")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.02)
    raise LaunchError(f"router not listening on port {port} after {timeout:.0f} s")


def prepare(scenario: Scenario, out_dir: Path, time_scale: float | None, duration: float | None,
            gradient: str | None) -> tuple[Scenario, Path]:
    """Write the resolved scenario (with overrides) to ``out_dir/scenario.toml`` and reload it."""
    doc = scenario.resolved()
    if time_scale is not None:
        doc["run"]["time_scale"] = float(time_scale)
    if duration is not None:
        doc["run"]["duration"] = float(duration)
    if gradient is not None:
        doc["network"]["gradient"] = gradient
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "scenario.toml"
    path.write_text(to_toml(doc))
    return load_scenario(path), path


class Launcher:
    def __init__(self, scenario: Scenario, scenario_file: Path, out_dir: Path, layout: str = "peer",
                 run_id: str | None = None, log=print):
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.scenario, self.scenario_file, self.out_dir, self.layout = scenario, scenario_file, out_dir, layout
        self.run_id = keys.check_run_id(run_id or f"{scenario.name}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
        self.children: list[Child] = []
        self.crashed: set[str] = set()  # roles we SIGKILLed on purpose (faults.processes)
        self.injected: list[str] = []  # what the injected process faults did, for the summary
        self.log = log
        self.trace = out_dir / "trace.mcap"

    # -- zenoh wiring ---------------------------------------------------------------------
    def _endpoints(self):
        roles = ["launcher", "field", "recorder", "0", "1", "2"]
        if self.layout == "router":
            self.router_port = free_port()
            router = f"tcp/127.0.0.1:{self.router_port}"
            client = {"zenoh_config": ZENOH_DIR / "client.json5", "mode": "client", "listen": [], "connect": [router]}
            return {r: dict(client) for r in roles}
        # Every process listens on its own port and connects to every process started before
        # it (the launcher first, which listens before any child starts), so each pair is linked
        # by one explicit connect -- the mesh does not depend on gossip alone, which once left
        # two agents unlinked here -- and no pair dials each other at once: with everyone
        # connecting to everyone, a simultaneous open now and then never completed (the
        # recorder's or an agent's open() hung, or the link never came up). Connections to
        # processes not listening yet are retried every 20-200 ms (peer.json5).
        ep = {r: f"tcp/127.0.0.1:{port}" for r, port in zip(roles, free_ports(len(roles)))}
        return {r: {"zenoh_config": ZENOH_DIR / "peer.json5", "mode": "peer", "listen": [ep[r]],
                    "connect": [ep[o] for o in roles[:n]]} for n, r in enumerate(roles)}

    @staticmethod
    def _flags(ep: dict) -> list[str]:
        flags = ["--zenoh-config", str(ep["zenoh_config"]), "--mode", ep["mode"]]
        for e in ep["listen"]:
            flags += ["--listen", e]
        for e in ep["connect"]:
            flags += ["--connect", e]
        return flags

    def _spawn(self, role: str, module: str, args: list[str]) -> Child:
        log_path = self.out_dir / f"{role if not role.isdigit() else 'agent' + role}.log"
        with log_path.open("wb") as logf:
            proc = subprocess.Popen([sys.executable, "-u", "-m", module, *args], stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True, cwd=os.getcwd())
        child = Child(role, proc, log_path)
        self.children.append(child)
        return child

    def _write_processes(self) -> None:
        (self.out_dir / "processes.json").write_text(json.dumps(
            [{"role": c.role, "pid": c.proc.pid, "log": str(c.log_path)} for c in self.children], indent=2))

    # -- the run --------------------------------------------------------------------------
    def run(self) -> dict:
        import zenoh

        # Theorem 1's bound (~1 s, mostly importing cvxpy) before anything runs: the recorder
        # caches it in the trace, so neither the run nor the recorder's shutdown pays for it
        from common.review import bound_of

        bound_args = []
        try:
            (self.out_dir / "bound.json").write_text(json.dumps(bound_of(self.scenario)))
            bound_args = ["--bound", str(self.out_dir / "bound.json")]
        except Exception as err:  # no cache: the recorder computes it when it finishes
            self.log(f"warning: Theorem 1's bound not computed ahead ({type(err).__name__}: {err})")
        t_launch = time.monotonic()
        eps = self._endpoints()
        common = ["--scenario", str(self.scenario_file), "--run", self.run_id]
        status, reason = "ok", None
        start_wall = launch_to_alive = None
        interrupted = False
        session = control = None
        watchers: list[TokenWatcher] = []
        timers: list[threading.Timer] = []
        try:
            try:
                if self.layout == "router":
                    router = self._spawn("router", "deploy.router", ["--listen", f"tcp/127.0.0.1:{self.router_port}"])
                    _wait_port(self.router_port, ALIVE_TIMEOUT_S, router.proc)
                le = eps["launcher"]
                session = zenoh.open(zenoh_config(le["zenoh_config"], le["mode"], le["connect"], le["listen"]))
                alive = TokenWatcher(session, keys.all_alive(self.run_id))
                ready = TokenWatcher(session, keys.all_ready(self.run_id))
                watchers = [alive, ready]
                control = session.declare_publisher(keys.control(self.run_id))
                self._spawn("field", "field_service", common + self._flags(eps["field"]))
                self._spawn("recorder", "deploy.recorder", common + ["--out", str(self.trace), *bound_args]
                            + self._flags(eps["recorder"]))
                for i in ("0", "1", "2"):
                    self._spawn(i, "agents", ["--id", i] + common + self._flags(eps[i]))
                self._write_processes()
                for watcher, roles, what in ((alive, {"field", "recorder", "0", "1", "2"}, "alive"),
                                             (ready, {"recorder", "0", "1", "2"}, "linked to their peers")):
                    missing = watcher.wait(roles, ALIVE_TIMEOUT_S, check=self._check_children)
                    if missing:
                        raise LaunchError(f"not {what} after {ALIVE_TIMEOUT_S:.0f} s: "
                                          + ", ".join(_name(r) for r in sorted(missing)))
                launch_to_alive = time.monotonic() - t_launch
                start_wall = time.time() + START_LEAD_S
                control.put(messages.encode(messages.Control("launcher", 1, 0.0, "start", start_wall)))
                self._say(session, f"run {self.run_id}: all alive after {launch_to_alive:.2f} s; started")
                timers = self._schedule_process_faults(session, start_wall)
                self._wait_agents(start_wall)
            except KeyboardInterrupt:
                interrupted = True
                status, reason = "interrupted", "stopped by Ctrl-C"
                if control is not None:
                    try:
                        self._say(session, "interrupted (Ctrl-C or SIGTERM): stopping the run", "WARNING")
                        self._send_stop(control)
                    except Exception:  # the session may already be going down; SIGTERM follows anyway
                        pass
            except LaunchError as err:
                status, reason = "failed", str(err)
                if session is not None:
                    with contextlib.suppress(Exception):
                        self._say(session, f"run failed: {err}", "ERROR")
            except zenoh.ZError as err:
                status, reason = "failed", f"cannot open the launcher's Zenoh session: {err}"
        finally:
            for t in timers:
                t.cancel()
            with _signals_deferred():  # a second Ctrl-C must not abandon children mid-stop
                self._stop_all()
                for w in watchers:
                    w.close()
                if control is not None:
                    control.undeclare()
                if session is not None:
                    close_session(session)
        wall_s = time.time() - start_wall if start_wall else None
        if status == "ok" and self.injected:
            status, reason = "degraded", "; ".join(self.injected)
        summary = self.summarise(status, reason, wall_s, launch_to_alive)
        (self.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        if interrupted:
            summary["_exit"] = 130
        return summary

    def _say(self, session, text: str, level: str = "INFO") -> None:
        """Print ``text`` and put it in the trace's log (``log/launcher``)."""
        self.log(text)
        self._log_seq = getattr(self, "_log_seq", 0) + 1
        session.put(keys.log(self.run_id, "launcher"),
                    messages.encode(messages.Log("launcher", self._log_seq, 0.0, level, text)))

    def _schedule_process_faults(self, session, start_wall: float) -> list[threading.Timer]:
        """The scenario's process faults as signals at their simulated times: SIGKILL for a
        crash, SIGSTOP then SIGCONT for a pause."""
        ts = self.scenario.run.time_scale
        by_role = {c.role: c for c in self.children}
        timers = []

        def fire(child: Child, sig: int, text: str) -> None:
            if child.exit_code is None:
                if sig == signal.SIGKILL:  # before the kill: the exit watcher must know it was us
                    self.crashed.add(child.role)
                try:
                    os.kill(child.proc.pid, sig)
                except ProcessLookupError:  # it exited on its own just now
                    return
                if sig != signal.SIGCONT:
                    self.injected.append(text)
                with contextlib.suppress(Exception):
                    self._say(session, f"fault injected: {text} (pid {child.proc.pid}, signal {signal.Signals(sig).name})",
                              "WARNING")

        for p in self.scenario.faults.processes:
            child = by_role[p.role]
            wait = start_wall + p.at / ts - time.time()
            sig = signal.SIGKILL if p.action == "crash" else signal.SIGSTOP
            timers.append(threading.Timer(max(0.0, wait), fire, (child, sig, p.describe())))
            if p.action == "pause":
                timers.append(threading.Timer(max(0.0, wait + p.duration / ts), fire, (child, signal.SIGCONT, "")))
        for t in timers:
            t.daemon = True
            t.start()
        return timers

    def _send_stop(self, control) -> None:
        control.put(messages.encode(messages.Control("launcher", 2, 0.0, "stop", 0.0)))

    def _check_children(self, finished_ok: set[str] = frozenset()) -> None:
        for c in self.children:
            code = c.exit_code
            if c.role in self.crashed and code == -signal.SIGKILL:
                continue  # the crash we injected
            if code is not None and not (c.role in finished_ok and code == 0):
                tail = c.log_path.read_text(errors="replace").strip().splitlines()[-3:]
                raise LaunchError(f"{_name(c.role)} (pid {c.proc.pid}) exited with code {code}"
                                  + (f": {' | '.join(tail)}" if tail else "") + f" (log: {c.log_path})")

    def _wait_agents(self, start_wall: float) -> None:
        """Block until the agents have exited (or a child fails): no polling, since periodic
        wake-ups of any process measurably delayed the agents on this VM."""
        sc = self.scenario
        expected = START_LEAD_S + sc.run.duration / sc.run.time_scale
        deadline = time.monotonic() + 2 * expected + 30.0
        agents = {c.role: c for c in self.children if c.role.isdigit()}
        exited = threading.Condition()

        def watch(child: Child) -> None:
            child.proc.wait()
            with exited:
                exited.notify_all()

        for c in self.children:
            threading.Thread(target=watch, args=(c,), daemon=True, name=f"watch-{c.role}").start()
        with exited:
            while True:
                self._check_children(finished_ok=set(agents))
                if all(c.exit_code == 0 or c.role in self.crashed for c in agents.values()):
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LaunchError(f"agents still running {2 * expected + 30:.0f} s after the start")
                exited.wait(remaining)

    def _stop_all(self) -> None:
        """SIGTERM, in order agents, field, recorder, router (so the trace sees the end); then SIGKILL."""
        order = {"0": 0, "1": 0, "2": 0, "field": 1, "recorder": 2, "router": 3}
        for c in self.children:  # a paused process cannot take SIGTERM
            if c.exit_code is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGCONT)
        for rank in sorted(set(order.values())):
            group = [c for c in self.children if order.get(c.role, 9) == rank and c.exit_code is None]
            for c in group:
                c.proc.send_signal(signal.SIGTERM)
            for c in group:
                try:
                    c.proc.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait(STOP_TIMEOUT_S)

    # -- summary --------------------------------------------------------------------------
    def summarise(self, status: str, reason: str | None, wall_s: float | None, launch_to_alive: float | None) -> dict:
        from common import ideal

        sc = self.scenario
        final_error = steps = misses = None
        latency = {}
        if self.trace.exists():
            try:
                tr = read_trace(self.trace)
                leader = tr.states.get("0", {})
                if leader:
                    last = max(leader)
                    steps = last
                    final_error = float(np.linalg.norm(np.array(leader[last].position) - sc.source))
                if tr.diags:
                    misses = int(sum(d.get("deadline_misses", 0) for d in tr.diags.values()))
                    latency = {r: {k: d.get(k) for k in ("latency_p50_s", "latency_p99_s", "latency_max_s")}
                               for r, d in sorted(tr.diags.items())}
            except Exception as err:  # a damaged trace is reported, not fatal to the summary
                reason = (reason + "; " if reason else "") + f"trace unreadable: {err}"
        return {
            "scenario": sc.name,
            "run_id": self.run_id,
            "trace": str(self.trace),
            "final_error_m": final_error,
            "ideal_final_error_m": float(ideal.simulate(sc).error[-1]),
            "steps": steps,
            "deadline_misses": misses,
            "wall_s": wall_s,
            "time_scale": sc.run.time_scale,
            "status": status,
            "reason": reason,
            "layout": self.layout,
            "gradient": sc.gradient_mode,
            "launch_to_alive_s": launch_to_alive,
            "state_latency_s": latency,
            "processes": [{"role": c.role, "pid": c.proc.pid, "exit_code": c.exit_code} for c in self.children],
        }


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


def _name(role: str) -> str:
    return f"agent {role}" if role.isdigit() else role


def start_external(session, run_id: str, scenario: Scenario, timeout: float = ALIVE_TIMEOUT_S, log=print) -> dict:
    """Coordinate a run whose processes were started by hand (e.g. on several hosts).

    Waits until the field service, the recorder and the three agents are alive and linked,
    broadcasts the start, waits until the agents' tokens go away (they exit when done), then
    broadcasts ``stop`` so the field service and the recorder finish. Returns a short report.
    """
    alive = TokenWatcher(session, keys.all_alive(run_id))
    ready = TokenWatcher(session, keys.all_ready(run_id))
    control = session.declare_publisher(keys.control(run_id))
    try:
        t0 = time.monotonic()
        for watcher, roles, what in ((alive, {"field", "recorder", "0", "1", "2"}, "alive"),
                                     (ready, {"recorder", "0", "1", "2"}, "linked to their peers")):
            missing = watcher.wait(roles, timeout)
            if missing:
                raise LaunchError(f"not {what} after {timeout:.0f} s: " + ", ".join(_name(r) for r in sorted(missing)))
        start_wall = time.time() + START_LEAD_S
        control.put(messages.encode(messages.Control("launcher", 1, 0.0, "start", start_wall)))
        log(f"run {run_id}: all alive after {time.monotonic() - t0:.2f} s; started")
        expected = START_LEAD_S + scenario.run.duration / scenario.run.time_scale
        deadline = time.monotonic() + 2 * expected + 30.0
        with alive.cond:
            while alive.roles & {"0", "1", "2"}:
                if time.monotonic() > deadline:
                    raise LaunchError(f"agents still running {2 * expected + 30:.0f} s after the start")
                alive.cond.wait(0.1)
        return {"run_id": run_id, "status": "ok", "wall_s": time.time() - start_wall}
    finally:
        # whatever happened, tell the hand-started processes that the run is over
        try:
            control.put(messages.encode(messages.Control("launcher", 2, 0.0, "stop", 0.0)))
        except Exception:  # the session may be going down: nothing more can be told
            pass
        alive.close()
        ready.close()
        control.undeclare()
