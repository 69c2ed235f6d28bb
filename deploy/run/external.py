"""``triseek start``: the launcher's part of a run whose processes were started by hand, e.g.
on several hosts (docs/multi-host.md)."""

from __future__ import annotations

import time

import numpy as np

from common import keys, messages, roster
from common.io.clock import WallClock
from common.scenario import Scenario
from deploy.run.coordinator import Coordinator, LockstepFailed
from deploy.run.protocol import ALIVE_TIMEOUT_S, LaunchError, RunControl


def start_external(session, run_id: str, scenario: Scenario, timeout: float = ALIVE_TIMEOUT_S, log=print) -> dict:
    """Coordinate a run whose processes were started by hand.

    Waits until the field service, the recorder and the three agents are alive and linked,
    broadcasts the start, follows the leader's states, waits until the agents' tokens go away
    (they exit when done), then puts the launcher's outcome in the trace and broadcasts
    ``stop`` so the field service and the recorder finish. Returns a short report: the outcome
    and the leader's final error as seen here; the run's verdict is ``triseek review`` of the
    recorder's trace.

    Parameters
    ----------
    session : zenoh.Session
        The launcher's, linked to the run's processes.
    run_id : str
        The run's id, as the processes were started with.
    scenario : Scenario
        The run's resolved scenario.
    timeout : float
        Wall seconds to wait for the processes' tokens.
    log : callable
        Where progress lines go.
    """
    run = RunControl(session, run_id)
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
    outcome, error, injected = "failed", "ended before the start", []
    coordinator = None
    try:
        t0 = time.monotonic()
        run.wait_linked(timeout)
        if scenario.run.clock == "lockstep":
            coordinator = Coordinator(session, run_id, scenario.faults, None, lambda text, _level="INFO": log(text),
                                      radio=scenario.radio, dt=scenario.run.dt)
        start_wall = run.start()
        log(f"run {run_id}: all alive after {time.monotonic() - t0:.2f} s; started ({scenario.run.clock} clock)")
        if coordinator is not None:
            try:
                coordinator.run()
            except LockstepFailed as err:
                raise LaunchError(str(err)) from None
            finally:
                coordinator.close()
                injected = coordinator.injected
            limit = 30.0
        else:
            limit = 2 * WallClock(start_wall, scenario.run.time_scale).wall_remaining(scenario.run.duration) + 30.0
        _wait_agents_gone(run, limit)
        final = last_state.get(roster.LEADER)
        outcome, error = "finished", None
        return {"run_id": run_id, "outcome": outcome, "clock": scenario.run.clock, "wall_s": time.time() - start_wall,
                "steps": None if final is None else final.step,
                "final_error_m": None if final is None else float(np.linalg.norm(np.array(final.position) - scenario.source))}
    except BaseException as err:
        outcome, error = ("interrupted", "stopped by Ctrl-C") if isinstance(err, KeyboardInterrupt) else ("failed", str(err))
        raise
    finally:
        # whatever happened, tell the hand-started processes that the run is over, and the
        # trace how it went
        try:
            run.end(outcome, error, injected, time.time() - run.start_wall if run.start_wall else None, scenario,
                    protocol=coordinator.protocol() if coordinator is not None else None)
        except Exception:  # the session may be going down: nothing more can be told
            pass
        leader_sub.undeclare()
        run.close()


def _wait_agents_gone(run: RunControl, limit: float) -> None:
    """Until the agents' ``alive`` tokens are gone (they exit when done), at most ``limit`` s."""
    alive = run.alive
    deadline = time.monotonic() + limit
    with alive.cond:
        while alive.roles & set(roster.AGENTS):
            if time.monotonic() > deadline:
                left = ", ".join(roster.name(r) for r in sorted(alive.roles & set(roster.AGENTS)))
                raise LaunchError(f"{left} still alive (liveliness) {limit:.0f} s after the start")
            alive.cond.wait(0.1)
