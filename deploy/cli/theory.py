"""``triseek ideal``, ``triseek bound`` and ``triseek radio``: the paper's closed loop, Theorem 1's bound
and the radio model's numbers, no processes."""

from __future__ import annotations

import math

import numpy as np

from common.scenario import COMPENSATIONS, ESTIMATORS, MAX_COORDINATE_M, MAX_DURATION_S, ScenarioError
from deploy.catalog import DEFAULT_SCENARIO, load
from deploy.cli._common import UsageError, count, in_file, non_negative, out_file, positive, print_result, seed

#: Largest ``triseek ideal --batch``: its arrays are about 1 kB per run.
MAX_BATCH = 1_000_000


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
            print_result(batch_report(scenario, res, args), args.json)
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
    print_result(result, args.json)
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



def cmd_bound(args) -> int:
    from common.io import memo
    from common.theory import delay_bound, delay_margin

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
    result = memo.bound_report(
        scenario, lam=None if args.best_lambda else args.lam, best_lambda=args.best_lambda,
        disc_radius=args.disc_radius, gh=args.gh,
    )
    if args.delay is not None:
        result = delay_bound(scenario, args.delay, args.compensation, base=result, estimator=args.estimator,
                             speed=args.speed, hold=args.hold)
    elif args.delay_margin:
        result = delay_margin(scenario, args.compensation, base=result, estimator=args.estimator, hold=args.hold)
    elif args.check:
        from deploy.study.boundcheck import check_runs, load_results, plot_bound_vs_delay

        try:
            results = load_results(args.check)
        except (OSError, ValueError) as err:
            raise UsageError(str(err)) from None
        base, rows, duration = result, results["results"], results.get("duration_s")
        result = check_runs(scenario, base, rows, duration=duration if isinstance(duration, (int, float)) else None)
        if args.plot:
            result["plot"] = str(plot_bound_vs_delay(scenario, base, rows, result, args.plot))
        if not args.json:
            result = {k: ({kk: vv for kk, vv in v.items() if kk != "covered_runs"} if isinstance(v, dict) else v)
                      for k, v in result.items()}
        print_result(result, args.json)
        return 1 if result["outside"] else 0
    print_result(result, args.json)
    return 0


def _add_ideal(subparsers) -> None:
    """``triseek ideal``."""
    p = subparsers.add_parser("ideal", help="the ideal continuous-time closed loop of the paper")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or shipped name")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--plot", metavar="FILE.png", type=out_file, help="trajectories over the field and error vs time")
    p.add_argument("--duration", type=positive, help="simulated seconds (default: the scenario's)")
    p.add_argument("--batch", type=count, metavar="N", help="Monte Carlo over N random initial conditions (RK4)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the batch's initial conditions")
    p.add_argument("--spread", type=positive, default=1.0, help="std (m) of the batch's initial perturbation")
    p.add_argument("--dt", type=positive, help="batch RK4 step, s (default: the scenario's dt)")
    p.set_defaults(func=cmd_ideal)


def _add_bound(subparsers) -> None:
    """``triseek bound``."""
    p = subparsers.add_parser("bound", help="Theorem 1's bound from the LMI (eq. LMI)")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or shipped name")
    p.add_argument("--json", action="store_true", help="print JSON")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lambda", dest="lam", type=positive, default=0.01, help="decay rate lambda (default 0.01)")
    g.add_argument("--best-lambda", action="store_true", help="search lambda for the tightest bound")
    p.add_argument("--disc-radius", type=positive, metavar="RHO", help="field constants on the disc |x - x*| <= RHO")
    p.add_argument("--gh", type=positive, metavar="G", help="override G_H")
    p.add_argument("--delay", type=float, metavar="D", help="the bound when the information agents use is up to D "
                   "simulated s old (docs/delay-bound.md)")
    p.add_argument("--delay-margin", action="store_true", help="the largest D with a finite --delay bound")
    p.add_argument("--compensation", choices=COMPENSATIONS, help="with --delay: the followers' aim, or the "
                   "throttle (docs/throttle.md; default: the scenario's [network] compensation)")
    p.add_argument("--estimator", choices=ESTIMATORS, help="with --delay: the estimator (default: the "
                   "scenario's)")
    p.add_argument("--hold", type=float, metavar="H", help="with --delay/--delay-margin: how long each decision "
                   "is held (default: the scenario's dt, as a run does; 0: the paper's continuous law)")
    p.add_argument("--speed", type=float, metavar="V", help="with --delay: the bound for a run that settled at "
                   "speeds <= V m/s (assumption D3 given, not solved for)")
    p.add_argument("--check", metavar="RESULTS.json", type=in_file, help="every run of a sweep of SCENARIO against the --delay "
                   "bound at the information age it saw (exit 1 if a covered run ends outside)")
    p.add_argument("--plot", metavar="PNG", type=out_file, help="with --check: the bound vs delay over the runs' final errors")
    p.set_defaults(func=cmd_bound)


def cmd_radio(args) -> int:
    scenario = load(args.scenario)
    if scenario.radio is None:
        raise ScenarioError(scenario.path, "network.radio", "missing: this scenario's links have no radio model "
                                                           "(add a [network.radio] table, docs/radio.md)")
    radio = scenario.radio
    from common.radio import typical_state_bytes

    payload = typical_state_bytes() if args.bytes is None else args.bytes
    result = {"scenario": scenario.name, **radio.at(args.distance, payload), "payload_bytes": payload,
              "overhead_bytes": radio.overhead_bytes, "error_model": radio.error_model,
              "shadowing_db": radio.shadowing_db,
              "note": "the median link: the shadowing term of a run (sigma shadowing_db) is 0 here"}
    if radio.error_model == "bpsk":
        from common.radio import bpsk_ber

        result["ber"] = bpsk_ber(result["snr_db"])
    if args.plot:
        from common.io.plotting import plot_radio

        result["plot"] = str(plot_radio(scenario.name, radio, args.plot, sorted({payload, 32, 256, 1024})))
    print_result(result, args.json)
    return 0


def _add_radio(subparsers) -> None:
    """``triseek radio``."""
    p = subparsers.add_parser("radio", help="the radio model's path loss, SNR and packet error rate at a distance")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or shipped name (with a "
                   "[network.radio] table)")
    p.add_argument("--distance", type=non_negative, required=True, metavar="D", help="metres between the two robots")
    p.add_argument("--bytes", type=count, metavar="B", help="the message's encoded size; the model adds its "
                   "overhead_bytes (default: an agent's state)")
    p.add_argument("--json", action="store_true", help="print JSON (keys path_loss_db, snr_db, per, ...)")
    p.add_argument("--plot", metavar="PNG", type=out_file, help="PER against distance for a few frame sizes")
    p.set_defaults(func=cmd_radio)


#: Its commands, each added with its arguments and its function by ``adder(subparsers)``.
COMMANDS = {"ideal": _add_ideal, "bound": _add_bound, "radio": _add_radio}
