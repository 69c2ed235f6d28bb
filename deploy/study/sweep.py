"""``triseek sweep SWEEP.toml``: the degradation study -- a grid of link faults x any scenario keys
x estimators x seeds, each point one run (in-process by default, on a Dask cluster with
``--cluster``, real processes with ``--engine zenoh``), compared with the ideal system and the
LMI bound.

The sweep file and its checks are :mod:`deploy.study.sweepfile`, one point's run and row
:mod:`deploy.study.point`; this module runs the points and writes the results, and every name a
caller needs is importable from it.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from common.scenario import Scenario, parse_scenario
from deploy.study.journal import ROWS_FILE, ResumeError, RowsFile, leftovers, point_key, remove, setup_of
from deploy.study.point import METRICS, arithmetic, error_row, point_label, run_point
from deploy.study.sweepfile import MAX_POINTS, Sweep, load_sweep

__all__ = ["CLUSTER_RESUBMITS", "JOBS_PER_CORE", "MAX_POINTS", "METRICS", "ResumeError", "Sweep", "SweepInterrupted",
           "arithmetic", "check_jobs", "load_sweep", "point_label", "progress_printer", "run_on_cluster", "run_point",
           "run_sweep", "sweep_tasks"]

#: Worker processes a sweep may start per CPU core: an in-process point keeps one core busy, so
#: more only adds interpreters and memory.
JOBS_PER_CORE = 2


def check_jobs(jobs: int) -> None:
    """``ValueError`` for more worker processes than :data:`JOBS_PER_CORE` per core of this machine."""
    cores = os.cpu_count() or 1
    if jobs > JOBS_PER_CORE * cores:
        raise ValueError(f"--jobs {jobs}: at most {JOBS_PER_CORE * cores} ({JOBS_PER_CORE} per core, "
                         f"{cores} cores here)")


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a sweep: ``done`` of its ``total`` points have their rows in ``rows`` (the
    file a run of the same sweep into the same folder resumes from)."""

    def __init__(self, done: int, total: int, rows: Path):
        super().__init__(f"{done} of {total} points done")
        self.done, self.total, self.rows = done, total, rows


def sweep_tasks(sweep: Sweep, out: Path, engine: str = "inproc", clock: str | None = None,
                emulation: str | None = None, transport: str | None = None, congestion: str | None = None,
                secure: bool = True) -> tuple[list[dict], list[tuple], dict[str, dict]]:
    """The points, each one's :func:`run_point` argument, and the ideal run and bound of each
    distinct scenario the non-fault axes make (by :func:`_combo_key`).

    Parameters
    ----------
    sweep : Sweep
        The validated sweep file.
    out : Path
        The sweep's folder: a point's trace goes to ``out/traces/`` (with ``traces = true``), a
        Zenoh point's run folder to ``out/runs/``.
    engine : {"inproc", "zenoh"}
        In-process, or real processes over Zenoh.
    clock : {"lockstep", "wall"}, optional
        The Zenoh engine's clock (default: the base scenario's).
    emulation, transport, congestion : str, optional
        The Zenoh engine's ``[network]`` keys; packet emulation puts a point on the wall clock
        in real time (time_scale 1).
    secure : bool
        Mutual TLS and the ACL for the Zenoh engine (``False``: ``--insecure``).

    Returns
    -------
    points : list of dict
        :meth:`Sweep.points`.
    tasks : list of tuple
        Each point's :func:`run_point` argument, in the same order.
    references : dict
        By :func:`_combo_key`: the ideal run's final error and time to 1 m, and the bound.
    """
    from common import ideal
    from common.io.memo import bound_of

    points = sweep.points()
    references: dict[str, dict] = {}
    by_dynamics: dict[str, dict] = {}
    for p in points:
        combo = _combo_key(sweep, p)
        if combo not in references:
            sc = parse_scenario(sweep.scenario_doc({**p, "delay": 0.0, "loss": 0.0, "seed": sweep.seeds[0]}, engine),
                                sweep.path)
            dyn = _dynamics_key(sc)
            if dyn not in by_dynamics:
                ref = ideal.simulate(sc)
                by_dynamics[dyn] = {"final_error_m": float(ref.error[-1]), "time_to_1m_s": ref.time_to_within[1.0],
                                    "bound": bound_of(sc)}
            references[combo] = {**{k: p[k] for k, _v in sweep.extra}, **by_dynamics[dyn]}
    tasks = []
    for p in points:
        doc = sweep.scenario_doc(p, engine)
        if engine == "zenoh" and clock is not None:
            doc["run"]["clock"] = clock
        if engine == "zenoh" and (emulation or transport or congestion):
            net = doc.setdefault("network", {})
            net.update({k: v for k, v in (("emulation", emulation), ("transport", transport),
                                          ("congestion", congestion)) if v})
            if net.get("emulation") == "packet":
                doc["run"].update(clock=clock or "wall", time_scale=1.0)
        trace = str(out / "traces" / f"{doc['name']}.mcap") if sweep.traces else None
        if trace:
            (out / "traces").mkdir(exist_ok=True)
        tasks.append((doc, p, engine, trace, references[_combo_key(sweep, p)]["bound"], str(out), secure))
    return points, tasks, references


def run_sweep(sweep: Sweep, engine: str = "inproc", jobs: int = 1, out: Path | None = None,
              progress=None, clock: str | None = None, emulation: str | None = None,
              transport: str | None = None, congestion: str | None = None, secure: bool = True,
              cluster: str | None = None, cluster_timeout: float | None = None, fresh: bool = False,
              log=None, plots: bool = True) -> dict:
    """Run every point not yet done; write ``results.csv``, ``cells.csv``
    (:mod:`deploy.study.stats`), ``results.json`` and (unless ``plots`` is false) the plots
    into ``out``.

    Each row is appended to ``out/results.jsonl`` (:mod:`deploy.study.journal`) as its point
    ends. A folder holding that file from the same setup is resumed: its rows are kept, the
    other points run, after what an unfinished point left there (its run folder, its trace) is
    removed. The files written at the end hold every row in the points' order, as a sweep never
    interrupted writes them.

    Parameters
    ----------
    sweep : Sweep
        The validated sweep file.
    engine : {"inproc", "zenoh"}
        In-process, or real processes over Zenoh.
    jobs : int
        Worker processes (spawned, never forked); with ``cluster="local"``, the local cluster's.
    out : Path, optional
        The results folder (default: ``runs/sweep-<run id>``).
    progress : callable, optional
        ``progress(done, total, elapsed_s, row)`` as each point ends (:func:`progress_printer`).
    clock : {"lockstep", "wall"}, optional
        The Zenoh engine's (default: the base scenario's, lockstep unless it says wall).
    emulation, transport, congestion : str, optional
        The Zenoh engine's ``[network]`` keys; packet emulation runs on the wall clock in real
        time (time_scale 1).
    secure : bool
        Mutual TLS and the ACL for the Zenoh engine (``False``: ``--insecure``).
    cluster : str, optional
        Run the points on a Dask scheduler at this address, or ``"local"``
        (:func:`run_on_cluster`) -- the same rows, but ``wall_s``.
    cluster_timeout : float, optional
        Wall seconds for all the points on the cluster (``None``: no limit).
    fresh : bool
        Start over: the rows file's rows are dropped and every point's leftovers removed.
    log : callable, optional
        ``log(line)`` for what the sweep does besides running points (resuming, removing
        leftovers).
    plots : bool
        Draw the plots (:func:`~common.io.plotting.plot_sweep`, :func:`~common.io.plotting.plot_sweep_bands`);
        without them ``plots`` is empty (the same sweep into the same ``out`` with them draws
        them later, its points kept). Either way the figures an earlier sweep drew in ``out``
        are removed first.

    Returns
    -------
    dict
        What ``results.json`` holds: the sweep's settings, the references, the rows
        (``results``), the cells and the plots' paths; ``resumed``, the rows kept from an
        earlier run, when there are any.

    Raises
    ------
    ValueError
        ``jobs`` above :func:`check_jobs`'s limit.
    ResumeError
        ``out`` holds another setup's rows, a damaged rows file, or a point's leftovers with no
        rows file (without ``fresh``).
    SweepInterrupted
        Ctrl-C: the finished points' rows are in the rows file; the files of the end are not
        written.
    """
    from deploy.run.launcher import run_id_for

    check_jobs(jobs)
    say = log or (lambda _line: None)
    out = out or Path("runs") / f"sweep-{run_id_for(sweep.name)}"
    out.mkdir(parents=True, exist_ok=True)
    points, tasks, references = sweep_tasks(sweep, out, engine, clock=clock, emulation=emulation,
                                            transport=transport, congestion=congestion, secure=secure)
    fingerprint = arithmetic()
    if not fresh and not (out / ROWS_FILE).exists():
        # removed only when this folder's rows file says its point never finished
        found = next((path for t in tasks for path in leftovers(out, t[0]["name"])), None)
        if found is not None:
            raise ResumeError(f"{out}: holds {found} of this sweep's points but no {ROWS_FILE} to resume from; "
                              "give another --out, or --fresh to remove what its points left")
    rows_file = RowsFile(out, setup_of(sweep.name, tasks, fingerprint["fingerprint"]), fresh=fresh)
    results: list[dict | None] = [rows_file.rows.get(point_key(p)) for p in points]
    pending = [n for n, r in enumerate(results) if r is None]
    stale = [path for n in pending for path in leftovers(out, tasks[n][0]["name"])]
    if len(pending) < len(points):
        say(f"resuming {out}: {len(points) - len(pending)} of {len(points)} points done, {len(pending)} to run")
    if stale:
        for path in stale:
            remove(path)
        say(f"removed what {len(stale)} unfinished points' runs left in {out} (run folders, traces)")
    t0 = time.perf_counter()
    report = progress or (lambda done, total, elapsed, r: None)

    kept = len(rows_file.rows)

    def done(i: int, row: dict) -> None:
        results[pending[i]] = row
        rows_file.append(points[pending[i]], row)
        report(len(rows_file.rows) - kept, len(pending), time.perf_counter() - t0, row)

    todo = [tasks[n] for n in pending]
    try:
        if cluster is not None and todo:
            run_on_cluster(todo, cluster, jobs, done, timeout=cluster_timeout)
        elif jobs > 1 and todo:
            _run_in_pool(todo, min(jobs, len(todo)), done, say)
        else:
            for i, t in enumerate(todo):
                done(i, run_point(t))
    except KeyboardInterrupt:
        raise SweepInterrupted(len(rows_file.rows), len(points), rows_file.path) from None
    finally:
        rows_file.close()
    wall = time.perf_counter() - t0
    first = references[_combo_key(sweep, points[0])]
    summary = {
        "sweep": sweep.name,
        "file": sweep.path,
        "engine": engine,
        "clock": ("virtual" if engine == "inproc"
                  else clock or ("wall" if emulation == "packet" else sweep.base.run.clock)),
        **({"emulation": emulation or sweep.base.emulation, "transport": transport or sweep.base.transport,
            "congestion": congestion or sweep.base.congestion} if engine == "zenoh" else {}),
        "jobs": jobs,
        **({"cluster": cluster} if cluster is not None else {}),
        "runs": len(results),
        **({"resumed": len(points) - len(pending)} if len(pending) < len(points) else {}),
        "duration_s": sweep.duration,
        "links": [list(l) for l in sweep.links],
        "jitter_fraction": sweep.jitter_fraction,
        "wall_s": wall,
        "simulated_s_per_wall_s": len(pending) * sweep.duration / wall if wall > 0 else 0.0,
        "arithmetic": fingerprint,
        "axes": list(sweep.columns),
        "ideal": {"final_error_m": first["final_error_m"], "time_to_1m_s": first["time_to_1m_s"]},
        "bound": first["bound"],
        "references": [{k: v for k, v in r.items() if k != "bound"} | {"bound_m": r["bound"].get("bound_m")}
                       for r in references.values()],
        "out": str(out),
        "results": results,
    }
    for drawn in _drawn_before(out):  # the folder holds this sweep's figures only (if any)
        drawn.unlink(missing_ok=True)
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    fields = [*sweep.columns, "seed", *METRICS]
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(results)
    from deploy.study.stats import cells, write_cells_csv

    summary["cells"] = cells(summary)
    write_cells_csv(summary, summary["cells"], out / "cells.csv")
    summary["plots"] = []
    if plots:
        from common.io.plotting import plot_sweep, plot_sweep_bands

        summary["plots"] = [str(p) for p in plot_sweep(summary, out) + plot_sweep_bands(summary, out)]
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    return summary


def _drawn_before(out: Path) -> list[Path]:
    """The figures an earlier sweep into ``out`` drew, as its ``results.json`` lists them."""
    try:
        listed = json.loads((out / "results.json").read_text()).get("plots", [])
    except (OSError, ValueError, AttributeError):
        return []
    here = out.resolve()
    return [Path(p) for p in listed if isinstance(p, str) and Path(p).resolve().parent == here]


def _run_in_pool(tasks: list[tuple], jobs: int, done, say) -> None:
    """:func:`run_point` for every task in ``jobs`` spawned worker processes; ``done(n, row)`` as
    each ends. On Ctrl-C no queued point starts and the running ones finish and are kept: the
    workers ignore SIGINT, so a terminal's Ctrl-C (sent to them too) never cuts a point."""
    import concurrent.futures
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # never fork (Zenoh, and threads)
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_start,
                                                initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(run_point, t): n for n, t in enumerate(tasks)}
        reported = set()
        try:
            for f in concurrent.futures.as_completed(futures):
                reported.add(f)
                done(futures[f], f.result())
        except KeyboardInterrupt:
            say("Ctrl-C: no further point starts; waiting for the running ones")
            pool.shutdown(wait=True, cancel_futures=True)
            for f, n in futures.items():
                if f not in reported and not f.cancelled() and f.exception() is None:
                    done(n, f.result())
            raise


def _worker_start(parent: int) -> None:
    """A sweep worker's first call: it dies with the sweep, whatever kills it
    (:func:`~common.io.proc.die_with`), and leaves Ctrl-C to the sweep."""
    import signal

    from common.io.proc import die_with

    die_with(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


CLUSTER_RESUBMITS = 3  # a point whose worker died more often than the scheduler allows is sent again this often


def run_on_cluster(tasks: list[tuple], address: str, jobs: int, done, timeout: float | None = None) -> None:
    """:func:`run_point` for every task on a Dask distributed scheduler at ``address``
    (``tcp://host:8786``), or on a :class:`~dask.distributed.LocalCluster` of ``jobs`` worker
    processes (one thread each, on 127.0.0.1, closed after) for ``"local"``; ``done(n, row)`` as
    each point ends, in the order they end.

    A worker lost mid-run: the scheduler runs its points again elsewhere (up to its
    ``distributed.scheduler.allowed-failures``); a point that still comes back ``KilledWorker``
    or cancelled is submitted again, at most :data:`CLUSTER_RESUBMITS` times, then recorded as
    an error row. Worker processes are spawned, never forked (``multiprocessing-method``).

    Parameters
    ----------
    tasks : list of tuple
        The :func:`run_point` arguments (:func:`sweep_tasks`).
    address : str
        The scheduler (``tcp://host:8786``), or ``"local"``.
    jobs : int
        The local cluster's worker processes (unused with an address).
    done : callable
        ``done(n, row)`` for task ``n``, as each ends.
    timeout : float, optional
        Wall seconds for all the points (``TimeoutError`` past it; ``None``: no limit).
    """
    import dask
    from dask.distributed import Client, KilledWorker, LocalCluster, as_completed
    from distributed.client import FutureCancelledError

    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        local = (LocalCluster(n_workers=jobs, processes=True, threads_per_worker=1, host="127.0.0.1",
                              dashboard_address=None, protocol="tcp")
                 if address == "local" else None)
        try:
            with Client(local if local is not None else address) as client:
                futures = {client.submit(run_point, t, pure=False): n for n, t in enumerate(tasks)}
                tries = dict.fromkeys(futures.values(), 0)
                pending = as_completed(futures, timeout=timeout)
                for future in pending:
                    n = futures.pop(future)
                    try:
                        row = future.result()
                    except (KilledWorker, FutureCancelledError) as err:
                        if tries[n] < CLUSTER_RESUBMITS:
                            tries[n] += 1
                            again = client.submit(run_point, tasks[n], pure=False)
                            futures[again] = n
                            pending.add(again)
                            continue
                        row = error_row(tasks[n][1], err, None)
                    done(n, row)
        finally:
            if local is not None:
                local.close()


def _combo_key(sweep: Sweep, point: dict) -> str:
    """The point's values of the axes other than delay, loss, estimator and seed (one scenario)."""
    return json.dumps([point[k] for k, _v in sweep.extra])


def _dynamics_key(scenario: Scenario) -> str:
    """What the ideal closed loop and the LMI read of a scenario: two scenarios with the same key
    have the same ideal run and bound."""
    return json.dumps([[(t.amplitude, list(t.center), np.asarray(t.q).tolist()) for t in scenario.field.terms],
                       scenario.source.tolist(), [scenario.gains.k0, scenario.gains.k1, scenario.gains.k2],
                       scenario.formation.tolist(), scenario.initial.tolist(), scenario.run.duration, scenario.run.dt])



def progress_printer(stream=sys.stderr):
    """A progress line with an ETA: rewritten in place on a terminal, one line per run otherwise."""
    tty = stream.isatty()

    def show(done: int, total: int, elapsed: float, r: dict) -> None:
        eta = elapsed / done * (total - done)
        bar = "#" * int(30 * done / total)
        err = f"{r['final_error_m']:.3g} m" if r.get("final_error_m") is not None else "-"
        line = f"[{bar:<30s}] {done}/{total} {elapsed:5.1f} s, ETA {eta:5.1f} s | {point_label(r)}: final error {err}"
        stream.write(("\r" + line + " " * 8) if tty else line + "\n")
        if tty and done == total:
            stream.write("\n")
        stream.flush()

    return show
