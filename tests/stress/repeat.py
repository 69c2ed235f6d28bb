"""``python -m tests.stress.repeat [options] -- RUN ARGS``: repeat one ``triseek run`` many times,
beside CPU hogs, and count how the runs end -- the proof that a rare failure is gone (not part
of the test suite; docs/robustness.md gives the counts it measured).

Each repetition is ``triseek run RUN ARGS --out DIR/<i> --json``; ``--jobs`` of them run at once
and ``--hogs`` busy processes beside them. A process of a repetition still alive
``--dump-after`` seconds after its repetition started has its stacks written to
``DIR/<i>/stuck-<pid>.txt`` (``py-spy dump`` for Python's, ``gdb`` for every thread's native
frames, where installed) before the launcher's own limits end it. Taking the stacks stops the
process (``gdb`` attaches with ptrace), so a repetition dumped while it still runs is no longer
the run it was: keep ``--dump-after`` (60 s by default) well past a repetition's normal length
under the load of the loop. One JSON line a repetition
goes to ``DIR/results.jsonl``; the counts by status are printed at the end. The folders of
runs that ended ``ok`` are removed unless ``--keep``.

``--stop ROLE:AFTER_S:FOR_S`` stops one process of each repetition (SIGSTOP) ``AFTER_S`` wall
seconds after every agent's log says it started, and continues it (SIGCONT) ``FOR_S`` later, as
``tests/test_campaign.py`` does; ROLE is one of ``DIR/<i>/processes.json`` or ``launcher``.
``--check-trace`` holds each trace to what the agents' final diags say they sent (states, step
rows, reports: ``trace_short`` in the row) and, with ``--exact SCENARIO:DURATION``, the run's
final error to the in-process run's (``exact``); a run that is ``ok`` with a final error that is
not exact is counted as ``ok_not_exact``. ``--net-counters`` keeps, per process of the run, the
last UDP, IP-reassembly and device-drop counters of its network namespace (``/proc/<pid>/net``:
in a packet-mode run each process has a namespace of its own; ``net`` in the row). The environment is passed on to every run
(``TRISEEK_ZENOH_LEASE_S=1`` for the campaign's short lease).

    python -m tests.stress.repeat -n 200 --jobs 2 --hogs 1 -- --from-trace T.mcap --duration 1
    TRISEEK_ZENOH_LEASE_S=1 python -m tests.stress.repeat -n 200 --jobs 2 --hogs 1 \
        --stop recorder:2:3 --check-trace --exact paper-field1:500 -- paper-field1 --duration 500
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HOG = "while True: pass"


def _processes_of(folder: Path) -> list[tuple[int, float]]:
    """(pid, age in s) of every process whose command line names ``folder``."""
    out, tick = [], os.sysconf("SC_CLK_TCK")
    uptime = float(Path("/proc/uptime").read_text().split()[0])
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            start = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[19]) / tick
        except (OSError, IndexError, ValueError):
            continue
        if str(folder) in cmd and "tests.stress" not in cmd:
            out.append((int(entry.name), uptime - start))
    return out


def _dump(pid: int, path: Path) -> None:
    """Stacks of ``pid`` into ``path``: Python's (py-spy), then every thread's (gdb)."""
    parts = []
    try:
        parts.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
    except OSError:
        return
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    for cmd in ([spy, "dump", "--pid", str(pid)], ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"]):
        if not (os.access(cmd[0], os.X_OK) or shutil.which(cmd[0])):
            continue
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            parts.append(done.stdout + done.stderr)
        except (OSError, subprocess.TimeoutExpired) as err:
            parts.append(f"{cmd[0]}: {err}")
    path.write_text("\n==========\n".join(parts))


def _stop_spec(text: str) -> tuple[str, float, float]:
    """``ROLE:AFTER_S:FOR_S`` as ``(role, after_s, for_s)``."""
    try:
        role, after, for_ = text.split(":")
        return role, float(after), float(for_)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROLE:AFTER_S:FOR_S, e.g. recorder:2:3") from None


def _exact_spec(text: str) -> tuple[str, float]:
    """``SCENARIO:DURATION`` as ``(scenario, duration)``."""
    name, _, duration = text.rpartition(":")
    try:
        return name, float(duration)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SCENARIO:DURATION, e.g. paper-field1:500") from None


def _exact_error(name: str, duration: float) -> float:
    """The leader's final error of ``name`` run in-process for ``duration`` simulated s: on the
    lockstep clock, every real run's."""
    from agents.inproc import run_inproc
    from common.scenario import load_scenario, with_overrides

    path = Path(name) if name.endswith(".toml") else ROOT / "deploy" / "scenarios" / f"{name}.toml"
    return run_inproc(with_overrides(load_scenario(path), {"run.duration": duration})).final_error_m


def started(folder: Path) -> bool:
    """Whether every agent of the run in ``folder`` has logged its start."""
    logs = [folder / f"agent{i}.log" for i in "012"]
    return all(p.exists() and "started (" in p.read_text(errors="replace") for p in logs)


def repetition_arguments(ap: argparse.ArgumentParser, hogs: int) -> None:
    """The options every stress harness takes: how many repetitions, how many at once, beside how
    many CPU hogs."""
    ap.add_argument("-n", type=int, default=200, help="repetitions (default 200)")
    ap.add_argument("--jobs", type=int, default=2, help="repetitions at once (default 2)")
    ap.add_argument("--hogs", type=int, default=hogs, help=f"busy processes beside them (default {hogs})")


def _signal_role(proc: subprocess.Popen, folder: Path, spec: tuple[str, float, float], deadline: float,
                 done: threading.Event) -> str | None:
    """Stop ``spec``'s role of the run ``proc`` writes into ``folder`` and continue it, as
    :func:`_stop_spec` says; what kept it from that, or whether every agent had finished just
    before the SIGCONT (``"finished while stopped: True"``). Ends by ``deadline`` (monotonic)
    or when ``done`` is set."""
    role, after_s, for_s = spec
    while not started(folder):
        if done.wait(0.05) or proc.poll() is not None or time.monotonic() > deadline:
            return "the agents never started"
    if done.wait(after_s):
        return "the run ended before the stop"
    if role == "launcher":
        pid = proc.pid
    else:
        try:
            pid = {p["role"]: p["pid"] for p in json.loads((folder / "processes.json").read_text())}[role]
        except (OSError, ValueError, KeyError):
            return f"no {role} in processes.json"
    try:
        os.kill(pid, signal.SIGSTOP)
    except ProcessLookupError:
        return f"{role} (pid {pid}) gone before the stop"
    try:
        done.wait(for_s)
        finished = all("finished:" in (folder / f"agent{i}.log").read_text(errors="replace") for i in "012")
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    return f"finished while stopped: {finished}"


def _trace_check(folder: Path) -> dict:
    """What the trace lacks against each agent's final diag (states, step rows, reports), and the
    leader's final error it gives, from ``folder/trace.mcap``."""
    from common import roster
    from common.io.trace import read_trace

    try:
        tr = read_trace(folder / "trace.mcap")
    except Exception as err:  # a torn or absent trace: the row says why, the loop goes on
        return {"trace_error": f"{type(err).__name__}: {err}"[:300]}
    short = {}
    for r in roster.AGENTS:
        d = tr.diags.get(r)
        if not isinstance(d, dict):
            short[f"diag/{r}"] = 1
            continue
        reports = sum(n for topic, n in tr.counts.items() if topic.endswith(f"/report/{r}"))
        for what, held in (("states_published", len(tr.states.get(r, {}))), ("step_rows", len(tr.steps.get(r, {}))),
                           ("reports", reports)):
            sent = d.get(what)
            if type(sent) is int and held < sent:
                short[f"{what}/{r}"] = sent - held
    return {"trace_short": short}


#: The counters of a namespace that say where a datagram was lost: ``(table, field)`` of
#: ``/proc/<pid>/net/snmp``.
SNMP_FIELDS = (("Udp", "InDatagrams"), ("Udp", "RcvbufErrors"), ("Udp", "InErrors"), ("Udp", "SndbufErrors"),
               ("Ip", "ReasmReqds"), ("Ip", "ReasmFails"), ("Ip", "ReasmTimeout"))


def _net_counters(pid: int) -> dict | None:
    """The :data:`SNMP_FIELDS` of ``pid``'s network namespace, and each device's received and
    sent drops (``rx_drop``/``tx_drop``), or ``None`` once it is gone."""
    try:
        snmp = Path(f"/proc/{pid}/net/snmp").read_text().splitlines()
        dev = Path(f"/proc/{pid}/net/dev").read_text().splitlines()[2:]
    except OSError:
        return None
    tables = {}
    for names, values in zip(snmp[::2], snmp[1::2]):
        table, _, names = names.partition(":")
        tables[table] = dict(zip(names.split(), values.partition(":")[2].split()))
    out = {f"{t}.{f}": int(tables[t][f]) for t, f in SNMP_FIELDS if f in tables.get(t, {})}
    for line in dev:
        name, _, fields = line.partition(":")
        f = fields.split()
        if name.strip() != "lo" and len(f) >= 12:
            out[f"{name.strip()}.rx_drop"], out[f"{name.strip()}.tx_drop"] = int(f[3]), int(f[11])
    return out


def _watch_net(folder: Path, done: threading.Event, last: dict) -> None:
    """Until ``done``: every 0.2 s, the :func:`_net_counters` of each process in
    ``folder/processes.json`` into ``last`` (role -> counters), so the values a process had
    just before it ended are kept."""
    while not done.wait(0.2):
        try:
            procs = json.loads((folder / "processes.json").read_text())
        except (OSError, ValueError):
            continue
        for p in procs:
            got = _net_counters(p["pid"])
            if got is not None:
                last[p["role"]] = got


def _repeat(i: int, args, run_args: list[str], out: Path) -> dict:
    folder = out / str(i)
    cmd = [sys.executable, "-m", "deploy.cli", "run", *run_args, "--out", str(folder), "--json"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dumped: set[int] = set()
    stop = threading.Event()

    def watch():
        while not stop.wait(1.0):
            if time.monotonic() - t0 < args.dump_after:
                continue
            for pid, age in _processes_of(folder):
                if pid not in dumped and age >= args.dump_after and folder.exists():
                    dumped.add(pid)
                    _dump(pid, folder / f"stuck-{pid}.txt")

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    stopped: list = []
    stopper = net_watcher = None
    net: dict = {}
    if args.net_counters:
        net_watcher = threading.Thread(target=_watch_net, args=(folder, stop, net), daemon=True)
        net_watcher.start()
    if args.stop:
        stopper = threading.Thread(target=lambda: stopped.append(
            _signal_role(proc, folder, args.stop, t0 + args.timeout, stop)), daemon=True)
        stopper.start()
    try:
        stdout, stderr = proc.communicate(timeout=args.timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        stop.set()
        watcher.join(5)
        if stopper is not None:
            stopper.join(args.stop[2] + 5)  # its SIGCONT is in its own finally
        if net_watcher is not None:
            net_watcher.join(5)
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    row = {"i": i, "exit_code": proc.returncode, "wall_s": round(time.monotonic() - t0, 2), "stuck_dumps": len(dumped)}
    if args.stop:
        said = stopped[0] if stopped else "the stopper did not finish"
        row["stop_missed"] = None if said.startswith("finished while stopped") else said
        row["finished_while_stopped"] = said.endswith(": True")
    summary: dict = {}
    try:
        summary = json.loads(stdout)
        row.update(status=summary["status"], reasons=summary.get("reasons", []),
                   not_alive="not alive after" in (summary.get("reason") or ""))
    except (ValueError, KeyError, TypeError):
        row.update(status="no summary", reasons=[stderr.strip().splitlines()[-1] if stderr.strip() else ""],
                   not_alive=False)
    if args.net_counters:
        row["net"] = net
        # the link emulator's drops on each link into the recorder (a packet-mode run's summary)
        netem = summary.get("netem") if isinstance(summary, dict) else None
        links = (netem or {}).get("links") or {}
        row["netem_to_recorder"] = {k: {f: v.get(f) for f in ("packets", "delivered", "lost", "queue_drops", "write_drops")}
                                    for k, v in links.items() if k.endswith("->recorder") and isinstance(v, dict)}
    clean = row["status"] == "ok"
    if args.check_trace:
        row.update(_trace_check(folder))
        clean = clean and not row.get("trace_short") and "trace_error" not in row
    if args.exact_error is not None:
        row["final_error_m"] = summary.get("final_error_m") if isinstance(summary, dict) else None
        row["exact"] = row["final_error_m"] == args.exact_error
        clean = clean and row["exact"]
    if clean and not dumped and not args.keep:
        shutil.rmtree(folder, ignore_errors=True)
    return row


def _cancelled_on_interrupt(rows, pool: ThreadPoolExecutor):
    """``rows`` as they come; on Ctrl-C the repetitions not yet begun are cancelled, so the
    pool's end waits only for those running (each bounded by ``--timeout``)."""
    try:
        yield from rows
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        raise


def repeat_all(args, one, tally) -> collections.Counter:
    """``one(i)`` for each of ``args.n`` repetitions, ``args.jobs`` at once beside ``args.hogs`` CPU
    hogs: each row appended to ``args.out/results.jsonl`` and given to ``tally(row, counts)``. A
    Ctrl-C cancels the repetitions not yet begun; the hogs are stopped however it ends."""
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    counts: collections.Counter = collections.Counter()
    try:
        with (args.out / "results.jsonl").open("a") as results, ThreadPoolExecutor(args.jobs) as pool:
            for row in _cancelled_on_interrupt(pool.map(one, range(args.n)), pool):
                results.write(json.dumps(row) + "\n")
                results.flush()
                tally(row, counts)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(10)
    return counts


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("usage: python -m tests.stress.repeat [options] -- RUN ARGS (see --help)", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m tests.stress.repeat", description=__doc__.splitlines()[0])
    repetition_arguments(ap, hogs=2)
    ap.add_argument("--dump-after", type=float, default=60.0, help="dump a run's processes alive this long (s)")
    ap.add_argument("--timeout", type=float, default=300.0, help="wall seconds a repetition may take")
    ap.add_argument("--out", type=Path, default=Path("runs/stress"), help="folder of the repetitions")
    ap.add_argument("--keep", action="store_true", help="keep the folders of runs that ended ok")
    ap.add_argument("--stop", type=_stop_spec, metavar="ROLE:AFTER_S:FOR_S",
                    help="SIGSTOP ROLE AFTER_S wall s after the agents start, SIGCONT FOR_S later")
    ap.add_argument("--check-trace", action="store_true",
                    help="count what each trace lacks against the agents' final diags")
    ap.add_argument("--exact", type=_exact_spec, metavar="SCENARIO:DURATION",
                    help="compare each run's final error with this scenario's in-process run")
    ap.add_argument("--net-counters", action="store_true",
                    help="keep each process's last UDP, IP-reassembly and device-drop counters of its namespace")
    args = ap.parse_args(argv[:cut])
    run_args = argv[cut + 1:]
    args.exact_error = _exact_error(*args.exact) if args.exact else None
    if args.exact_error is not None:
        print(f"in-process final error: {args.exact_error!r} m", flush=True)
    out = args.out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    def tally(row: dict, counts: collections.Counter) -> None:
        counts[row["status"]] += 1
        counts["not_alive"] += row["not_alive"]
        counts["stuck"] += bool(row["stuck_dumps"])
        counts["stop_missed"] += bool(row.get("stop_missed"))
        counts["finished_while_stopped"] += bool(row.get("finished_while_stopped"))
        counts["trace_short"] += bool(row.get("trace_short") or "trace_error" in row)
        if "exact" in row:
            counts["not_exact"] += not row["exact"]
            counts["ok_not_exact"] += row["status"] == "ok" and not row["exact"]
        if row["status"] != "ok" or row.get("trace_short") or row.get("exact") is False:
            print(f"{row['i']}: {row['status']}: {'; '.join(row['reasons'])[:200]} "
                  f"short={row.get('trace_short')} err={row.get('final_error_m')}", flush=True)

    counts = repeat_all(args, lambda i: _repeat(i, args, run_args, out), tally)
    print(json.dumps(dict(counts), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
