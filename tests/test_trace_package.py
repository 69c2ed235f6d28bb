"""The trace package's layout: the public names every caller imports, its modules' import order,
and the record parsers the scanner and the summary share, against the mcap package's reader."""

import ast

from mcap.reader import make_reader

from common import keys, messages
from common.io import trace
from common.io.trace.integrity import Integrity
from common.io.trace.summary import footer_index
from deploy.catalog import load
from tests.conftest import ROOT

PACKAGE = ROOT / "common" / "io" / "trace"

#: Every public name of the single-module trace, importable from the package unchanged.
PUBLIC = {"BadChunk", "CHECKSUM_KEY", "INVALID_SUFFIX", "Integrity", "JSON_SCHEMAS", "MAGIC", "MESSAGE_ENCODING",
          "TRACE_FILE", "TRACE_FORMAT", "TraceContents", "TraceError", "TraceWriter", "host_lateness",
          "json_schema", "metadata_checksum", "read_trace", "recover", "run_metadata", "sealed", "version"}


def test_the_package_exports_every_public_name_of_the_trace_module():
    assert PUBLIC <= set(trace.__all__)  # and what was added since (Collector)
    assert all(getattr(trace, name) is not None for name in PUBLIC)
    assert callable(trace.recover) and callable(trace.read_trace)  # functions, never their modules


def _imports() -> dict[str, set[str]]:
    out = {}
    for path in PACKAGE.glob("*.py"):
        tree = ast.parse(path.read_text())
        out[path.stem] = {n.module.rsplit(".", 1)[1] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                          and n.module and n.module.startswith("common.io.trace.")}
    return out


def test_the_modules_import_each_other_without_a_cycle_and_stay_small():
    graph = _imports()
    done: set[str] = set()

    def visit(name, path):
        assert name not in path, f"import cycle: {' -> '.join([*path, name])}"
        if name not in done:
            for dep in graph[name]:
                visit(dep, [*path, name])
            done.add(name)

    for name in graph:
        visit(name, [])
    assert not graph["format"] and not graph["integrity"]  # the two every other module builds on
    for path in PACKAGE.glob("*.py"):
        assert len(path.read_text().splitlines()) < 600, path.name


def test_the_summary_parsed_from_a_written_trace_matches_the_mcap_reader(tmp_path):
    path = tmp_path / "t.mcap"
    w = trace.TraceWriter(path, "t1", load("paper-field1"), time_scale=10.0, with_views=False)
    w.add_wire(keys.control("t1"), messages.encode(messages.Control("launcher", 1, 0.0, "start", 1000.0)), 1000.0)
    for k in range(50):
        st = messages.State("0", k, k, 0.1 * k, (float(k), 0.0), 1.0, None, 1000.0 + 0.1 * k)
        w.add_wire(keys.state("t1", 0), messages.encode(st), 1000.0 + 0.1 * k, source="abc")
    w.finish()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    integrity = Integrity()
    index = footer_index(path.read_bytes(), integrity)
    assert integrity.status == "intact" and index is not None
    assert index.schemas == summary.schemas and index.channels == summary.channels
    assert index.message_count == summary.statistics.message_count == 51
    assert index.channel_counts == summary.statistics.channel_message_counts
    assert sorted(index.chunks) == sorted(c.chunk_start_offset for c in summary.chunk_indexes)
    assert set(index.metadata.values()) == {"triseek", "triseek.end"}
    assert set(index.attachments.values()) == {"scenario.toml"}
