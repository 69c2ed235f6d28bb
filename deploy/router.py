"""``triseek router [--listen ENDPOINT] [--zenoh-config FILE]``: a Zenoh router run from Python.

For the router + clients layout (several hosts): run one router, point every process at it with
``--connect``. No ``zenohd`` binary is needed. Runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common import roster
from common.io.proc import SessionError, add_zenoh_arguments, close_session, hard_exit, open_session, setup_logging, stop_event

ROUTER_CONFIG = Path(__file__).resolve().parent / "zenoh" / "router.json5"


def main(zenoh_args) -> int:
    log = setup_logging(roster.ROUTER)
    stop = stop_event()
    zenoh_args.mode = "router"
    zenoh_args.zenoh_config = zenoh_args.zenoh_config or str(ROUTER_CONFIG)
    if not zenoh_args.listen:
        zenoh_args.listen = ["tcp/127.0.0.1:7447"]
    try:
        session = open_session(zenoh_args)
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


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="triseek router", description=__doc__.splitlines()[0])
    add_zenoh_arguments(parser)
    return parser


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
