"""Damaged and odd traces, seeded: ``triseek review`` gives a review or exits 2 with one line on
stderr, never a traceback, never a hang, and never a wrong answer -- a review that says it is
complete is the undamaged trace's review, and one that is not says ``damaged`` or ``truncated``
and never holds a message the undamaged trace lacks.

Two real traces from the in-process engine (one as the recorder writes it, uncompressed; one of
a lossy run rewritten with zstd chunks) are damaged at the byte level (bit flips in chunks,
chunk headers, metadata, the summary and the footer; truncations; zeroed ranges; swapped bytes;
appended garbage) and at the record level (malformed metadata values; messages that decode but
carry odd content, which the review must flag). Every case runs ``deploy.cli.main`` in one
worker process (started once, spawned, never forked) under a per-case ``setitimer`` limit; the
test also kills the worker if it stops answering. ``trace recover`` never touches its input and
never turns damage into a trace that reviews as complete.
"""

from __future__ import annotations

import json
import os
import queue
import random
import select
import struct
import subprocess
import sys
import threading
import time
import tomllib
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from agents.inproc import run_inproc
from common import keys, messages
from common.scenario import to_toml, with_overrides
from common.theory import bound_of
from deploy.catalog import load
from tests.conftest import ROOT

SEED = 13
#: A review of these traces takes ~0.1 CPU s; a case that spends more than this CPU time is a hang
#: (the process's own CPU time, whatever the host's load). A worker silent for HANG_WALL_S wall
#: seconds more is stopped: a hang that spends no CPU (a wait without end).
CASE_LIMIT_S = 8.0
HANG_WALL_S = 120.0
RUN = "fz"

#: One worker answers every case: reads ``{"argv": [...]}`` lines, runs ``deploy.cli.main``
#: under an interval timer, answers with exit code, stdout, stderr and any traceback.
_WORKER = r"""
import contextlib, io, json, signal, sys, time, traceback, warnings
warnings.simplefilter("always")  # a warning is printed every time, not once per process
out = sys.stdout
sys.stdout = sys.stderr = io.StringIO()
from deploy.cli import main
# imported up front: the per-case limit is for the case, and a limit that interrupts an import
# leaves the module half made for every later case
import cvxpy, scipy.integrate, scipy.optimize, common.theory, common.io.review  # noqa: E401,F401

class CaseTimeout(BaseException):
    pass

def expire(_signum, _frame):
    raise CaseTimeout()

signal.signal(signal.SIGPROF, expire)
out.write("ready\n"); out.flush()
for line in sys.stdin:
    req = json.loads(line)
    so, se = io.StringIO(), io.StringIO()
    rc, tb, timed_out = None, None, False
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            signal.setitimer(signal.ITIMER_PROF, req["limit"])
            try:
                rc = main(req["argv"])
            finally:
                signal.setitimer(signal.ITIMER_PROF, 0)
    except CaseTimeout:
        timed_out = True
    except BaseException:
        tb = traceback.format_exc()
    out.write(json.dumps({"rc": rc, "stdout": so.getvalue(), "stderr": se.getvalue(), "traceback": tb,
                          "timeout": timed_out, "elapsed": time.perf_counter() - t0}) + "\n")
    out.flush()
"""


class Worker:
    """The worker process; restarted if it stops answering (a hang the timer could not break)."""

    def __init__(self):
        self.proc = None
        self._start()

    def _start(self):
        self.proc = subprocess.Popen([sys.executable, "-c", _WORKER], cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
        if self._line(180.0) != "ready\n":
            self.stop()
            raise RuntimeError("the fuzz worker did not start within 180 s")

    def _line(self, timeout: float) -> str | None:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        return self.proc.stdout.readline() if ready else None

    def run(self, argv: list[str]) -> dict:
        self.proc.stdin.write(json.dumps({"argv": argv, "limit": CASE_LIMIT_S}) + "\n")
        self.proc.stdin.flush()
        line = self._line(CASE_LIMIT_S + HANG_WALL_S)
        if not line:
            self.stop()
            self._start()
            return {"rc": None, "stdout": "", "stderr": "", "traceback": None, "timeout": True,
                    "elapsed": CASE_LIMIT_S + HANG_WALL_S}
        return json.loads(line)

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


# -- the undamaged traces -------------------------------------------------------------------


def _checksum(name: str, values: dict) -> str:
    """The ``checksum`` of a triseek metadata record, as docs/traces.md gives it (recomputed here,
    not imported, so that a test re-sealing an edited record does not trust the code under test)."""
    body = json.dumps([name, sorted((k, v) for k, v in values.items() if k != "checksum")],
                      ensure_ascii=False, separators=(",", ":"))
    return f"crc32:{zlib.crc32(body.encode()):08x}"


def rewrite(src: Path, dst: Path, meta=None, attachment=None, inject=(), compress=False, seal=True,
            data_crc=None) -> Path:
    """``src`` copied through the mcap package's reader and writer (every CRC valid), with edits:
    ``meta(name, values) -> values``, ``attachment(data) -> data``, ``inject``: ``(topic, payload,
    log_ns)`` added in log-time order. ``seal``: ``True`` re-seals each edited metadata record,
    ``False`` keeps its old checksum, ``None`` drops checksums and the data section's CRC (the
    trace an older triseek wrote)."""
    data_crc = seal is not None if data_crc is None else data_crc
    with src.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metas = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        atts = [(a.create_time, a.log_time, a.name, a.media_type, a.data) for a in reader.iter_attachments()]
        msgs = [(c.id, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, c, m in reader.iter_messages(log_time_order=False)]
    with dst.open("wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD if compress else CompressionType.NONE,
                   chunk_size=1 << 18, enable_data_crcs=data_crc)
        w.start(profile="", library="triseek (test rewrite)")
        for name, values in metas:
            edited = meta(name, dict(values)) if meta else values
            if seal is None:
                edited.pop("checksum", None)
            elif seal and edited != values:
                edited["checksum"] = _checksum(name, edited)
            w.add_metadata(name, edited)
        for create, log, name, media, data in atts:
            w.add_attachment(create, log, name, media, attachment(data) if attachment else data)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                            dict(c.metadata)) for cid, c in summary.channels.items()}
        by_topic = {c.topic: cid for cid, c in summary.channels.items()}
        for topic, _payload, _at in inject:  # a key the run never used
            if topic not in by_topic:
                by_topic[topic] = -len(by_topic)
                channels[by_topic[topic]] = w.register_channel(topic, "msgpack", 0, {"zenoh_key": topic})
        extra = sorted(inject, key=lambda x: x[2])
        for cid, log, pub, seq, data in msgs:
            while extra and extra[0][2] <= log:
                topic, payload, at = extra.pop(0)
                w.add_message(channels[by_topic[topic]], at, payload, at, 0)
            w.add_message(channels[cid], log, data, pub, seq)
        for topic, payload, at in extra:
            w.add_message(channels[by_topic[topic]], at, payload, at, 0)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """``{name: path}``: a fault-free run as the writer writes it, and a lossy run with zstd chunks."""
    tmp = tmp_path_factory.mktemp("fuzz")
    short = with_overrides(load("paper-field1"), {"run.duration": 30.0})
    bound = bound_of(short)  # cached in the traces: a review never recomputes it unless it must
    plain = tmp / "plain.mcap"
    run_inproc(short, RUN, trace=plain, bound=bound)
    lossy = with_overrides(short, {"faults.links": [{"from": a, "to": b, "delay": 0.3, "jitter": 0.1, "loss": 0.2,
                                                     "duplicate": 0.05} for a in "012" for b in "012" if a != b]})
    raw = tmp / "lossy-raw.mcap"
    run_inproc(lossy, RUN, trace=raw, bound=bound)
    return {"plain": plain, "zstd": rewrite(raw, tmp / "zstd.mcap", compress=True, seal=False)}


# -- byte-level damage ------------------------------------------------------------------------


def layout(data: bytes) -> dict:
    """Byte ranges of a finished MCAP file by kind, from its records' opcodes and lengths."""
    regions = {"header": [], "chunk": [], "chunk_head": [], "metadata": [], "attachment": [], "index": [],
               "summary": [], "footer": []}
    pos, in_summary = 8, False
    while pos + 9 <= len(data) - 8:
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        end = pos + 9 + length
        if op == 0x02:
            regions["footer"].append((pos, end))
            break
        if in_summary:
            regions["summary"].append((pos, end))
        elif op == 0x01:
            regions["header"].append((pos, end))
        elif op == 0x06:
            regions["chunk_head"].append((pos, pos + 9 + 32))
            regions["chunk"].append((pos + 9 + 32, end))
        elif op == 0x0C:
            regions["metadata"].append((pos, end))
        elif op == 0x09:
            regions["attachment"].append((pos, end))
        elif op == 0x0F:
            in_summary = True
            regions["index"].append((pos, end))
        else:
            regions["index"].append((pos, end))
        pos = end
    regions["footer"].append((len(data) - 8, len(data)))
    return regions


def damaged_bytes(data: bytes, rng: random.Random) -> list[tuple[str, bytes]]:
    """Damaged copies of ``data``, named by what was done where."""
    regions = layout(data)
    n = len(data)

    def offset_in(kind):
        a, b = rng.choice(regions[kind])
        return rng.randrange(a, b)

    def flip(buf, at):
        buf[at] ^= 1 << rng.randrange(8)

    cases = []
    for kind, count in (("chunk", 40), ("chunk_head", 12), ("metadata", 10), ("attachment", 4), ("header", 3),
                        ("index", 8), ("summary", 12), ("footer", 8)):
        for _ in range(count):
            buf = bytearray(data)
            at = offset_in(kind)
            flip(buf, at)
            cases.append((f"flip {kind} @{at}", bytes(buf)))
    for _ in range(10):  # anywhere, several bits
        buf = bytearray(data)
        spots = [rng.randrange(n) for _ in range(rng.randint(2, 8))]
        for at in spots:
            flip(buf, at)
        cases.append((f"flips @{spots}", bytes(buf)))
    # (each costs a second: a torn in-process trace has no cached bound, so review computes it)
    cuts = [rng.randrange(8, n) for _ in range(7)] + [regions["summary"][0][0], n - 1, n - 8, 9]
    for cut in cuts:
        cases.append((f"truncate @{cut}", data[:cut]))
    for _ in range(8):
        at, length = rng.randrange(n), rng.choice((1, 8, 64, 4096))
        cases.append((f"zero {length} @{at}", data[:at] + bytes(min(length, n - at)) + data[at + length:]))
    for _ in range(8):
        at = rng.randrange(n - 2)
        buf = bytearray(data)
        buf[at], buf[at + 1] = buf[at + 1], buf[at]
        if buf != data:
            cases.append((f"swap @{at}", bytes(buf)))
    a, b = regions["chunk"][1]
    for name, junk in (("random", rng.randbytes(300)), ("zeros", bytes(100)), ("chunk copy", data[a - 41:b]),
                       ("magic", b"\x89MCAP0\r\n")):
        cases.append((f"append {name}", data + junk))
    return [(name, damaged) for name, damaged in cases if damaged != data]  # a zeroed zero is no damage


# -- record-level: malformed metadata, odd messages --------------------------------------------


def _deep(n: int) -> str:
    return "[" * n + "]" * n


def _scenario_edits(toml_text: str) -> dict:
    doc = tomllib.loads(toml_text)
    stiff = json.loads(json.dumps(doc))
    stiff["gains"]["k1"] = 1e6
    huge_horizon = json.loads(json.dumps(doc))
    huge_horizon["run"]["duration"] = 1e300
    edits = {
        "stiff k1 = 1e6": to_toml(stiff),
        "duration 1e300": to_toml(huge_horizon),
        "huge integer": toml_text.replace("seed = 1", "seed = " + "9" * 5000),
        "4000-digit gain": toml_text.replace("k0 = 0.7", "k0 = " + "9" * 4000),
        "4000-digit seed": toml_text.replace("seed = 1", "seed = " + "9" * 4000),
        "deep nesting": toml_text + "\nextra = " + _deep(5000) + "\n",
        "not TOML": toml_text[: len(toml_text) // 2] + "\n[[[",
        "2 MiB": toml_text + "# padding\n" * ((2 << 20) // 10),
    }
    assert all(text != toml_text for text in edits.values())
    return edits


def metadata_cases(src: Path, tmp: Path) -> list[tuple[str, Path, object]]:
    """``(name, trace, check)``: ``check(review)`` is what a review of it must show (``None``: it
    must equal the undamaged trace's review if it says it is complete, like byte damage)."""
    with src.open("rb") as f:
        toml_text = next(dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "triseek")["scenario_toml"]
    bounds = {"bound_json a list": "[1, 2]", "bound_json not JSON": "{", "bound_json deep": _deep(100_000),
              "bound_json wrong types": json.dumps({"bound_m": "far", "status": 3, "reason": None})}
    out = []
    for seal, how in ((True, "sealed"), (False, "unsealed"), (None, "no checksum")):
        for name, value in bounds.items():
            path = rewrite(src, tmp / f"{name} {how}.mcap".replace(" ", "_"), seal=seal,
                           meta=lambda n, v, value=value: {**v, "bound_json": value} if "bound_json" in v else v)
            out.append((f"{name} ({how})", path, None))
        for name, text in list(_scenario_edits(toml_text).items())[: 7 if seal else 2]:
            # in the metadata only: the attached scenario.toml (with its own CRC) disagrees
            path = rewrite(src, tmp / f"{name} meta {how}.mcap".replace(" ", "_"), seal=seal,
                           meta=lambda n, v, text=text: {**v, "scenario_toml": text} if n == "triseek" else v)
            out.append((f"scenario {name}, metadata only ({how})", path, None))
    for name, text in _scenario_edits(toml_text).items():  # the metadata and the attachment agree
        path = rewrite(src, tmp / f"{name} both.mcap".replace(" ", "_"), attachment=lambda _d, text=text: text.encode(),
                       meta=lambda n, v, text=text: {**v, "scenario_toml": text} if n == "triseek" else v)
        check = {"stiff k1 = 1e6": _no_ideal, "duration 1e300": _any, "4000-digit seed": _any}.get(name, _refused)
        out.append((f"scenario {name}, metadata and attachment", path, check))
    out.append(("format damaged", rewrite(src, tmp / "format.mcap", seal=None,
                                          meta=lambda n, v: {**v, "format": "triseek.trace/9"} if n == "triseek" else v),
                _refused))
    return out


def _state(sender, step, x=(1.0, 2.0), seq=None):
    return messages.encode(messages.State(sender, step + 1 if seq is None else seq, step, 0.1 * step, x, 1.0, None, 0.0))


def odd_cases(src: Path, tmp: Path, last_ns: int) -> list[tuple[str, Path, object]]:
    """Traces whose every record is intact but that carry messages that decode and are odd: the
    kind a buggy or hostile process can put on the wire. Each must be flagged, never crash review."""
    rep = lambda role: keys.report(RUN, role)  # noqa: E731
    row = lambda sender, seq=5, sent=1.0, recv=1.0: messages.ReceivedRow(sender, seq, sent, recv)  # noqa: E731
    report = lambda role, rows=(), steps=(): messages.encode(messages.Report(role, 99, 1.0, list(rows), list(steps)))  # noqa: E731
    diag = lambda role, stats: messages.encode(messages.Diag(role, 2, 30.0, stats))  # noqa: E731
    netem = messages.encode(messages.Netem("launcher", 1, 1.0, {"links": {"0->1": {"packets": "many", "lost": []}},
                                                                "final": True}))
    radio = {"packets": 10, "lost": 0, "radio_packets": 5, "radio_lost": 1, "radio_per": 7.0,
             "radio_lost_expected": 1.0, "radio_lost_sd": 0.5, "radio_age_p50_ms": 1.0, "radio_age_max_ms": 2.0}
    radio_odd = lambda **c: messages.encode(messages.Netem("launcher", 1, 1.0, {"links": {"0->1": {**radio, **c}},  # noqa: E731
                                                                             "final": True}))
    cases = {
        "report row from sender 1->x": [(rep("0"), report("0", [row("1->x")]), 10**9)],
        "report row seq 2**62": [(rep("1"), report("1", [row("0", 2**62)]), 10**9)],
        "report row from field seq 2**62": [(rep("1"), report("1", [row("field", 2**62)]), 10**9)],
        "report row received at 1e300 s": [(rep("2"), report("2", [row("0", 7, 0.7, 1e300)]), 10**9)],
        "report from a role not in the run": [(rep("0"), report("7", [row("0")]), 10**9)],
        "report step row 2**62": [(rep("0"), report("0", steps=[messages.StepRow(2**62, 1.0, 1.0, None, None, None,
                                                                                   1, 1)]), 10**9)],
        # after the agents' own final reports: the last report of each is the one that counts
        "diag status a dict": [(keys.diag(RUN, "1"), diag("1", {"status": {"ok": True}, "steps": 300}), last_ns + 1)],
        "diag counts not numbers": [(keys.diag(RUN, "2"), diag("2", {"status": "ok", "deadline_misses": "none",
                                                                     "implausible": [1], "steps": b"\x00"}),
                                     last_ns + 1)],
        "diag huge counts": [(keys.diag(RUN, "0"), diag("0", {"status": "ok", "deadline_misses": 2**64 - 1,
                                                              "steps": 2**63}), last_ns + 1)],
        "leader state at step 2**62": [(keys.state(RUN, "0"), _state("0", 2**62), last_ns)],
        "follower state at step 2**62": [(keys.state(RUN, "2"), _state("2", 2**62), last_ns)],
        "leader state 1e300 m away, before the real one": [(keys.state(RUN, "0"), _state("0", 100, (1e300, -1e300)),
                                                            10**10 - 1)],
        "state of agent 9 on agent 0's key": [(keys.state(RUN, "0"), _state("9", 3), 10**8)],
        "netem counters not numbers": [(keys.netem(RUN), netem, 10**9)],
        "netem counters on agent 0's state key": [(keys.state(RUN, "0"), netem, 10**9)],
        "netem radio PER 7": [(keys.netem(RUN), radio_odd(), 10**9)],
        "netem radio counters without a PER": [(keys.netem(RUN), radio_odd(radio_per=None, radio_lost_expected=None),
                                                10**9)],
        "netem radio losing more than it decided": [(keys.netem(RUN), radio_odd(radio_per=0.2, radio_lost=6), 10**9)],
    }
    return [(name, rewrite(src, tmp / f"odd-{n}.mcap", inject=inject), _flagged)
            for n, (name, inject) in enumerate(cases.items())]


def _flagged(res: dict, ref: dict) -> str | None:
    if res.get("status") == ref.get("status"):
        return f"status {res.get('status')!r}: the odd content is not flagged"
    return None


def _no_ideal(res: dict, ref: dict) -> str | None:
    if res.get("ideal_final_error_m") is not None:
        return "a stiff scenario's ideal run reported as computed"
    if not res.get("ideal_reason"):
        return "no reason given for the ideal run not computed"
    return None


def _any(res: dict, ref: dict) -> str | None:
    return None


def _refused(res: dict, ref: dict) -> str | None:
    return f"a review ({res.get('status')!r}) of a trace whose scenario cannot be read"


# -- judging ------------------------------------------------------------------------------------


def _comparable(res: dict) -> dict:
    """A review without what says where and how the file was read."""
    return {k: v for k, v in res.items() if k not in ("trace", "integrity")}


def _claims_complete(res: dict) -> bool:
    # reviews by triseek before issue 13 had no "complete": they claimed it unless "truncated"
    return bool(res.get("complete", not res.get("truncated", True)))


def judge(out: dict, ref: dict | None, check=None) -> str | None:
    """``None`` if the CLI's answer is acceptable, else what is wrong with it."""
    if out["timeout"]:
        return "hang"
    if out["traceback"]:
        return "traceback: " + out["traceback"].strip().splitlines()[-1]
    if "Traceback" in out["stderr"]:
        return "traceback on stderr"
    rc, err = out["rc"], out["stderr"].strip().splitlines()
    if rc not in (0, 2):
        return f"exit {rc}"
    if rc == 2 and len(err) != 1:
        return f"exit 2 with {len(err)} lines on stderr: {err[:3]}"
    if rc == 0 and err:
        return f"exit 0 with stderr: {err[:3]}"
    if not out["stdout"].strip():
        return None if rc == 2 else "exit 0 without a review"
    try:
        res = json.loads(out["stdout"])
    except ValueError as e:
        return f"stdout is not JSON: {e}"
    if check is not None:
        return check(res, ref)
    if _claims_complete(res):
        if _comparable(res) != _comparable(ref):
            diff = sorted(k for k in set(res) | set(ref) if k not in ("trace", "integrity") and res.get(k) != ref.get(k))
            return f"wrong answer: a complete review differs in {diff}"
        return None
    status, why = str(res.get("status", "")), (res.get("reasons") or [""])[0]
    if status == "ok" or not why.startswith(("trace damaged", "trace truncated")):
        return f"incomplete review with status {status!r} ({why[:80]!r})"
    if why.startswith("trace damaged") and rc != 2:
        return "a damaged review exits 0"
    more = {t: n for t, n in res.get("channels", {}).items() if n > ref["channels"].get(t, 0)}
    if more:
        return f"wrong answer: more messages than were written on {sorted(more)}"
    return None


def test_damaged_and_odd_traces_get_a_review_or_one_line_never_a_wrong_answer(originals, tmp_path):
    rng = random.Random(SEED)
    workers = queue.SimpleQueue()  # two worker processes, one per core, each case on whichever is free
    failures, tally, t0 = [], {"cases": 0, "clean": 0, "tracebacks": 0, "hangs": 0, "wrong answers": 0,
                               "other": 0}, time.perf_counter()
    lock = threading.Lock()

    def case(name, path, ref, check=None, data=None):
        worker = workers.get()
        try:
            if data is not None:
                path.write_bytes(data)
            out = worker.run(["review", str(path), "--json"])
            verdict = judge(out, ref, check)
        finally:
            workers.put(worker)
            if data is not None:
                path.unlink(missing_ok=True)
        with lock:
            tally["cases"] += 1
            if verdict is None:
                tally["clean"] += 1
                return
            kind = ("tracebacks" if verdict.startswith("traceback") else "hangs" if verdict == "hang"
                    else "wrong answers" if verdict.startswith("wrong answer") else "other")
            tally[kind] += 1
            failures.append(f"{name}: {verdict}")

    started = []
    try:
        for _ in range(2):
            started.append(Worker())
            workers.put(started[-1])
        refs = {}
        for label, path in originals.items():
            out = started[0].run(["review", str(path), "--json"])
            assert out["rc"] == 0 and not out["stderr"], out
            refs[label] = json.loads(out["stdout"])
            assert _claims_complete(refs[label]) and refs[label]["status"] == "ok"
        jobs = []  # (name, path, reference review, check, bytes to write first)
        for label, path in originals.items():
            data = path.read_bytes()
            for n, (name, damaged) in enumerate(damaged_bytes(data, rng)):
                jobs.append((f"{label}: {name}", tmp_path / f"{label}-{n}.mcap", refs[label], None, damaged))
        plain, ref = originals["plain"], refs["plain"]
        for name, path, check in metadata_cases(plain, tmp_path):
            jobs.append((name, path, ref, check, None))
        last_ns = int(ref["end_s"] * 1e9)
        for name, path, check in odd_cases(plain, tmp_path, last_ns):
            jobs.append((name, path, ref, check, None))
        pool = ThreadPoolExecutor(len(started))
        try:
            for f in [pool.submit(case, *job) for job in jobs]:
                f.result()
        finally:
            pool.shutdown(cancel_futures=True)  # a case that raised: the rest are not run
    finally:
        for worker in started:
            worker.stop()
    elapsed = time.perf_counter() - t0
    print(f"fuzz: {tally} in {elapsed:.1f} s")
    assert tally["cases"] > 300
    assert not failures, f"{len(failures)} of {tally['cases']} cases failed ({tally}):\n" + "\n".join(failures[:60])


def test_recover_never_touches_its_input_nor_launders_damage(originals, tmp_path):
    """``trace recover`` of damaged traces: the input byte-identical after, and what it writes
    never reviews as complete unless the input was."""
    rng = random.Random(SEED + 1)
    data = originals["plain"].read_bytes()
    regions = layout(data)
    worker = Worker()
    problems = []
    try:
        ref = json.loads(worker.run(["review", str(originals["plain"]), "--json"])["stdout"])
        for n in range(12):
            buf = bytearray(data)
            a, b = rng.choice(regions["chunk"])
            buf[rng.randrange(a, b)] ^= 1 << rng.randrange(8)
            src, dst = tmp_path / f"bad{n}.mcap", tmp_path / f"bad{n}.recovered.mcap"
            src.write_bytes(bytes(buf))
            out = worker.run(["trace", "recover", str(src), "--json"])
            verdict = judge(out, None, check=_any)
            if verdict:
                problems.append(f"recover {n}: {verdict}")
            if src.read_bytes() != bytes(buf):
                problems.append(f"recover {n}: the input was modified")
            if dst.exists():
                rev = worker.run(["review", str(dst), "--json"])
                verdict = judge(rev, ref)
                if verdict:
                    problems.append(f"review of recovered {n}: {verdict}")
                if rev["stdout"].strip() and _claims_complete(json.loads(rev["stdout"])):
                    problems.append(f"review of recovered {n}: claims complete after dropping damage")
        foreign = tmp_path / "foreign.mcap"
        with foreign.open("wb") as f:
            w = Writer(f)
            w.start(profile="ros2", library="another tool")
            w.add_metadata("triseek", {"format": "triseek.trace/1"})  # even with our record: not our profile
            w.add_message(w.register_channel("/chatter", "cdr", 0), 0, b"\x00\x01", 0)
            w.finish()
        before = foreign.read_bytes()
        for argv in (["trace", "recover", str(foreign)], ["trace", "recover", str(foreign), "--in-place"]):
            out = worker.run(argv)
            if out["rc"] != 2 or len(out["stderr"].strip().splitlines()) != 1 or out["traceback"]:
                problems.append(f"{argv}: {out}")
        if foreign.read_bytes() != before or (tmp_path / "foreign.recovered.mcap").exists():
            problems.append("a foreign MCAP was modified or copied")
    finally:
        worker.stop()
    assert not problems, "\n".join(problems)


def test_the_real_command_line_keeps_stderr_to_one_line(originals, tmp_path):
    """The same promise from real ``triseek`` processes (what the worker cannot see: C-level
    writes to stderr, interpreter shutdown)."""
    data = originals["plain"].read_bytes()
    a, b = layout(data)["chunk"][2]
    bad = bytearray(data)
    bad[(a + b) // 2] ^= 0x10
    cases = {"chunk flip": bytes(bad), "cut": data[: len(data) // 2], "garbage": b"\x89MCAP0\r\n" + bytes(64)}
    for name, content in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        path.write_bytes(content)
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "review", str(path)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONWARNINGS": "always"})
        try:
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        lines = stderr.strip().splitlines()
        assert "Traceback" not in stderr and len(lines) == (proc.returncode == 2), (name, stderr)
        if name == "chunk flip":  # the intact rest reviewed, the damage named, exit 2
            assert proc.returncode == 2 and "DAMAGED" in stdout and "bad chunk" in lines[0], (stdout[:300], lines)
        elif name == "cut":  # a torn trace: read up to its last complete record, as before
            assert proc.returncode == 0 and "TRUNCATED" in stdout, (stdout[:300], lines)
        else:
            assert proc.returncode == 2 and not stdout, (stdout[:300], lines)
