"""What every triseek process shares: Zenoh flags, opening and closing a session, stop signals.

Zenoh 1.10 pitfalls this module designs around: a session must not be used across ``fork``
(processes are started with ``subprocess``, which execs a fresh interpreter); a process that
exits with declared entities but without closing its session can hang, so sessions are closed in
``finally``; ``close()`` can block for seconds on a dead TCP link, so it runs under a watchdog
and the process exits regardless.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from common.transport import zenoh_config

#: Wall seconds a session's close() may take before the process exits without it.
CLOSE_TIMEOUT_S = 3.0


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The transport flags of every process (as in zenoh-python's examples)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="the Zenoh session mode")
    g.add_argument("--connect", metavar="ENDPOINT", action="append", default=[], help="endpoint to connect to (repeatable)")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", default=[], help="endpoint to listen on (repeatable)")


def open_session(args):
    """Open a Zenoh session from the parsed flags; multicast scouting is always off."""
    import zenoh

    return zenoh.open(zenoh_config(args.zenoh_config, args.mode, args.connect, args.listen))


def close_session(session, log: logging.Logger | None = None) -> bool:
    """Close ``session`` within :data:`CLOSE_TIMEOUT_S`; ``False`` if it had to be abandoned."""
    done = threading.Event()

    def close():
        try:
            session.close()
        except Exception as err:  # closing is best effort; the process is ending anyway
            if log:
                log.warning("zenoh close failed: %s", err)
        finally:
            done.set()

    threading.Thread(target=close, daemon=True, name="zenoh-close").start()
    if not done.wait(CLOSE_TIMEOUT_S):
        if log:
            log.warning("zenoh close did not finish in %.1f s; exiting without it", CLOSE_TIMEOUT_S)
        return False
    return True


def hard_exit(code: int) -> None:
    """Exit now, without interpreter teardown (used when a Zenoh session could not be closed)."""
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so loops can stop cleanly."""
    ev = threading.Event()

    def handler(signum, _frame):
        ev.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return ev


def setup_logging(role: str) -> logging.Logger:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(message)s")
    logging.Formatter.converter = time.gmtime
    return logging.getLogger(f"triseek.{role}")
