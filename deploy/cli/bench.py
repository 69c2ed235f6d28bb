"""``triseek bench``: the benchmarks of the core and the distributed runtime (docs/benchmarks.md)."""

from __future__ import annotations

from deploy.cli._common import print_result, to_json, to_text


#: The parts, in the order results are printed in: part -> its function in :mod:`deploy.bench`.
PARTS = {"core": "run_core", "trace": "run_trace", "lockstep": "run_lockstep", "zenoh": "run_distributed",
         "security": "run_security", "netem": "run_netem", "sweep": "run_sweeps", "reading": "run_reading"}


def cmd_bench(args) -> int:
    from deploy import bench

    size = "smoke" if args.smoke else "quick" if args.quick else "full"
    result = {part: getattr(bench, fn)(size) for part, fn in PARTS.items() if args.part in ("all", part)}
    if args.json:
        print(to_json(result))
    else:
        for part, values in result.items():
            print(f"[{part}]")
            print_result({k: v for k, v in values.items() if k != "runs"}, False)
            for r in values.get("runs", []):
                print("  run " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={to_text(v)}" for k, v in r.items()))
    return 0


def _add_bench(subparsers) -> None:
    """``triseek bench``."""
    p = subparsers.add_parser("bench", help="benchmarks: the core and the distributed runtime")
    p.add_argument("--json", action="store_true", help="print JSON")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller batch, fewer repeats, shorter runs")
    size.add_argument("--smoke", action="store_true",
                      help="every figure once at the smallest size that yields it: whether each part runs, "
                           "not a measurement")
    p.add_argument("part", nargs="?", choices=["all", *PARTS], default="all",
                   help="core (ideal, batch, LMI), trace (recorder throughput, review time), lockstep (virtual "
                        "time over Zenoh against the in-process engine), zenoh (wall clock: latency, launch, "
                        "misses, CPU and host lateness by time_scale), security (mutual TLS and the ACL against "
                        "--insecure), netem (the packet emulator against a veth "
                        "pair; root), sweep (5x5x3 in-process, 3x3 Zenoh) or reading (the summary's and "
                        "review's memory and time per simulated hour); "
                        "default all")
    p.set_defaults(func=cmd_bench)


#: Its commands, each added with its arguments and its function by ``adder(subparsers)``.
COMMANDS = {"bench": _add_bench}
