"""``triseek run``, ``start``, ``router``, ``keystore`` and ``netem``: a run's processes, on one host or several."""

from __future__ import annotations

import contextlib
import sys

from common import keys, roster
from common.scenario import CLOCKS, as_run_reads_it
from deploy.catalog import DEFAULT_SCENARIO, load
from deploy.netem.pcap import DEFAULT_SNAPLEN
from deploy.run.topology import is_loopback
from deploy.cli._common import (UsageError, add_network_arguments, checked_folder, in_file, in_folder, new_folder,
                                out_folder, positive, print_packet_links, print_present, print_result, role_address,
                                run_id, to_json, u16)

#: What a verdict's one sentence (common.io.judge.sentence) already says, or a table shows.
_IN_SENTENCE = ("status", "reasons", "reason", "final_error_m", "ideal_final_error_m", "simulated_s", "wall_s", "trace")


def _scenario_from_trace(path: str):
    from pathlib import Path

    from common.io.review import scenario_of
    from common.io.trace import read_trace

    return scenario_of(read_trace(path), Path(path))


def cmd_run(args) -> int:
    import signal
    from pathlib import Path

    from deploy.run.launcher import RunRefused, prepare, run_id_for
    from deploy.run.prepare import SCENARIO_FILE

    from deploy.cli import interrupt, raise_if_interrupted

    signal.signal(signal.SIGTERM, interrupt)
    # Ctrl-C stops a run cleanly even when the run was started with SIGINT ignored (a script's
    # `cmd &` does that, and Python then installs no handler): never a launcher that shrugs off
    # SIGINT while its children run on
    signal.signal(signal.SIGINT, interrupt)
    if args.from_trace and args.scenario is not None:
        raise UsageError("give a scenario or --from-trace, not both")
    scenario = _scenario_from_trace(args.from_trace) if args.from_trace else load(args.scenario or DEFAULT_SCENARIO)
    if args.keystore and args.insecure:
        raise UsageError("--keystore and --insecure contradict each other")
    if args.keystore:
        from common.io.security import SecurityError, check_keystore, keystore_run

        try:
            check_keystore(args.keystore, _keystore_roles(args.layout), args.auth)
            run = keystore_run(args.keystore)
        except SecurityError as err:
            raise UsageError(str(err)) from None
    else:
        run = run_id_for(scenario.name)
    out = Path(args.out) if args.out else _run_folder(run)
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
    made = not out.exists()
    try:
        try:
            raise_if_interrupted()
            scenario, path = prepare(scenario, out, layout=args.layout, secure=not args.insecure, auth=args.auth,
                                     live=args.live, pace=args.pace)
        except RunRefused as err:
            raise UsageError(str(err)) from None
        except KeyboardInterrupt:  # while it made the folder
            raise _NotStarted from None
        return _launch(args, scenario, path, out, run)
    except _NotStarted:  # Ctrl-C before the run began: no folder of a run that never was
        (out / SCENARIO_FILE).unlink(missing_ok=True)
        if made:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise KeyboardInterrupt from None


class _NotStarted(Exception):
    """A Ctrl-C before :meth:`Launcher.run` took charge of the run folder."""


def _launch(args, scenario, path, out, run) -> int:
    """``triseek run`` from its prepared folder on: the launcher, its summary printed."""
    from pathlib import Path

    from deploy.cli import raise_if_interrupted
    from deploy.run.launcher import Launcher

    try:
        import zenoh  # noqa: F401 (imported here, where a Ctrl-C still leaves nothing behind)

        _say_before_start(args, scenario)
        launcher = Launcher(scenario, path, out, layout=args.layout, run_id=run,
                            log=(lambda m: print(m, file=sys.stderr)) if args.json else print,
                            secure=not args.insecure, keystore=Path(args.keystore) if args.keystore else None,
                            auth=args.auth, pcap_snaplen=None if args.no_pcap else args.pcap_snaplen,
                            live=(args.live_host, args.live_port) if args.live else None, pace=args.pace)
        raise_if_interrupted()
    except KeyboardInterrupt:
        raise _NotStarted from None
    result = launcher.run()
    if args.group_readable:
        from deploy.run.prepare import share_with_group

        share_with_group(out)
    summary = result.summary
    if args.json:
        print(to_json(summary))
    else:
        from common.io.judge import sentence

        print(sentence(summary, summary["trace"]))
        shown = {k: v for k, v in summary.items() if k not in (*_IN_SENTENCE, "processes", "state_latency_s", "netem",
                                                                "links", "launch_wall_s")}
        if summary.get("wall_s") is None:  # the launcher's outcome is not in the trace: its own measure
            shown["launch_wall_s"] = summary.get("launch_wall_s")
        print_present(shown)
        print(f"{'processes':24s} " + ", ".join(f"{p['role']}:{p['pid']}:{p['exit_code']}" for p in summary["processes"]))
        if summary.get("netem"):
            print_packet_links(summary["netem"])
    return result.exit_code


def _say_before_start(args, scenario) -> None:
    if args.insecure:
        print("triseek: warning: --insecure: plain TCP, no authentication, no access control: any process that "
              "reaches a port of this run can read it and change its result", file=sys.stderr)
    if args.live and not is_loopback(args.live_host):
        print(f"triseek: warning: --live-host {args.live_host}: the live view has no authentication; whoever reaches "
              f"{args.live_host}:{args.live_port} can watch the run (docs/security.md)", file=sys.stderr)
    _warn_packet_time_scale(scenario)


def _run_folder(run: str):
    """``runs/<run id>``, the default run folder: a run id (:func:`common.keys.check_run_id`) is
    one plain path component, and the folder must be one this user can make."""
    from pathlib import Path

    try:
        run = keys.check_run_id(run)
    except ValueError as err:
        raise UsageError(f"{err}: it cannot name a folder under runs/; give --out") from None
    return checked_folder(Path("runs") / run, "give --out")


def _keystore_roles(layout: str) -> tuple[str, ...]:
    """The roles whose credentials a run on this host uses from a given keystore."""
    return (roster.LAUNCHER, *roster.CHILDREN) + ((roster.ROUTER,) if layout == "router" else ())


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
    hosts: dict[str, list[str]] = {}
    for role, host in args.host:
        hosts.setdefault(role, []).append(host)
    make_keystore(out, args.run, args.layout, hosts)
    print(f"keystore for run {args.run} in {out} (mode 0700; keys 0600): ca.pem, <role>.pem and <role>.key for "
          f"{', '.join(ROLES)}, acl.json. Copy to each host only its role's .key, every .pem and acl.json; "
          f"start each process with --keystore DIR --run {args.run}.")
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


def cmd_start(args) -> int:
    from common.io.proc import SessionError, close_session, open_session
    from deploy.run.external import start_external
    from deploy.run.protocol import LaunchError

    scenario = load(args.scenario)
    if args.keystore:  # a fault of the keystore is the user's, and a failed handshake would not say it
        from common.io.security import SecurityError, check_keystore

        try:
            check_keystore(args.keystore, (roster.LAUNCHER,), args.auth)
        except SecurityError as err:
            raise UsageError(str(err)) from None
    try:
        session = open_session(args, roster.LAUNCHER, scenario.run.clock)
    except SessionError as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 1
    try:
        report = start_external(session, args.run, scenario, args.timeout,
                                log=lambda m: print(m, file=sys.stderr))
    except LaunchError as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 1
    finally:
        close_session(session)
    print_result(report, args.json)
    return 0


def cmd_router(args) -> int:
    from deploy.nodes.router import main as router_main

    return router_main(args)


def _add_run(subparsers) -> None:
    """``triseek run``."""
    p = subparsers.add_parser("run", help="the distributed system: field service, recorder, three agents over Zenoh")
    p.add_argument("scenario", nargs="?", help=f"scenario file or shipped name (default {DEFAULT_SCENARIO})")
    p.add_argument("--from-trace", metavar="TRACE", type=in_file, help="re-run the experiment of a trace (its stored scenario)")
    p.add_argument("--out", metavar="DIR", type=out_folder, help="run folder (default runs/<name>-<time>/)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--group-readable", action="store_true",
                   help="when the run ends, let your group read its folder (0750, files 0640); "
                        "by default only you can (0700, 0600)")
    p.add_argument("--clock", choices=CLOCKS, help="lockstep: virtual time agreed over Zenoh, exact whatever the "
                   "host's load (the default); wall: real time x --time-scale (default: the scenario's)")
    p.add_argument("--time-scale", type=positive, help="simulated seconds per wall second (wall clock)")
    p.add_argument("--duration", type=positive, help="simulated seconds")
    p.add_argument("--layout", choices=["peer", "router"], default="peer", help="Zenoh layout (default peer mesh)")
    p.add_argument("--gradient", choices=["local", "leader"], help="where g is formed (default: the scenario's)")
    add_network_arguments(p)
    p.add_argument("--live", action="store_true", help="serve the run's views to the Foxglove app while it runs "
                   "(Open connection, Foxglove WebSocket, ws://HOST:PORT)")
    p.add_argument("--live-port", type=u16, default=8765, help="the live view's port (default 8765)")
    p.add_argument("--live-host", default="127.0.0.1", help="the address it listens on (default 127.0.0.1; another "
                   "lets anyone who reaches it watch the run: docs/security.md)")
    p.add_argument("--pace", type=positive, metavar="R", help="lockstep: at most R simulated seconds a wall second "
                   "(to watch it live; pacing only waits, the run is the same)")
    p.add_argument("--no-pcap", action="store_true", help="packet emulation: no packets.pcapng in the run folder")
    p.add_argument("--pcap-snaplen", type=u16, default=DEFAULT_SNAPLEN, metavar="BYTES",
                   help=f"packet emulation: the bytes of each packet packets.pcapng keeps (default {DEFAULT_SNAPLEN}; "
                        "its length on the wire is kept whole)")
    p.add_argument("--keystore", metavar="DIR", type=in_folder, help="use this keystore (triseek keystore) and its run id instead "
                   "of making one for the run")
    p.add_argument("--auth", choices=["tls", "password"], default="tls", help="how processes prove their role: "
                   "mutual TLS (the default) or, where TLS is not wanted, a per-run password (--layout router)")
    p.set_defaults(func=cmd_run)


def _add_start(subparsers) -> None:
    """``triseek start``."""
    p = subparsers.add_parser("start", help="start a run whose processes were launched by hand (several hosts)")
    p.add_argument("scenario", help="the scenario file every process was given")
    p.add_argument("--run", required=True, type=run_id, help="the run id every process was given")
    p.add_argument("--timeout", type=positive, default=60.0, help="wall seconds to wait for all processes")
    p.add_argument("--json", action="store_true", help="print JSON")
    from common.io.proc import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_start)


def _add_router(subparsers) -> None:
    """``triseek router``: the router process's own flags."""
    from deploy.nodes.router import build_parser as router_parser

    p = subparsers.add_parser("router", help="a Zenoh router (router + clients layout, several hosts)")
    router_parser(p)
    p.set_defaults(func=cmd_router)


def _add_keystore(subparsers) -> None:
    """``triseek keystore``."""
    p = subparsers.add_parser("keystore", help="a run's keys and access control for several hosts (mutual TLS)")
    p.add_argument("dir", type=new_folder, help="a new or empty folder")
    p.add_argument("--run", required=True, type=run_id, help="the run id every process will be given")
    p.add_argument("--layout", choices=["peer", "router"], default="router", help="the Zenoh layout (default router)")
    p.add_argument("--host", action="append", default=[], metavar="ROLE=ADDRESS", type=role_address,
                   help="an address or host name ROLE is dialled at, for its certificate (repeatable)")
    p.set_defaults(func=cmd_keystore)


def _add_netem(subparsers) -> None:
    """``triseek netem cleanup`` and ``netem serve``."""
    p = subparsers.add_parser("netem", help="packet-level emulation: remove network namespaces left by killed runs")
    nsub = p.add_subparsers(dest="netem_command", required=True)
    q = nsub.add_parser("cleanup", help="remove the namespaces of runs whose launcher is gone (root)")
    q.add_argument("--all", action="store_true", help="also those of runs still going")
    q = nsub.add_parser("serve", help="the link emulator process (started by triseek run; internal)")
    q.add_argument("spec", type=in_file, help="its JSON spec, written by the launcher")
    p.set_defaults(func=cmd_netem)


#: Its commands, each added with its arguments and its function by ``adder(subparsers)``.
COMMANDS = {"run": _add_run, "start": _add_start, "router": _add_router, "keystore": _add_keystore, "netem": _add_netem}
