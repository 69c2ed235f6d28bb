"""``triseek bench trace``: the recorder's throughput against the mcap writer alone, and
``review --json`` on a whole trace."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.scenario import with_overrides
from deploy.bench.core import median_time, run_seconds, sized
from deploy.catalog import load


def _bus_traffic(scenario, run_id: str = "bench") -> list[tuple[str, bytes, float]]:
    """Every message of an in-process run of ``scenario`` as the recorder would receive it."""
    from agents import inproc

    traffic: list[tuple[str, bytes, float]] = []
    inproc.run_inproc(scenario, run_id, tap=lambda key, payload, t: traffic.append((key, payload, t)))
    return traffic


def _records(path: Path) -> list[tuple[str, bytes, int]]:
    """Every message of the trace at ``path``: topic, payload, log time (ns), in the file's order."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        messages = make_reader(f).iter_messages(log_time_order=False)
        return [(channel.topic, msg.data, msg.log_time) for _schema, channel, msg in messages]


def _bare_write(path: Path, records, **options) -> None:
    """``mcap``'s ``Writer`` alone (uncompressed, ``options`` its other settings) writing
    ``records``, ``(topic, payload, log time ns)`` each, a channel per topic."""
    from mcap.writer import CompressionType, Writer

    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE, **options)
        w.start()
        channels: dict[str, int] = {}
        for key, payload, ns in records:
            ch = channels.get(key)
            if ch is None:
                ch = channels[key] = w.register_channel(key, "msgpack", 0)
            w.add_message(ch, ns, payload, ns)
        w.finish()


def run_trace(size: str = "full") -> dict:
    """Recorder throughput (TraceWriter as the recorder uses it: each message decoded and written
    to its raw channel as it comes, the Foxglove views built from the file at the finish) against
    the mcap writer writing the same payloads directly; the writer's floor (the same writer putting
    down every message of the recorder's trace, views included, already encoded); and ``review
    --json`` on a 500 s paper-field1 trace."""
    from common.theory import bound_of
    from common.io.trace import TraceWriter
    from common.io.trace.writer import CHUNK_BYTES, DATA_CRCS

    scenario = load("paper-field1")
    scenario = with_overrides(scenario, {"run.duration": run_seconds(size, scenario.run.duration)})
    traffic = _bus_traffic(scenario)
    t0 = time.perf_counter()
    bound = bound_of(scenario)  # computed once, by whoever starts the run (cached in the trace for review)
    bound_s = time.perf_counter() - t0
    repeats = sized(size, 3, 1, 1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        during: list[float] = []
        finishing: list[float] = []
        held: list[tuple[str, bytes, int]] = []  # the recorder's trace, read back once it exists

        def recorder():  # as the recorder writes a run: the raw channels as messages come, the views at the finish
            (tmp / "rec.mcap").unlink(missing_ok=True)  # a trace is never written over: each repeat anew
            w = TraceWriter(tmp / "rec.mcap", "bench", scenario, engine="inproc", views_at_finish=True)
            t0 = time.perf_counter()
            for key, payload, t in traffic:
                w.add(key, payload, t)
            during.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            w.finish(bound)
            finishing.append(time.perf_counter() - t0)

        def raw_mcap():  # the baseline: the raw payloads alone, at mcap's default settings
            _bare_write(tmp / "raw.mcap", ((key, payload, int(t * 1e9)) for key, payload, t in traffic))

        def every_record():  # the writer alone, as the recorder's is set, writing every message its trace holds
            _bare_write(tmp / "floor.mcap", held, chunk_size=CHUNK_BYTES, enable_data_crcs=DATA_CRCS)

        # interleaved, so that both see the host in the same state; the baselines, each several
        # times shorter, after each of the recorder's
        rec, raw, floor = [], [], []
        for _ in range(repeats):
            rec.append(median_time(recorder, 1))
            if not held:
                held[:] = _records(tmp / "rec.mcap")
            raw += [median_time(raw_mcap, 1) for _ in range(3)]
            floor += [median_time(every_record, 1) for _ in range(2)]
        rec_s, raw_s, floor_s = statistics.median(rec), statistics.median(raw), statistics.median(floor)
        review_s = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-m", "deploy.cli", "review", str(tmp / "rec.mcap"), "--json"],
                                 capture_output=True, text=True, timeout=120)
            review_s.append(time.perf_counter() - t0)
            if out.returncode != 0:
                raise RuntimeError(f"review failed: {out.stderr.strip()}")
        size = (tmp / "rec.mcap").stat().st_size
        final = json.loads(out.stdout)["final_error_m"]
    n = len(traffic)
    return {
        "messages": n,
        "duration_s": scenario.run.duration,
        "recorder_msgs_per_s": n / rec_s,
        "mcap_writer_msgs_per_s": n / raw_s,
        "recorder_over_mcap_time_ratio": rec_s / raw_s,
        # the part of it while the run goes on, beside the agents; the rest is the views, at the finish
        "recorder_during_run_over_mcap_time": statistics.median(during) / raw_s,
        # the writer alone, with the recorder's chunk size and CRCs, putting down every record of
        # the recorder's trace (raw channels and views, already encoded) against the raw payloads
        # alone: no recorder writing that trace can go below it
        "view_messages": len(held) - n,
        "mcap_writer_floor_over_mcap_time": floor_s / raw_s,
        "recorder_over_floor_time": rec_s / floor_s,
        "recorder_views_at_finish_s": statistics.median(finishing),
        "trace_mb": size / 1e6,
        "bound_at_finish_s": bound_s,
        "review_json_s": statistics.median(review_s),
        "review_final_error_m": final,
    }
