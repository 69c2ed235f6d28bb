"""The shape of the code: layers, no import cycle, one home for time, link faults, process faults
and the verdict, modules of one size. Read from the source (``ast``), nothing imported."""

from __future__ import annotations

import ast
import functools
import re
import sys

from tests.conftest import PACKAGES, ROOT

#: Each layer imports only from its own and the ones below it.
LAYERS = (("common",), ("common.io",), ("agents", "field_service"), ("deploy",))
#: The one import up a layer: time is the clock module's, and a scenario's check of how long a
#: wall run lasts asks it (common/io/clock.py imports nothing of triseek's).
UPWARD_ALLOWED = {("common.scenario", "common.io.clock")}
MAX_LINES = 600


@functools.cache
def _modules() -> dict[str, tuple]:
    """Each module's name -> (path, tree), parsed once per process (when a test first asks,
    not at collection: every xdist worker collects this file)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            out[name] = (path, ast.parse(path.read_text(), str(path)))
    return out


def _imports(tree: ast.Module) -> set[str]:
    """Every triseek module a module imports, at import time or inside a function."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in _modules())
    return {m for m in out if m in _modules()}


def test_each_layer_imports_only_from_the_ones_below():
    def layer(m):  # the longest prefix that names a layer
        return max(((i, len(p)) for i, ps in enumerate(LAYERS) for p in ps if m == p or m.startswith(p + ".")),
                   key=lambda t: t[1])[0]

    upward = sorted((m, d) for m, (_, tree) in _modules().items() for d in _imports(tree)
                    if layer(d) > layer(m) and (m, d) not in UPWARD_ALLOWED)
    assert not upward, upward


def test_no_import_cycle():
    graph = {m: _imports(tree) - {m} for m, (_, tree) in _modules().items()}
    index, low, stack, on, cycles = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            # a package importing its own submodules (re-exports) is no cycle of concerns
            if len(comp) > 1 and not all(c.startswith(min(comp, key=len) + ".") or c == min(comp, key=len)
                                         for c in comp):
                cycles.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_no_module_over_600_lines_and_deploy_holds_packages():
    long = {m: n for m, (p, _) in _modules().items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long
    top = sorted(p.name for p in (ROOT / "deploy").glob("*.py"))
    assert len(top) <= 3, top


@functools.cache
def _code_lines(module_path, tree) -> list[tuple[int, str]]:
    """A module's lines without comments and docstrings: what it computes, not what it says."""
    doc = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body \
                and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
            doc.update(range(node.body[0].lineno, node.body[0].end_lineno + 1))
    return [(i, line.split("#", 1)[0]) for i, line in enumerate(module_path.read_text().splitlines(), 1)
            if i not in doc]


def _where(pattern: str) -> set[str]:
    rx = re.compile(pattern)
    return {m for m, (p, tree) in _modules().items() if any(rx.search(line) for _, line in _code_lines(p, tree))}


def test_one_home_for_time_link_faults_process_faults_and_the_verdict():
    # time_scale arithmetic: the clock alone
    assert _where(r"time_scale\s*[*/]|[*/]\s*[\w.()]*time_scale\b") <= {"common.io.clock"}
    # a link fault's decision is taken in the two planes only
    assert _where(r"\.decide\(") == {"common.io.netem", "deploy.netem.emulator"}
    # process faults are scheduled in one module; the worlds carry out its events
    assert _where(r"ProcessSchedule\(") - {"common.process_faults"} <= {
        "agents.inproc", "common.io.netem", "deploy.run.coordinator", "deploy.run.supervisor",
        "agents.drive.lockstep", "common.io.judge", "deploy.run.launcher"}
    assert _where(r"def \w*schedul\w*\(.*(faults|plan)") <= {"common.process_faults", "deploy.run.supervisor"}
    # a run is found degraded by the judge alone (a process's own end, ok or failed, is its report)
    assert _where(r"""=\s*["']degraded\b|["']degraded:""") <= {"common.io.judge"}


def test_no_dated_measurement_in_a_code_comment():
    dated = re.compile(r"#.*\b20\d\d-[01]\d-[0-3]\d\b")
    found = [f"{p.relative_to(ROOT)}:{i}" for p, _ in _modules().values()
             for i, line in enumerate(p.read_text().splitlines(), 1) if dated.search(line)]
    assert not found, found


def test_the_readmes_layout_names_every_module():
    text = (ROOT / "README.md").read_text()
    layout = text[text.index("## Layout"):text.index("## Read on")]
    named = set(re.findall(r"`([\w/]+\.py)`", layout))
    missing = sorted(str(p.relative_to(ROOT)) for p, _ in _modules().values()
                     if p.name != "__init__.py" or p.parent.name == "cli"
                     if p.name not in named and str(p.relative_to(ROOT)) not in named)
    assert not missing, missing
