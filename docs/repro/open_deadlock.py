"""Reproduce a fresh process's Zenoh ``open()`` that never returns (docs/robustness.md, the
paragraph after *A session wedged by its own declaration*).

``--peers`` peer processes listen on loopback TCP, linked to each other, each holding
``--tokens`` liveliness tokens and flooding puts while it declares and undeclares one token
after another. Then, ``--opens`` times, a fresh process (a new interpreter: Zenoh's runtime is
one per process) starts as an agent does (``agents/__main__.py``): ``zenoh.open()`` linking to
them all, then subscribers, a liveliness subscriber, publishers and its liveliness token.
A fresh process that has not finished within ``--timeout`` seconds has its stacks taken
(``py-spy dump --native``, ``gdb``'s ``thread apply all bt``, into ``--dumps``); one that has
not finished ``--timeout`` seconds later still is stuck, killed, and counted by the last stage
it said (``spawned``: in ``zenoh.open()``; ``opened``: in a declaration) -- else it was only
slow (a busy host). Prints one line per slow or stuck process and the counts as JSON.

    python docs/repro/open_deadlock.py --lowlatency --opens 100   # the old setting
    python docs/repro/open_deadlock.py --opens 200                # the one shipped
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: What a fresh process prints as it goes.
STAGES = ("spawned", "opened", "declared")


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _config(zenoh, listen: int, connect: list[int], lowlatency: bool):
    """The shipped peer configuration (gossip, timestamps, connect retries), plain TCP."""
    c = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "peer.json5"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("transport/unicast/lowlatency", json.dumps(lowlatency))
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"]))
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect]))
    return c


def _zenoh(default_runtime: bool):
    if not default_runtime:
        sys.path.insert(0, str(ROOT))
        from common.io.transport import use_one_runtime

        use_one_runtime()
    import zenoh

    return zenoh


def flood(port: int, earlier: list[int], seconds: float, tokens: int, lowlatency: bool, default_runtime: bool) -> int:
    """A peer listening on ``port``, linked to the ``earlier`` ones, with ``tokens`` tokens:
    puts and token churn for ``seconds``."""
    zenoh = _zenoh(default_runtime)
    s = zenoh.open(_config(zenoh, port, earlier, lowlatency))
    s.declare_subscriber("x/**", lambda _s: None)
    s.liveliness().declare_subscriber("x/tok/**", lambda _s: None)
    held = [s.liveliness().declare_token(f"x/tok/{os.getpid()}/held/{k}") for k in range(tokens)]  # noqa: F841 (alive while referenced)
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < seconds:
        s.put(f"x/data/{os.getpid()}", b"p" * 300)
        s.liveliness().declare_token(f"x/tok/{os.getpid()}/{n}").undeclare()
        n += 1
        if n % 20 == 0:
            time.sleep(0.0005)
    os._exit(0)


def fresh(ports: list[int], lowlatency: bool, default_runtime: bool) -> int:
    """A fresh process's start, as an agent's: open, declare, say so at each stage."""
    zenoh = _zenoh(default_runtime)
    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh=debug: what open() does
    print("spawned", flush=True)
    s = zenoh.open(_config(zenoh, _port(), ports, lowlatency))
    print("opened", flush=True)
    for expr in ("x/data/**", "x/control", "x/field/**"):
        s.declare_subscriber(expr, lambda _s: None)
    s.liveliness().declare_subscriber("x/tok/**", lambda _s: None)
    for key in ("state", "diag", "report"):
        s.declare_publisher(f"x/{key}/{os.getpid()}")
    s.liveliness().declare_token(f"x/tok/fresh/{os.getpid()}")
    print("declared", flush=True)
    os._exit(0)  # a wedged session never closes; this one is done


def dump(pid: int, path: Path) -> None:
    """Python's stacks (py-spy) and every thread's native ones (gdb) of ``pid`` into ``path``."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    parts = []
    for cmd in ([spy, "dump", "--native", "--pid", str(pid)],
                ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"]):
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            parts.append(" ".join(cmd) + "\n" + done.stdout + done.stderr)
        except (OSError, subprocess.TimeoutExpired) as err:
            parts.append(f"{cmd[0]}: {err}")
    path.write_text("\n==========\n".join(parts))


def wait_listening(port: int, timeout: float) -> None:
    """Until something accepts TCP on ``port`` (``TimeoutError`` after ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listening on port {port} after {timeout:.0f} s") from None
            time.sleep(0.05)


def one_open(cmd: list[str], timeout: float, dumps: Path, i: int) -> str:
    """Start one fresh process; the last stage it reached (``declared``: it finished in time;
    ``slow``: it finished only in a second ``timeout``, after its stacks were taken -- a busy
    host, not a deadlock)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    stage = "started"
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            for attempt in range(2):
                deadline = time.monotonic() + timeout
                while stage != "declared" and (left := deadline - time.monotonic()) > 0:
                    if sel.select(left):
                        line = proc.stdout.readline()
                        if not line:
                            return stage  # it exited
                        if line.strip() in STAGES:
                            stage = line.strip()
                        else:  # Zenoh's log (RUST_LOG) goes to stdout
                            sys.stderr.write(line)
                if stage == "declared":
                    return "slow" if attempt else stage
                if attempt == 0 and proc.poll() is None:
                    dumps.mkdir(parents=True, exist_ok=True)
                    dump(proc.pid, dumps / f"stuck-{i}-{proc.pid}.txt")
        return stage
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        proc.stdout.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lowlatency", action="store_true", help="the low-latency transport")
    ap.add_argument("--default-runtime", action="store_true", help="Zenoh's own runtimes, not one thread")
    ap.add_argument("--opens", type=int, default=100, help="fresh processes, one after another")
    ap.add_argument("--peers", type=int, default=5, help="flooding peers a fresh process connects to")
    ap.add_argument("--tokens", type=int, default=100, help="tokens each flooding peer holds")
    ap.add_argument("--timeout", type=float, default=20.0,
                    help="wall seconds a fresh process has to finish (and again, after its stacks are taken)")
    ap.add_argument("--dumps", type=Path, default=Path("runs/open-deadlock"), help="where stuck stacks go")
    ap.add_argument("--flood", type=int, nargs="+", metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--fresh", type=int, nargs="+", metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    flags = (["--lowlatency"] if args.lowlatency else []) + (["--default-runtime"] if args.default_runtime else [])
    if args.flood is not None:
        return flood(args.flood[0], args.flood[1:], args.seconds, args.tokens, args.lowlatency, args.default_runtime)
    if args.fresh is not None:
        return fresh(args.fresh, args.lowlatency, args.default_runtime)

    ports = [_port() for _ in range(args.peers)]
    limit = args.opens * (args.timeout + 5) + 30  # the floods outlive every fresh process
    # a mesh, each linked to those started before it, as the launcher links a run's processes
    floods = [subprocess.Popen([sys.executable, __file__, "--flood", *map(str, ports[:k + 1][::-1]),
                                "--seconds", str(limit), "--tokens", str(args.tokens), *flags],
                               stdin=subprocess.DEVNULL) for k in range(len(ports))]
    counts = {"opens": 0, "declared": 0}
    try:
        for p in ports:  # listening: a fresh open() otherwise waits out its connect retries
            wait_listening(p, 30.0)
        cmd = [sys.executable, __file__, "--fresh", *map(str, ports), *flags]
        for i in range(args.opens):
            if any(f.poll() is not None for f in floods):
                print("a flooding peer exited", file=sys.stderr)
                return 2
            stage = one_open(cmd, args.timeout, args.dumps, i)
            counts["opens"] += 1
            counts[stage] = counts.get(stage, 0) + 1
            if stage == "slow":
                print(f"{i}: slow, finished only after {args.timeout:.0f} s (stacks in {args.dumps})", flush=True)
            elif stage != "declared":
                print(f"{i}: stuck after {stage!r} for {2 * args.timeout:.0f} s (stacks in {args.dumps})", flush=True)
            if (i + 1) % 50 == 0:
                stuck = counts["opens"] - counts["declared"] - counts.get("slow", 0)
                print(f"{i + 1} opens, {stuck} stuck", flush=True)
    finally:
        for f in floods:
            f.kill()
            f.wait(10)
        print(json.dumps(counts, sort_keys=True), flush=True)
    return 0 if counts["declared"] + counts.get("slow", 0) == counts["opens"] else 1


if __name__ == "__main__":
    sys.exit(main())
