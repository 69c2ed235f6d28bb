"""Reproduce the Zenoh 1.10.2 deadlock that hung the recorder at the end of a run
(docs/robustness.md, *A session wedged by its own declaration*).

One session declares and undeclares liveliness tokens on its main thread while three peer
processes flood it with puts, on loopback TCP. With the low-latency transport and triseek's one
Zenoh runtime thread (``common.io.transport.ZENOH_RUNTIME``), the main thread ends up waiting in
``TransportUnicastLowlatency::send`` (under the routing tables' lock) for the runtime thread,
which waits for that lock to route a received put. Prints ``ok`` or ``DEADLOCK`` (no progress
for 5 s) with the number of declarations made.

    python docs/repro/declare_deadlock.py --lowlatency --seconds 20   # the old setting
    python docs/repro/declare_deadlock.py --seconds 20                # the one shipped
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _config(zenoh, listen: int, connect: list[int], lowlatency: bool):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("transport/unicast/qos/enabled", "false")
    c.insert_json5("transport/unicast/lowlatency", json.dumps(lowlatency))
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"]))
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect]))
    return c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lowlatency", action="store_true", help="the low-latency transport")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--default-runtime", action="store_true", help="Zenoh's own runtimes, not one thread")
    ap.add_argument("--peer", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if not args.default_runtime:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
        from common.io.transport import use_one_runtime

        use_one_runtime()
    import zenoh

    if args.peer is not None:  # a flooding peer
        s = zenoh.open(_config(zenoh, _port(), [args.peer], args.lowlatency))
        s.liveliness().declare_subscriber("x/tok/**", lambda _s: None)
        t0, n = time.monotonic(), 0
        while time.monotonic() - t0 < args.seconds:
            s.put(f"x/data/{os.getpid()}", b"p" * 300)
            n += 1
            if n % 20 == 0:
                time.sleep(0.0005)
        s.close()
        return 0

    port = _port()
    session = zenoh.open(_config(zenoh, port, [], args.lowlatency))
    session.declare_subscriber("x/**", lambda _s: None)
    flags = (["--lowlatency"] if args.lowlatency else []) + (["--default-runtime"] if args.default_runtime else [])
    peers = [subprocess.Popen([sys.executable, __file__, "--peer", str(port), "--seconds", str(args.seconds), *flags])
             for _ in range(3)]
    count = [0]

    def declare():
        while True:
            session.liveliness().declare_token(f"x/tok/{count[0]}").undeclare()
            count[0] += 1

    threading.Thread(target=declare, daemon=True).start()
    t0 = time.monotonic()
    seen, since, verdict = 0, t0, "ok"
    try:
        while time.monotonic() - t0 < args.seconds + 5:
            time.sleep(0.5)
            if count[0] != seen:
                seen, since = count[0], time.monotonic()
            elif time.monotonic() - since > 5:
                verdict = "DEADLOCK"
                break
        print(verdict, count[0], f"{time.monotonic() - t0:.1f} s", flush=True)
    finally:
        for p in peers:
            try:
                p.wait(args.seconds + 10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    os._exit(0 if verdict == "ok" else 1)  # a wedged session never closes


if __name__ == "__main__":
    sys.exit(main())
