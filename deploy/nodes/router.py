"""``triseek router [--listen ENDPOINT] [--keystore DIR] [--insecure]``: a Zenoh router run from Python.

For the router + clients layout (several hosts): run one router, point every process at it with
``--connect``. No ``zenohd`` binary is needed. Runs until SIGTERM/SIGINT. With ``--keystore``
it speaks mutual TLS and carries the run's access control (its clients' only link is to it);
it refuses to listen on plain TCP beyond loopback unless told ``--insecure``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common import roster
from common.io.proc import (SessionError, add_zenoh_arguments, ask_realtime, close_session, die_with_parent, hard_exit,
                            open_session, realtime_priority, setup_logging, stop_event)
from deploy.catalog import ZENOH_DIR

ROUTER_CONFIG = ZENOH_DIR / "router.json5"


def as_router(zenoh_args, log) -> int:
    """Make the parsed flags a router's: router mode, :data:`ROUTER_CONFIG` unless another is
    given, loopback port 7447 unless told where to listen. 0, or 2 (said in the log) for plain
    TCP beyond loopback without ``--insecure``: anyone who reaches the port would be in the run."""
    zenoh_args.mode = "router"
    zenoh_args.zenoh_config = zenoh_args.zenoh_config or str(ROUTER_CONFIG)
    if not zenoh_args.listen:
        tls = zenoh_args.keystore and getattr(zenoh_args, "auth", "tls") == "tls"
        zenoh_args.listen = ["tls/127.0.0.1:7447" if tls else "tcp/127.0.0.1:7447"]
    exposed = [e for e in zenoh_args.listen if not e.startswith(("tls/", "quic/")) and not _loopback(e)]
    if exposed and not zenoh_args.insecure:
        log.error("refusing to listen on %s: plain TCP beyond loopback lets anyone who reaches the port into the "
                  "run; give --keystore DIR and tls/ or quic/ endpoints (triseek keystore), or --insecure", ", ".join(exposed))
        return 2
    if exposed:
        log.warning("--insecure: listening on %s with no authentication and no access control", ", ".join(exposed))
    return 0


def main(zenoh_args) -> int:
    die_with_parent()
    log = setup_logging(roster.ROUTER)
    stop = stop_event()
    code = as_router(zenoh_args, log)
    if code:
        return code
    clock = getattr(zenoh_args, "clock", "wall")
    # before the session, as the run's other processes (common.io.proc.start): every message of
    # the router layout passes through this process
    log.info("real-time scheduling: %s", ask_realtime(realtime_priority(clock)))
    try:
        session = open_session(zenoh_args, roster.ROUTER, clock)
    except SessionError as err:
        log.error("%s", err)
        return 1
    try:
        log.info("router %s listening on %s", session.zid(), ", ".join(zenoh_args.listen))
        while not stop.wait(3600):
            pass
        return 0
    finally:
        if not close_session(session, log):
            hard_exit(0)


def _loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``proto/host:port[?metadata]``) listens on loopback only."""
    from deploy.run.topology import is_loopback

    return is_loopback(endpoint.split("?", 1)[0].split("/", 1)[-1].rsplit(":", 1)[0].strip("[]"))


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="triseek router", description=__doc__.splitlines()[0])
    add_zenoh_arguments(parser)
    parser.add_argument("--insecure", action="store_true",
                        help="allow plain TCP beyond loopback (no authentication, no access control)")
    parser.add_argument("--clock", choices=("wall", "lockstep"), default="wall",
                        help="the runs' clock: on lockstep, links outlast a process stopped for up to a minute "
                             "(default wall: Zenoh's 10 s lease, how a crash or a partition is seen)")
    return parser


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
