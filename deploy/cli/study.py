"""``triseek sweep``, ``sweep-stats`` and ``compare``: the degradation study and its statistics."""

from __future__ import annotations

import json
import sys

from common.scenario import CLOCKS
from deploy.cli._common import UsageError, add_network_arguments, count, in_file, out_folder, to_json
from deploy.study.sweep import JOBS_PER_CORE, MAX_POINTS


def cmd_sweep(args) -> int:
    import signal
    from pathlib import Path

    from deploy.study.sweep import (ResumeError, SweepInterrupted, check_jobs, load_sweep, progress_printer,
                                    run_sweep)

    try:
        check_jobs(args.jobs)
    except ValueError as err:
        raise UsageError(str(err)) from None
    sweep = load_sweep(args.sweep, max_points=None if args.force else MAX_POINTS)
    if args.cluster is not None and args.engine == "zenoh":
        raise UsageError("--cluster runs in-process points (--engine zenoh runs six processes a point, on this host)")
    if args.jobs > 1 and args.engine == "zenoh":
        raise UsageError("--engine zenoh runs one grid point at a time (six processes each on this machine)")
    if args.clock is not None and args.engine != "zenoh":
        raise UsageError("--clock is for --engine zenoh (the in-process engine runs in virtual time)")
    if (args.emulation or args.transport or args.congestion) and args.engine != "zenoh":
        raise UsageError("--emulation, --transport and --congestion are for --engine zenoh (the in-process engine "
                         "has no packets)")
    if args.emulation == "packet":
        from deploy.netem.netns import missing_privilege

        missing = missing_privilege()
        if missing:
            raise UsageError(missing)

    from deploy.cli import interrupt

    # SIGTERM stops a sweep as Ctrl-C does (its rows kept, a Zenoh point's processes stopped),
    # and Ctrl-C works in a sweep started with SIGINT ignored (a script's `cmd &`)
    old = {sig: signal.signal(sig, handler)
           for sig, handler in ((signal.SIGTERM, interrupt), (signal.SIGINT, interrupt))}
    try:
        summary = run_sweep(sweep, engine=args.engine, jobs=args.jobs, out=Path(args.out) if args.out else None,
                            clock=args.clock, emulation=args.emulation, transport=args.transport,
                            congestion=args.congestion, secure=not args.insecure, cluster=args.cluster,
                            progress=progress_printer(), fresh=args.fresh, plots=not args.no_plots,
                            log=lambda line: print(f"triseek: {line}", file=sys.stderr))
    except ResumeError as err:
        raise UsageError(str(err)) from None
    except SweepInterrupted as stop:
        print(("\n" if sys.stderr.isatty() else "") + f"triseek: sweep interrupted: {stop.done} of {stop.total} points "
              f"done, their rows in {stop.rows}; the same command again resumes it (--fresh starts over)",
              file=sys.stderr)
        return 130
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if args.json:
        print(to_json(summary))
        return _sweep_code(summary)
    extra = [c for c in summary["axes"] if c not in ("delay", "loss", "estimator")]
    print(f"{'delay':>6s} {'loss':>5s} {'estimator':9s} {'seed':>4s} {'final_error_m':>13s} {'to_1m_s':>8s} "
          f"{'peak_g_err':>10s} {'no_g':>5s} {'misses':>6s}  status" + "".join(f"  {c}" for c in extra))
    for r in summary["results"]:
        t1 = f"{r['time_to_1m_s']:.1f}" if r.get("time_to_1m_s") is not None else "never"
        pg = f"{r['peak_gradient_error']:.3g}" if r.get("peak_gradient_error") is not None else "-"
        fe = f"{r['final_error_m']:.4g}" if r.get("final_error_m") is not None else "-"
        print(f"{r['delay']:6g} {r['loss']:5g} {r['estimator']:9s} {r['seed']:4d} {fe:>13s} {t1:>8s} {pg:>10s} "
              f"{r.get('no_gradient_steps_leader', '-')!s:>5s} {r['deadline_misses']!s:>6s}  {r['status']}"
              + "".join(f"  {r[c]}" for c in extra))
    print(f"ideal: final error {summary['ideal']['final_error_m']:.4g} m, within 1 m at "
          f"{summary['ideal']['time_to_1m_s']} s; bound: {summary['bound'].get('bound_m')}")
    kept = f" ({summary['resumed']} kept from an earlier run)" if summary.get("resumed") else ""
    print(f"{summary['runs']} runs{kept} in {summary['wall_s']:.1f} s ({summary['simulated_s_per_wall_s']:.0f} "
          f"simulated s per wall s); results{' and plots' if summary['plots'] else ''} in {summary['out']}")
    return _sweep_code(summary)


def cmd_compare(args) -> int:
    """Sweeps of one grid run different ways, side by side (a table, a CSV and a plot)."""
    import csv
    from pathlib import Path

    from common.io.plotting import plot_comparison

    summaries = {}
    for item in args.sweeps:
        label, sep, path = item.partition("=")
        if not sep or not label:
            raise UsageError(f"{item!r}: expected LABEL=RESULTS.json (e.g. tcp=runs/sweep-x/results.json)")
        try:
            summaries[label] = json.loads(Path(path).read_text())
        except (OSError, ValueError) as err:
            raise UsageError(f"{path}: not a sweep's results.json ({err})") from None
        if not isinstance(summaries[label], dict) or "results" not in summaries[label]:
            raise UsageError(f"{path}: not a sweep's results.json (no results)")
    grids = {label: sorted((r["delay"], r["loss"]) for r in s["results"]) for label, s in summaries.items()}
    if len({tuple(g) for g in grids.values()}) != 1:
        raise UsageError("the sweeps do not have the same grid: " + "; ".join(f"{k}: {v}" for k, v in grids.items()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ("delivered_fraction", "delay_p50_s", "delay_p99_s", "packet_loss_fraction", "peak_gradient_error",
            "final_error_m", "deadline_misses", "status")
    rows = [{"delay": r["delay"], "loss": r["loss"], "seed": r["seed"], "estimator": r["estimator"], "run": label,
             **{k: r.get(k) for k in keys}} for label, s in summaries.items() for r in s["results"]]
    rows.sort(key=lambda r: (r["delay"], r["loss"], r["seed"], list(summaries).index(r["run"])))
    with (out / "comparison.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["run"])
        w.writeheader()
        w.writerows(rows)
    plot = plot_comparison(summaries, out / "comparison.png")
    if args.json:
        print(to_json({"rows": rows, "plot": str(plot)}))
        return 0
    print(f"{'delay':>6s} {'loss':>5s} {'run':8s} {'delivered':>9s} {'p50 s':>8s} {'p99 s':>8s} {'pkt loss':>8s} "
          f"{'peak g err':>10s} {'final m':>8s} {'misses':>6s}")

    def f(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else "-"

    for r in rows:
        print(f"{r['delay']:6g} {r['loss']:5g} {r['run']:8s} {f(r['delivered_fraction'], '9.3f')} "
              f"{f(r['delay_p50_s'], '8.4f')} {f(r['delay_p99_s'], '8.4f')} {f(r['packet_loss_fraction'], '8.3f')} "
              f"{f(r['peak_gradient_error'], '10.3g')} {f(r['final_error_m'], '8.4f')} {f(r['deadline_misses'], '6d')}")
    ideal = next(iter(summaries.values()))["ideal"]["final_error_m"]
    print(f"ideal final error {ideal:.4f} m; {out / 'comparison.csv'}, {plot}")
    return 0


def cmd_sweep_stats(args) -> int:
    """A sweep's cells (median final error with its bootstrap 95 % interval, divergence, time to
    1 m) and, with ``--compare AXIS=A,B``, B against A in every pair of cells that differ only there."""
    from pathlib import Path

    from deploy.study.stats import StatsError, axes_of, cells, compare, level_of, resolve_axis, write_cells_csv

    try:
        summary = json.loads(Path(args.results).read_text())
        table = cells(summary)
        comparison = None
        if args.compare:
            axis, sep, levels = args.compare.partition("=")
            try:
                pair = json.loads(levels) if levels.startswith("[") else levels.split(",")
            except ValueError:
                pair = None
            if not sep or not isinstance(pair, list) or len(pair) != 2:
                raise StatsError(f"--compare {args.compare!r}: expected AXIS=A,B (e.g. network.estimator=latest,aligned; "
                                 "list values as AXIS=[A,B] in JSON)")
            axis = resolve_axis(summary, axis)
            a, b = (level_of(summary, axis, p if isinstance(p, str) else json.dumps(p)) for p in pair)
            comparison = compare(summary, axis, a, b)
    except (OSError, ValueError) as err:  # StatsError is a ValueError, as is a JSON error
        raise UsageError(f"{args.results}: {err}") from None
    plots = []
    if args.out:
        from common.io.plotting import plot_sweep_bands

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_cells_csv(summary, table, out / "cells.csv")
        plots = [str(p) for p in plot_sweep_bands({**summary, "cells": table}, out, by=args.by)]
    if args.json:
        print(to_json({"cells": table, **({"comparison": comparison} if comparison is not None else {}),
                     **({"plots": plots} if args.out else {})}))
        return 0
    axes = axes_of(summary)

    def f(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else "-"

    print("  ".join(f"{a:>10s}" for a in axes) + f" {'n':>3s} {'median m':>9s} {'95 % interval':>21s} {'diverged':>8s} "
          f"{'converged':>9s} {'never 1m':>8s} {'to 1m s':>8s}")
    for c in table:
        print("  ".join(f"{json.dumps(c[a]) if not isinstance(c[a], str) else c[a]:>10s}" for a in axes)
              + f" {c['n']:3d} {f(c['median_final_error_m'], '9.4g')} [{f(c['ci_low'], '9.4g')}, {f(c['ci_high'], '9.4g')}]"
              f" {c['diverged_fraction']:8.2f} {c['converged_fraction']:9.2f} {c['never_within_1m_fraction']:8.2f}"
              f" {f(c['median_time_to_1m_s'], '8.1f')}")
    if comparison is not None:
        print(f"\n{comparison[0]['axis'] if comparison else args.compare}: {b!r} minus {a!r} (median final error, m)")
        others = [k for k in (comparison[0] if comparison else {}) if k not in
                  ("axis", "a", "b", "n_a", "n_b", "paired", "median_a", "median_b", "difference", "ci_low", "ci_high",
                   "excludes_zero")]
        for c in comparison:
            print("  ".join(f"{o} {c[o]}" for o in others) + f": {f(c['difference'], '+.4g')} "
                  f"[{f(c['ci_low'], '+.4g')}, {f(c['ci_high'], '+.4g')}]"
                  f"{' paired' if c['paired'] else ''}{' *' if c['excludes_zero'] else ''}")
        print("*: the 95 % interval excludes 0")
    if plots:
        print("plots: " + ", ".join(plots))
    return 0


def _sweep_code(summary: dict) -> int:
    """1 when a grid point could not run or its run failed (its row says why), else 0."""
    from deploy.study.sweep import point_label

    failed = [r for r in summary["results"] if not (r.get("status") == "ok" or str(r.get("status")).startswith("degraded"))]
    for r in failed:
        print(f"triseek: sweep point {point_label(r)}: {r['status']}", file=sys.stderr)
    return 1 if failed else 0


def _add_sweep(subparsers) -> None:
    """``triseek sweep``."""
    p = subparsers.add_parser("sweep", help="the degradation study: a grid of link faults x scenario keys x seeds")
    p.add_argument("sweep", type=in_file, help="a sweep file (deploy/sweeps/delay-loss.toml)")
    p.add_argument("--engine", choices=["inproc", "zenoh"], default="inproc",
                   help="in-process (default) or real processes over Zenoh")
    p.add_argument("--jobs", type=count, default=1, help="grid points run in parallel (in-process only; with "
                   f"--cluster local: the worker processes); at most {JOBS_PER_CORE} per CPU core")
    p.add_argument("--cluster", metavar="ADDRESS|local", help="send the points to a Dask scheduler "
                   "(tcp://host:8786), or to a local cluster of --jobs worker processes (local)")
    p.add_argument("--clock", choices=CLOCKS, help="the Zenoh engine's clock (default: the base scenario's, "
                   "lockstep); wall runs at the sweep file's [zenoh] time_scale")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--out", metavar="DIR", type=out_folder, help="results folder (default runs/sweep-<name>-<time>/); a folder of "
                   "an interrupted run of the same sweep is resumed")
    p.add_argument("--fresh", action="store_true", help="start over in --out: drop its rows and what its points left")
    p.add_argument("--force", action="store_true", help=f"run a grid of more than {MAX_POINTS} points")
    p.add_argument("--no-plots", action="store_true", help="write the results without their plots "
                   "(the same command again without it draws them, running nothing)")
    add_network_arguments(p)
    p.set_defaults(func=cmd_sweep)


def _add_sweep_stats(subparsers) -> None:
    """``triseek sweep-stats``."""
    p = subparsers.add_parser("sweep-stats", help="a sweep's cells with bootstrap intervals; two levels of an axis compared")
    p.add_argument("results", type=in_file, help="a sweep's results.json")
    p.add_argument("--compare", metavar="AXIS=A,B", help="B minus A in every pair of cells differing only in AXIS "
                   "(e.g. network.estimator=latest,aligned or delay=0,5)")
    p.add_argument("--out", metavar="DIR", type=out_folder, help="write cells.csv and the band plots into DIR")
    p.add_argument("--by", metavar="AXIS", help="the band plots' lines: one per level of AXIS (default: the "
                   "estimator if it has two levels, else the first other axis that does, else loss)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_sweep_stats)


def _add_compare(subparsers) -> None:
    """``triseek compare``."""
    p = subparsers.add_parser("compare", help="sweeps of one grid run different ways (app, TCP, UDP), side by side")
    p.add_argument("sweeps", nargs="+", metavar="LABEL=RESULTS.json", help="each sweep's results.json, labelled")
    p.add_argument("--out", required=True, metavar="DIR", type=out_folder, help="where comparison.csv and comparison.png go")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_compare)


#: Its commands, each added with its arguments and its function by ``adder(subparsers)``.
COMMANDS = {"sweep": _add_sweep, "sweep-stats": _add_sweep_stats, "compare": _add_compare}
