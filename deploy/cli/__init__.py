"""The ``triseek`` command.

Each subcommand parses its arguments, builds its inputs and calls a library function; results are
data first (``--json``), and human output and pictures are made from that data. A malformed
scenario exits with code 2 and one line naming the file, the key and what was expected.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from common import keys, roster
from common.law import SingularFormationError
from common.scenario import CLOCKS, MAX_COORDINATE_M, MAX_DURATION_S, ScenarioError, as_run_reads_it
from common.io.trace import TraceError
from deploy.catalog import DEFAULT_SCENARIO, load


def _number(kind, minimum, strict: bool):
    """An argparse type: ``kind`` (int or float), finite, ``> minimum`` if strict else ``>= minimum``."""
    word = "a whole number" if kind is int else "a number"
    bound = f"{'>' if strict else '>='} {minimum:g}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None
        if not np.isfinite(value) or (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(f"expected {word} {bound}, got {text!r}")
        return value

    return parse


_positive = _number(float, 0, strict=True)
_count = _number(int, 1, strict=False)
_seed = _number(int, 0, strict=False)


class UsageError(Exception):
    """Arguments that are each valid but do not fit together; exit code 2."""


#: Largest ``triseek ideal --batch``: its arrays are about 1 kB per run.
MAX_BATCH = 1_000_000


def _text(value) -> str:
    """A value as text output shows it: ``-`` where there is none (never Python's ``None``)."""
    if value is None or (isinstance(value, (dict, list, tuple)) and not value):
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={_text(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    return str(value)


def _json(result) -> str:
    """``result`` as strict JSON (:func:`common.io.jsonout.dumps`: a number that is not finite is ``null``)."""
    from common.io.jsonout import dumps

    return dumps(result)


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(_json(result))
        return
    for key, value in result.items():
        print(f"{key:24s} {_text(value)}")


def _print_present(result: dict) -> None:
    """``result``'s rows that apply: a key with no value (``None``, empty) is left out."""
    _print({k: v for k, v in result.items() if not (v is None or (isinstance(v, (dict, list, tuple)) and not v))},
           False)


#: What a verdict's one sentence (common.io.judge.sentence) already says, or a table shows.
_IN_SENTENCE = ("status", "reasons", "reason", "final_error_m", "ideal_final_error_m", "simulated_s", "wall_s", "trace")


# -- triseek ideal ---------------------------------------------------------------------------


def cmd_ideal(args) -> int:
    from common import ideal
    from common.scenario import RunSpec, check_schedule

    scenario = load(args.scenario)
    given = _given(scenario, ("--duration", args.duration), ("--dt", args.dt))
    duration = args.duration or scenario.run.duration
    try:
        if args.batch:
            dt = args.dt or scenario.run.dt
            if args.batch > MAX_BATCH:
                raise UsageError(f"--batch {args.batch}: at most {MAX_BATCH} runs")
            if args.spread > MAX_COORDINATE_M:
                raise UsageError(f"--spread {args.spread:g}: at most {MAX_COORDINATE_M:g} m")
            check_schedule(given, RunSpec(duration, dt, scenario.run.time_scale, scenario.run.seed), scenario.gains,
                           scenario.field, scheme="rk4")
            initial = ideal.random_initial_conditions(scenario, args.batch, args.seed, args.spread)
            res = ideal.simulate_batch(scenario, initial, duration, dt, time_limit=ideal.TIME_LIMIT_S)
            _print(batch_report(scenario, res, args), args.json)
            return 0
        check_schedule(given, RunSpec(duration, min(scenario.run.dt, duration), scenario.run.time_scale,
                                      scenario.run.seed), scenario.gains, scenario.field)
        run = ideal.simulate(scenario, duration=duration, time_limit=ideal.TIME_LIMIT_S)
        x_ss = ideal.steady_state(scenario)
    except ideal.IdealTimeLimit as err:
        raise ScenarioError(given, "run.duration", f"{err}; give a shorter --duration") from None
    except ideal.IdealError as err:
        raise ScenarioError(given, "", str(err)) from None
    result = ideal.report(scenario, run, x_ss)
    if args.plot:
        from common.io.plotting import plot_ideal

        plot_ideal(scenario, run, result["steady_state_error_m"], args.plot)
    _print(result, args.json)
    return 0


def _given(scenario, *arguments) -> str:
    """The scenario's file as an error names it, with the arguments given that change its values."""
    given = ", ".join(f"{flag} {value:g}" for flag, value in arguments if value is not None)
    return f"{scenario.path} (with {given})" if given else scenario.path


def batch_report(scenario, res, args) -> dict:
    def stats(a):
        a = a[np.isfinite(a)]
        if not a.size:
            return {"min": None, "median": None, "max": None}
        return {"min": float(a.min()), "median": float(np.median(a)), "max": float(a.max())}

    n = res.final_error.size
    return {
        "scenario": scenario.name,
        "runs": n,
        "seed": args.seed,
        "spread_m": args.spread,
        "duration_s": res.steps * (args.dt or scenario.run.dt),
        "dt_s": args.dt or scenario.run.dt,
        "final_error_m": stats(res.final_error),
        "time_to_1m_s": {**stats(res.time_to_1m), "never": int(np.isnan(res.time_to_1m).sum())},
        "wall_s": res.wall_s,
        "ns_per_system_step": res.wall_s / (n * res.steps) * 1e9,
    }


# -- triseek bound ---------------------------------------------------------------------------


def cmd_bound(args) -> int:
    from common.theory import bound_report, delay_bound, delay_margin

    scenario = load(args.scenario)
    if args.disc_radius is not None and args.disc_radius > MAX_COORDINATE_M:
        raise UsageError(f"--disc-radius {args.disc_radius:g}: at most {MAX_COORDINATE_M:g} m")
    if (args.compensation or args.estimator) and args.delay is None and not args.delay_margin:
        raise UsageError("--compensation and --estimator go with --delay or --delay-margin")
    if sum((args.delay is not None, args.delay_margin, args.check is not None)) > 1:
        raise UsageError("--delay, --delay-margin and --check: one at a time")
    if args.plot and not args.check:
        raise UsageError("--plot goes with --check")
    if args.speed is not None and args.delay is None:
        raise UsageError("--speed goes with --delay")
    if args.hold is not None and args.delay is None and not args.delay_margin:
        raise UsageError("--hold goes with --delay or --delay-margin")
    if args.hold is not None and not (math.isfinite(args.hold) and 0 <= args.hold <= MAX_DURATION_S):
        raise UsageError(f"--hold {args.hold:g}: expected simulated seconds >= 0")
    if args.speed is not None and not (math.isfinite(args.speed) and args.speed >= 0):
        raise UsageError(f"--speed {args.speed:g}: expected a speed >= 0 (m/s)")
    if args.delay is not None and not (math.isfinite(args.delay) and 0 <= args.delay <= MAX_DURATION_S):
        raise UsageError(f"--delay {args.delay:g}: expected simulated seconds in [0, {MAX_DURATION_S:g}]")
    result = bound_report(
        scenario, lam=None if args.best_lambda else args.lam, best_lambda=args.best_lambda,
        disc_radius=args.disc_radius, gh=args.gh,
    )
    if args.delay is not None:
        result = delay_bound(scenario, args.delay, args.compensation, base=result, estimator=args.estimator,
                             speed=args.speed, hold=args.hold)
    elif args.delay_margin:
        result = delay_margin(scenario, args.compensation, base=result, estimator=args.estimator, hold=args.hold)
    elif args.check:
        from deploy.study.boundcheck import check_runs, load_rows, plot_bound_vs_delay

        try:
            rows = load_rows(args.check)
        except (OSError, ValueError) as err:
            raise UsageError(str(err)) from None
        base = result
        result = check_runs(scenario, base, rows)
        if args.plot:
            result["plot"] = str(plot_bound_vs_delay(scenario, base, rows, result, args.plot))
        if not args.json:
            result = {k: ({kk: vv for kk, vv in v.items() if kk != "covered_runs"} if isinstance(v, dict) else v)
                      for k, v in result.items()}
        _print(result, args.json)
        return 1 if result["outside"] else 0
    _print(result, args.json)
    return 0


# -- triseek run / router ------------------------------------------------------------------


def _scenario_from_trace(path: str):
    from pathlib import Path

    from common.io.review import scenario_of
    from common.io.trace import read_trace

    return scenario_of(read_trace(path), Path(path))


def cmd_run(args) -> int:
    import signal
    from pathlib import Path

    from deploy.run.launcher import Launcher, RunRefused, prepare, run_id_for

    def sigterm(_signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, sigterm)
    # Ctrl-C stops a run cleanly even when the run was started with SIGINT ignored (a script's
    # `cmd &` does that, and Python then installs no handler): never a launcher that shrugs off
    # SIGINT while its children run on
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if args.from_trace and args.scenario is not None:
        raise UsageError("give a scenario or --from-trace, not both")
    scenario = _scenario_from_trace(args.from_trace) if args.from_trace else load(args.scenario or DEFAULT_SCENARIO)
    if args.keystore and args.insecure:
        raise UsageError("--keystore and --insecure contradict each other")
    if args.keystore:
        from common.io.security import SecurityError, keystore_run

        try:
            run_id = keystore_run(args.keystore)
        except SecurityError as err:
            raise UsageError(str(err)) from None
    else:
        run_id = run_id_for(scenario.name)
    out = Path(args.out) if args.out else _run_folder(run_id)
    overrides = {"run.time_scale": args.time_scale, "run.duration": args.duration,
                 "network.gradient": args.gradient, "run.clock": args.clock, **_network_overrides(scenario, args)}
    # the one parse of the scenario with its overrides, naming the user's file; prepare takes it
    # as it is, refuses what a run refuses and writes it, all before anything is made
    scenario = as_run_reads_it(scenario, overrides)
    if scenario.emulation == "packet":
        from deploy.netem.netns import missing_privilege

        missing = missing_privilege()
        if missing:
            raise UsageError(missing)
    try:
        scenario, path = prepare(scenario, out, layout=args.layout, secure=not args.insecure, auth=args.auth)
    except RunRefused as err:
        raise UsageError(str(err)) from None
    if args.insecure:
        print("triseek: warning: --insecure: plain TCP, no authentication, no access control: any process that "
              "reaches a port of this run can read it and change its result", file=sys.stderr)
    _warn_packet_time_scale(scenario)
    launcher = Launcher(scenario, path, out, layout=args.layout, run_id=run_id,
                        log=(lambda m: print(m, file=sys.stderr)) if args.json else print, secure=not args.insecure,
                        keystore=Path(args.keystore) if args.keystore else None, auth=args.auth)
    result = launcher.run()
    summary = result.summary
    if args.json:
        print(_json(summary))
    else:
        from common.io.judge import sentence

        print(sentence(summary, summary["trace"]))
        shown = {k: v for k, v in summary.items() if k not in (*_IN_SENTENCE, "processes", "state_latency_s", "netem",
                                                                "links", "launch_wall_s")}
        if summary.get("wall_s") is None:  # the launcher's outcome is not in the trace: its own measure
            shown["launch_wall_s"] = summary.get("launch_wall_s")
        _print_present(shown)
        print(f"{'processes':24s} " + ", ".join(f"{p['role']}:{p['pid']}:{p['exit_code']}" for p in summary["processes"]))
        if summary.get("netem"):
            print_packet_links(summary["netem"])
    return result.exit_code


def _run_folder(run_id: str):
    """``runs/<run id>``, for a run id that is one plain path component (a keystore's run id is
    checked as a Zenoh key chunk only, which allows ``..``)."""
    from pathlib import Path

    if not run_id or run_id.startswith((".", "-")) or "/" in run_id or "\\" in run_id:
        raise UsageError(f"run id {run_id!r} cannot name a folder under runs/ (it starts with '.' or '-', or holds "
                         "a separator); give --out")
    return Path("runs") / run_id


def print_packet_links(netem: dict) -> None:
    """The emulator's counters on the links between agents and the field service (all links: --json)."""
    from common.roster import LINK_ENDS

    print(f"\n{'link (packets)':18s} {'packets':>8s} {'lost':>6s} {'cut':>6s} {'q-drop':>6s} {'dup':>5s} "
          f"{'delay p50':>10s} {'p99':>8s} {'max':>8s}  (emulated, wall ms)")
    for name, c in sorted(netem.get("links", {}).items()):
        src, _, dst = name.partition("->")
        if src in LINK_ENDS and dst in LINK_ENDS:
            ms = [("-" if c.get(k) is None else f"{c[k]:.1f}") for k in ("delay_p50_ms", "delay_p99_ms", "delay_max_ms")]
            print(f"{name:18s} {c.get('packets', 0):8d} {c.get('lost', 0):6d} {c.get('partitioned', 0):6d} "
                  f"{c.get('queue_drops', 0):6d} {c.get('duplicated', 0):5d} {ms[0]:>10s} {ms[1]:>8s} {ms[2]:>8s}")


def _network_overrides(scenario, args) -> dict:
    """``--emulation`` / ``--transport`` as overrides. A scenario made for virtual time asked to
    run on real packets runs on the wall clock in real time unless told otherwise: the kernel's
    and Zenoh's timers (TCP retransmission, lease) do not follow a clock."""
    over = {"network.emulation": args.emulation, "network.transport": args.transport,
            "network.congestion": args.congestion}
    if args.emulation == "packet" and scenario.emulation != "packet":
        over["run.clock"] = args.clock or "wall"
        over["run.time_scale"] = args.time_scale or 1.0
    return over


def _warn_packet_time_scale(scenario) -> None:
    if scenario.emulation == "packet" and scenario.run.time_scale != 1.0:
        print(f"triseek: warning: packet emulation at time_scale {scenario.run.time_scale:g}: the link faults are "
              "scaled, but the kernel's and Zenoh's own timers (TCP retransmission, keep-alive, lease) run in real "
              f"time, i.e. {scenario.run.time_scale:g}x longer in simulated time than on a real network",
              file=sys.stderr)


def cmd_keystore(args) -> int:
    """``triseek keystore DIR --run ID``: a run's CA, certificates, keys and ACL, for several hosts."""
    from pathlib import Path

    from common.io.security import ROLES, make_keystore

    out = Path(args.dir)
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"{out}: not empty; a keystore is made in a new or empty folder")
    hosts: dict[str, list[str]] = {}
    for item in args.host:
        role, sep, host = item.partition("=")
        if not sep or role not in ROLES or not host:
            raise UsageError(f"--host {item!r}: expected ROLE=ADDRESS with ROLE one of {', '.join(ROLES)}")
        hosts.setdefault(role, []).append(host)
    run_id = keys.check_run_id(args.run)
    make_keystore(out, run_id, args.layout, hosts)
    print(f"keystore for run {run_id} in {out} (mode 0700; keys 0600): ca.pem, <role>.pem and <role>.key for "
          f"{', '.join(ROLES)}, acl.json. Copy to each host only its role's .key, every .pem and acl.json; "
          f"start each process with --keystore DIR --run {run_id}.")
    return 0


def cmd_netem(args) -> int:
    from deploy.netem import netns

    if args.netem_command == "serve":
        from deploy.netem.emulator import serve

        return serve(args.spec)
    missing = netns.missing_privilege()
    if missing:
        raise UsageError(missing.replace("packet emulation needs", "removing network namespaces needs"))
    removed, errors = netns.cleanup(everything=args.all)
    for name in removed:
        print(f"removed {name}")
    for e in errors:
        print(f"triseek: not removed: {e}", file=sys.stderr)
    if not removed and not errors:
        print("no network namespaces of triseek runs" + ("" if args.all else " whose launcher is gone"))
    return 1 if errors else 0


# -- triseek review / trace -----------------------------------------------------------------


def cmd_review(args) -> int:
    """The review on stdout; a damaged trace's (what is intact, the damage named) exits 2 with one
    line on stderr saying what is damaged and whether the review is of all the run's data."""
    from common.io.review import review

    result = review(args.trace, with_series=bool(args.plots))
    series = result.pop("series", None)
    if args.plots:
        from common.io.plotting import plot_review

        result["plots"] = [str(p) for p in plot_review(result, series, args.plots)]
    integrity = result["integrity"]
    if args.json:
        print(_json(result))
    else:
        _print_review(result)
    if integrity["status"] == "damaged":
        print(f"triseek: {result['trace']}: {integrity['headline']}", file=sys.stderr)
        return 2
    return 0


def _print_review(result: dict) -> None:
    from common.io.judge import sentence

    print(sentence(result, result["trace"]))
    integrity = result["integrity"]
    note = {"truncated": "(TRUNCATED: read up to its last complete record)",
            "damaged": f"(DAMAGED: {integrity['headline'].removeprefix('damaged: ')})"}.get(integrity["status"])
    if note:
        print(f"trace {note}")
    meta = result["metadata"]
    print(f"run {meta.get('run_id')}  engine {meta.get('engine')}  time_scale {meta.get('time_scale')}  seed "
          f"{meta.get('seed')}  triseek {meta.get('triseek_version')}  zenoh {meta.get('zenoh_version')}  "
          f"git {str(meta.get('git_revision', ''))[:12]}  host {meta.get('host')}")
    print(f"time {result['start_s']:.3f} .. {result['end_s']:.3f} s (simulated; {result['duration_s']:.1f} s)  "
          f"messages {result['messages']}  invalid {result['invalid_messages']}")
    print(f"{'channel':44s} {'schema':28s} {'enc':8s} {'msgs':>7s} {'rate/s':>8s}")
    for topic, c in result["channel_info"].items():
        rate = f"{c['rate_hz']:.2f}" if c["rate_hz"] is not None else "-"
        print(f"{topic:44s} {c['schema']:28s} {c['encoding']:8s} {c['messages']:7d} {rate:>8s}")
    for bad in integrity["bad_chunks"]:
        span = "" if bad["start_s"] is None else f"{bad['start_s']:.6g}-{bad['end_s']:.6g} s, "
        print(f"BAD CHUNK at byte {bad['offset']} ({span}{bad['messages'] if bad['messages'] is not None else '?'} "
              f"messages): {bad['reason']}; channels {', '.join(bad['channels']) or '?'}")
    for problem in integrity["problems"]:
        print(f"{integrity['status'].upper()}: {problem}")
    for part in integrity["unverified"]:
        print(f"unverified: {part}")
    print(f"\n{'link (as received)':18s} {'delivered':>9s} {'lost':>6s} {'dup':>5s} {'delay p50':>10s} {'p99':>10s} {'max':>10s}  (simulated s)")
    for link, l in result["links"].items():
        print(f"{link:18s} {l['delivered']:9d} {l['lost']:6d} {l['duplicates']:5d} {l['delay_p50_s']:10.4g} "
              f"{l['delay_p99_s']:10.4g} {l['delay_max_s']:10.4g}")
    if result.get("packets"):
        print_packet_links(result["packets"])
    for topic, roles in result.get("sources", {}).get("foreign", {}).items():
        print(f"FOREIGN SOURCE: {topic} was published by {', '.join(roles)}")
    for finding in result.get("findings", []):
        print(f"FINDING: {finding}")
    if result.get("recovered"):
        print(f"recovered from {result['recovered'].get('from')} (then {result['recovered'].get('status')})")
    print()
    _print_present({k: result[k] for k in ("scenario", "final_error_m", "ideal_final_error_m", "ideal_reason",
                                           "max_deviation_from_ideal_m", "time_to_within_s", "ideal_time_to_within_s",
                                           "formation_error_m", "deadline_misses", "bound_m", "bound_reason",
                                           "warnings")})
    for role, g in result["gradient_error"].items():
        _print({f"gradient_error agent {role}": g}, False)
    for p in result.get("plots", []):
        print(f"plot                     {p}")


def cmd_trace_recover(args) -> int:
    """The input is never written unless ``--in-place``; another tool's MCAP is refused (exit 2)."""
    from common.io.trace import read_trace, recover

    counts = recover(args.trace, args.out, compress=args.compress, in_place=args.in_place)
    tr = read_trace(counts["path"])  # the result must read back as a whole MCAP file
    counts["complete"] = not tr.truncated
    _print(counts, args.json)
    return 0


def cmd_sweep(args) -> int:
    from pathlib import Path

    from deploy.study.sweep import load_sweep, progress_printer, run_sweep

    sweep = load_sweep(args.sweep)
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
    summary = run_sweep(sweep, engine=args.engine, jobs=args.jobs, out=Path(args.out) if args.out else None,
                        clock=args.clock, emulation=args.emulation, transport=args.transport,
                        congestion=args.congestion, secure=not args.insecure, cluster=args.cluster,
                        progress=progress_printer())
    if args.json:
        print(_json(summary))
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
    print(f"{summary['runs']} runs in {summary['wall_s']:.1f} s ({summary['simulated_s_per_wall_s']:.0f} simulated s "
          f"per wall s); results and plots in {summary['out']}")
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
        print(_json({"rows": rows, "plot": str(plot)}))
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
        print(_json({"cells": table, **({"comparison": comparison} if comparison is not None else {}),
                     **({"plots": plots} if args.out else {})}))
        return 0
    axes = axes_of(summary)

    def f(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else "-"

    print("  ".join(f"{a:>10s}" for a in axes) + f" {'n':>3s} {'median m':>9s} {'95 % interval':>21s} {'diverged':>8s} "
          f"{'never 1m':>8s} {'to 1m s':>8s}")
    for c in table:
        print("  ".join(f"{json.dumps(c[a]) if not isinstance(c[a], str) else c[a]:>10s}" for a in axes)
              + f" {c['n']:3d} {f(c['median_final_error_m'], '9.4g')} [{f(c['ci_low'], '9.4g')}, {f(c['ci_high'], '9.4g')}]"
              f" {c['diverged_fraction']:8.2f} {c['never_within_1m_fraction']:8.2f} {f(c['median_time_to_1m_s'], '8.1f')}")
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


def cmd_start(args) -> int:
    from common.io.proc import SessionError, close_session, open_session
    from deploy.run.external import start_external
    from deploy.run.protocol import LaunchError

    scenario = load(args.scenario)
    try:
        session = open_session(args, roster.LAUNCHER, scenario.run.clock)
    except SessionError as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 1
    try:
        report = start_external(session, keys.check_run_id(args.run), scenario, args.timeout,
                                log=lambda m: print(m, file=sys.stderr))
    except LaunchError as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 1
    finally:
        close_session(session)
    _print(report, args.json)
    return 0


def cmd_router(args) -> int:
    from deploy.nodes.router import main as router_main

    return router_main(args)


# -- triseek bench ---------------------------------------------------------------------------


def cmd_bench(args) -> int:
    from deploy.bench.runs import run_core, run_distributed

    result = {}
    if args.part in ("all", "core"):
        result["core"] = run_core(quick=args.quick)
    if args.part in ("all", "trace"):
        from deploy.bench.runs import run_trace

        result["trace"] = run_trace(quick=args.quick)
    if args.part in ("all", "lockstep"):
        from deploy.bench.runs import run_lockstep

        result["lockstep"] = run_lockstep(quick=args.quick)
    if args.part in ("all", "zenoh"):
        result["zenoh"] = run_distributed(quick=args.quick)
    if args.part in ("all", "security"):
        from deploy.bench.runs import run_security

        result["security"] = run_security(quick=args.quick)
    if args.part in ("all", "netem"):
        from deploy.bench.netem import run_netem

        result["netem"] = run_netem(quick=args.quick)
    if args.part in ("all", "sweep"):
        from deploy.bench.runs import run_sweeps

        result["sweep"] = run_sweeps(quick=args.quick)
    if args.json:
        print(_json(result))
    else:
        for part, values in result.items():
            print(f"[{part}]")
            _print({k: v for k, v in values.items() if k != "runs"}, False)
            for r in values.get("runs", []):
                print("  run " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={_text(v)}" for k, v in r.items()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="triseek", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("ideal", help="the ideal continuous-time closed loop of the paper")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or shipped name")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--plot", metavar="FILE.png", help="trajectories over the field and error vs time")
    p.add_argument("--duration", type=_positive, help="simulated seconds (default: the scenario's)")
    p.add_argument("--batch", type=_count, metavar="N", help="Monte Carlo over N random initial conditions (RK4)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the batch's initial conditions")
    p.add_argument("--spread", type=_positive, default=1.0, help="std (m) of the batch's initial perturbation")
    p.add_argument("--dt", type=_positive, help="batch RK4 step, s (default: the scenario's dt)")
    p.set_defaults(func=cmd_ideal)

    p = sub.add_parser("bound", help="Theorem 1's bound from the LMI (eq. LMI)")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or shipped name")
    p.add_argument("--json", action="store_true", help="print JSON")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lambda", dest="lam", type=_positive, default=0.01, help="decay rate lambda (default 0.01)")
    g.add_argument("--best-lambda", action="store_true", help="search lambda for the tightest bound")
    p.add_argument("--disc-radius", type=_positive, metavar="RHO", help="field constants on the disc |x - x*| <= RHO")
    p.add_argument("--gh", type=_positive, metavar="G", help="override G_H")
    p.add_argument("--delay", type=float, metavar="D", help="the bound when the information agents use is up to D "
                   "simulated s old (docs/delay-bound.md)")
    p.add_argument("--delay-margin", action="store_true", help="the largest D with a finite --delay bound")
    p.add_argument("--compensation", choices=["none", "predict"], help="with --delay: the followers' aim "
                   "(default: the scenario's [network] compensation)")
    p.add_argument("--estimator", choices=["latest", "aligned"], help="with --delay: the estimator (default: the "
                   "scenario's)")
    p.add_argument("--hold", type=float, metavar="H", help="with --delay/--delay-margin: how long each decision "
                   "is held (default: the scenario's dt, as a run does; 0: the paper's continuous law)")
    p.add_argument("--speed", type=float, metavar="V", help="with --delay: the bound for a run that settled at "
                   "speeds <= V m/s (assumption D3 given, not solved for)")
    p.add_argument("--check", metavar="RESULTS.json", help="every run of a sweep of SCENARIO against the --delay "
                   "bound at the information age it saw (exit 1 if a covered run ends outside)")
    p.add_argument("--plot", metavar="PNG", help="with --check: the bound vs delay over the runs' final errors")
    p.set_defaults(func=cmd_bound)

    p = sub.add_parser("run", help="the distributed system: field service, recorder, three agents over Zenoh")
    p.add_argument("scenario", nargs="?", help=f"scenario file or shipped name (default {DEFAULT_SCENARIO})")
    p.add_argument("--from-trace", metavar="TRACE", help="re-run the experiment of a trace (its stored scenario)")
    p.add_argument("--out", metavar="DIR", help="run folder (default runs/<name>-<time>/)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--clock", choices=CLOCKS, help="lockstep: virtual time agreed over Zenoh, exact whatever the "
                   "host's load (the default); wall: real time x --time-scale (default: the scenario's)")
    p.add_argument("--time-scale", type=_positive, help="simulated seconds per wall second (wall clock)")
    p.add_argument("--duration", type=_positive, help="simulated seconds")
    p.add_argument("--layout", choices=["peer", "router"], default="peer", help="Zenoh layout (default peer mesh)")
    p.add_argument("--gradient", choices=["local", "leader"], help="where g is formed (default: the scenario's)")
    _network_arguments(p)
    p.add_argument("--keystore", metavar="DIR", help="use this keystore (triseek keystore) and its run id instead "
                   "of making one for the run")
    p.add_argument("--auth", choices=["tls", "password"], default="tls", help="how processes prove their role: "
                   "mutual TLS (the default) or, where TLS is not wanted, a per-run password (--layout router)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("start", help="start a run whose processes were launched by hand (several hosts)")
    p.add_argument("scenario", help="the scenario file every process was given")
    p.add_argument("--run", required=True, help="the run id every process was given")
    p.add_argument("--timeout", type=_positive, default=60.0, help="wall seconds to wait for all processes")
    p.add_argument("--json", action="store_true", help="print JSON")
    from common.io.proc import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_start)

    from deploy.nodes.router import build_parser as router_parser

    p = sub.add_parser("router", help="a Zenoh router (router + clients layout, several hosts)")
    router_parser(p)
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("bench", help="benchmarks: the core and the distributed runtime")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--quick", action="store_true", help="smaller batch, fewer repeats, shorter runs")
    p.add_argument("part", nargs="?", choices=["all", "core", "trace", "lockstep", "zenoh", "security", "netem", "sweep"],
                   default="all",
                   help="core (ideal, batch, LMI), trace (recorder throughput, review time), lockstep (virtual "
                        "time over Zenoh against the in-process engine), zenoh (wall clock: latency, launch, "
                        "misses, CPU and host lateness by time_scale), security (mutual TLS and the ACL against "
                        "--insecure), netem (the packet emulator against a veth "
                        "pair; root) or sweep (5x5x3 in-process, 3x3 Zenoh); "
                        "default all")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("sweep", help="the degradation study: a grid of link faults x scenario keys x seeds")
    p.add_argument("sweep", help="a sweep file (deploy/sweeps/delay-loss.toml)")
    p.add_argument("--engine", choices=["inproc", "zenoh"], default="inproc",
                   help="in-process (default) or real processes over Zenoh")
    p.add_argument("--jobs", type=_count, default=1, help="grid points run in parallel (in-process only; with "
                   "--cluster local: the worker processes)")
    p.add_argument("--cluster", metavar="ADDRESS|local", help="send the points to a Dask scheduler "
                   "(tcp://host:8786), or to a local cluster of --jobs worker processes (local)")
    p.add_argument("--clock", choices=CLOCKS, help="the Zenoh engine's clock (default: the base scenario's, "
                   "lockstep); wall runs at the sweep file's [zenoh] time_scale")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--out", metavar="DIR", help="results folder (default runs/sweep-<name>-<time>/)")
    _network_arguments(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("sweep-stats", help="a sweep's cells with bootstrap intervals; two levels of an axis compared")
    p.add_argument("results", help="a sweep's results.json")
    p.add_argument("--compare", metavar="AXIS=A,B", help="B minus A in every pair of cells differing only in AXIS "
                   "(e.g. network.estimator=latest,aligned or delay=0,5)")
    p.add_argument("--out", metavar="DIR", help="write cells.csv and the band plots into DIR")
    p.add_argument("--by", metavar="AXIS", help="the band plots' lines: one per level of AXIS (default: the "
                   "estimator if it has two levels, else the first other axis that does, else loss)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_sweep_stats)

    p = sub.add_parser("keystore", help="a run's keys and access control for several hosts (mutual TLS)")
    p.add_argument("dir", help="a new or empty folder")
    p.add_argument("--run", required=True, help="the run id every process will be given")
    p.add_argument("--layout", choices=["peer", "router"], default="router", help="the Zenoh layout (default router)")
    p.add_argument("--host", action="append", default=[], metavar="ROLE=ADDRESS",
                   help="an address or host name ROLE is dialled at, for its certificate (repeatable)")
    p.set_defaults(func=cmd_keystore)

    p = sub.add_parser("compare", help="sweeps of one grid run different ways (app, TCP, UDP), side by side")
    p.add_argument("sweeps", nargs="+", metavar="LABEL=RESULTS.json", help="each sweep's results.json, labelled")
    p.add_argument("--out", required=True, metavar="DIR", help="where comparison.csv and comparison.png go")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("netem", help="packet-level emulation: remove network namespaces left by killed runs")
    nsub = p.add_subparsers(dest="netem_command", required=True)
    q = nsub.add_parser("cleanup", help="remove the namespaces of runs whose launcher is gone (root)")
    q.add_argument("--all", action="store_true", help="also those of runs still going")
    q = nsub.add_parser("serve", help="the link emulator process (started by triseek run; internal)")
    q.add_argument("spec", help="its JSON spec, written by the launcher")
    p.set_defaults(func=cmd_netem)

    p = sub.add_parser("review", help="what happened in a run and how far from the proof, from its trace")
    p.add_argument("trace", help="an MCAP trace (runs/<run>/trace.mcap)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR")
    p.set_defaults(func=cmd_review)

    p = sub.add_parser("trace", help="trace utilities")
    tsub = p.add_subparsers(dest="trace_command", required=True)
    q = tsub.add_parser("recover", help="rewrite a torn trace (recorder killed) as a complete, indexed MCAP")
    q.add_argument("trace", help="the MCAP file")
    where = q.add_mutually_exclusive_group()
    where.add_argument("--out", metavar="FILE", help="write here (default: <name>.recovered.mcap beside it)")
    where.add_argument("--in-place", action="store_true", help="rewrite the trace itself (through a temporary file)")
    q.add_argument("--compress", action="store_true", help="zstd-compress the chunks")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=cmd_trace_recover)
    return parser


def _network_arguments(p) -> None:
    from common.scenario import CONGESTION, EMULATIONS, TRANSPORTS

    p.add_argument("--emulation", choices=EMULATIONS, help="where link faults act: app (the receiving process "
                   "drops and holds messages; the default) or packet (every process in a network namespace, "
                   "faults on its packets; root; wall clock, real time unless --time-scale)")
    p.add_argument("--transport", choices=TRANSPORTS, help="Zenoh's links: tcp (reliable, the default) or udp "
                   "(best effort; packet emulation)")
    p.add_argument("--insecure", action="store_true", help="plain TCP with no authentication or access control "
                   "(the default is mutual TLS with a per-run CA and an ACL per role); needed for --transport udp")
    p.add_argument("--congestion", choices=CONGESTION, help="a put to a full queue: block (the default: nothing "
                   "lost, the publisher waits) or drop (wall clock)")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, UsageError, TraceError) as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # the ideal run's failure (e.g. its time limit) in a command that needs it
        ideal = sys.modules.get("common.ideal")  # not imported: not its error (and scipy stays unloaded)
        if ideal is None or not isinstance(err, ideal.IdealError):
            raise
        print(f"triseek: {getattr(args, 'scenario', None) or getattr(args, 'sweep', '')}: {err}", file=sys.stderr)
        return 2
    except SingularFormationError as err:
        print(f"triseek: {args.scenario}: the control law failed: {err}; with formation.orientation = "
              f"\"as_given\" Assumption 2 may not hold, so R(t) can become singular", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `triseek ... | head`: the reader left; say nothing more
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
