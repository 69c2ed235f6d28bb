"""``triseek review`` and ``triseek trace recover``: a run judged from its trace, a torn trace made whole."""

from __future__ import annotations

import sys

from deploy.cli._common import (in_file, out_file, out_folder, print_packet_links, print_present, print_radio_links,
                                print_result, to_json)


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
        print(to_json(result))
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
        d = [("-" if l[k] is None else f"{l[k]:.4g}") for k in ("delay_p50_s", "delay_p99_s", "delay_max_s")]
        print(f"{link:18s} {l['delivered']:9d} {l['lost']:6d} {l['duplicates']:5d} {d[0]:>10s} {d[1]:>10s} {d[2]:>10s}")
    print_radio_links({link: l for link, l in result["links"].items() if "radio_per" in l},
                      "states", "radio_messages", "all lost", "lost")
    if result.get("packets"):
        print_packet_links(result["packets"])
    for topic, roles in result.get("sources", {}).get("foreign", {}).items():
        print(f"FOREIGN SOURCE: {topic} was published by {', '.join(roles)}")
    for finding in result.get("findings", []):
        print(f"FINDING: {finding}")
    if result.get("recovered"):
        print(f"recovered from {result['recovered'].get('from')} (then {result['recovered'].get('status')})")
    print()
    print_present({k: result[k] for k in ("scenario", "final_error_m", "ideal_final_error_m", "ideal_reason",
                                           "max_deviation_from_ideal_m", "time_to_within_s", "ideal_time_to_within_s",
                                           "formation_error_m", "deadline_misses", "bound_m", "bound_reason",
                                           "warnings")})
    for role, g in result["gradient_error"].items():
        print_result({f"gradient_error agent {role}": g}, False)
    for p in result.get("plots", []):
        print(f"plot                     {p}")


def cmd_trace_recover(args) -> int:
    """The input is never written unless ``--in-place``; another tool's MCAP is refused (exit 2)."""
    from common.io.trace import read_trace, recover

    counts = recover(args.trace, args.out, compress=args.compress, in_place=args.in_place)
    tr = read_trace(counts["path"])  # the result must read back as a whole MCAP file
    counts["complete"] = not tr.truncated
    print_result(counts, args.json)
    return 0


def _add_review(subparsers) -> None:
    """``triseek review``."""
    p = subparsers.add_parser("review", help="what happened in a run and how far from the proof, from its trace")
    p.add_argument("trace", type=in_file, help="an MCAP trace (runs/<run>/trace.mcap)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--plots", metavar="DIR", type=out_folder, help="write PNG plots into DIR")
    p.set_defaults(func=cmd_review)


def _add_trace(subparsers) -> None:
    """``triseek trace recover``."""
    p = subparsers.add_parser("trace", help="trace utilities")
    tsub = p.add_subparsers(dest="trace_command", required=True)
    q = tsub.add_parser("recover", help="rewrite a torn trace (recorder killed) as a complete, indexed MCAP")
    q.add_argument("trace", type=in_file, help="the MCAP file")
    where = q.add_mutually_exclusive_group()
    where.add_argument("--out", metavar="FILE", type=out_file, help="write here (default: <name>.recovered.mcap beside it)")
    where.add_argument("--in-place", action="store_true", help="rewrite the trace itself (through a temporary file)")
    q.add_argument("--compress", action="store_true", help="zstd-compress the chunks")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=cmd_trace_recover)


#: Its commands, each added with its arguments and its function by ``adder(subparsers)``.
COMMANDS = {"review": _add_review, "trace": _add_trace}
