"""Theorem 1's bound (``triseek bound``'s report) and the ideal run, kept on disk by what they
are computed from.

Both are pure functions of a scenario's field, source, formation and gains (the ideal run also
of the initial positions and its horizon) and of the code and libraries that compute them. A
run's launcher, every review of its trace and every point of a sweep need them, and computing
them costs a process SciPy's and cvxpy's imports and a solve: more than the rest of a short
run's launcher does. An entry is named by the SHA-256 of those inputs, of the source of
``common``'s modules and of the libraries' versions, so an edited module or an upgraded library
is a miss, never a stale answer; an entry that does not read back whole, or was made for other
inputs, is computed again and written anew.

Where: ``$TRISEEK_CACHE`` (``off``: nothing is kept), else ``$XDG_CACHE_HOME/triseek`` or
``~/.cache/triseek``. A folder that is a link, not a directory, another user's or writable by
anyone else is not used: a verdict would rest on what someone else wrote.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import stat
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

#: A folder for the entries, or ``off``.
CACHE_ENV = "TRISEEK_CACHE"
#: The libraries whose results the entries hold.
_LIBRARIES = ("numpy", "scipy", "cvxpy", "clarabel")


def cache_dir() -> Path | None:
    """The folder the entries are kept in, made private when missing; ``None``: not kept."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen == "off":
        return None
    if chosen:
        path = Path(chosen)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(base) / "triseek"
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid() or st.st_mode & 0o022:
        return None
    return path


#: The theory's modules: every entry is for their source as it is.
THEORY = Path(__file__).resolve().parents[1]


@functools.cache
def code_digest(folder: Path = THEORY) -> str:
    """The SHA-256 of the source of the modules in ``folder`` and of the libraries' versions."""
    h = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    versions = _installed(_LIBRARIES)
    for lib in _LIBRARIES:
        h.update(f"{lib}={versions.get(lib, 'none')}\0".encode())
    return h.hexdigest()


def _installed(names) -> dict[str, str]:
    """The version of each of ``names`` that is installed, from the first
    ``<name>-<version>.dist-info`` folder on ``sys.path`` (the folders ``importlib.metadata``
    reads, each listed once instead of searched per name)."""
    found: dict[str, str] = {}
    for entry in sys.path:
        try:
            listed = os.listdir(entry or ".")
        except OSError:
            continue
        for name in listed:
            lib, _, rest = name.partition("-")
            lib = lib.lower().replace("_", "-")
            if rest.endswith(".dist-info") and lib in names and lib not in found:
                found[lib] = rest[:-len(".dist-info")]
    return found


def _key(kind: str, scenario, options: dict | None = None, **more) -> str:
    """The entry's inputs, as canonical JSON (``repr`` keeps every float exact); ``options``: the
    computation's own arguments, by name."""
    doc = {
        "kind": kind,
        "code": code_digest(),
        "terms": [[repr(float(t.amplitude)), [repr(float(c)) for c in t.center],
                   [[repr(float(v)) for v in row] for row in t.q]] for t in scenario.field.terms],
        "source": [repr(float(v)) for v in np.asarray(scenario.source).ravel()],
        "formation": [repr(float(v)) for v in np.asarray(scenario.formation).ravel()],
        "gains": [repr(float(scenario.gains.k0)), repr(float(scenario.gains.k1)), repr(float(scenario.gains.k2))],
        **{k: [repr(float(v)) for v in np.asarray(v, float).ravel()] for k, v in more.items()},
        **({"options": {k: repr(v) for k, v in options.items()}} if options else {}),
    }
    return json.dumps(doc, sort_keys=True)


def _entry(folder: Path, key: str, suffix: str) -> Path:
    return folder / f"{hashlib.sha256(key.encode()).hexdigest()}{suffix}"


def _write(path: Path, write) -> None:
    """``write(file)`` into a private temporary file, then renamed to ``path`` (whole or not at all)."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=path.suffix)
    except OSError:
        return
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except OSError:  # a full disk, a folder gone: the value is still returned, only not kept
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _json_entry(kind: str, scenario, compute, options: dict | None = None):
    """``compute()``, a JSON value, from the cache when it holds it under ``kind``, the
    scenario's inputs and ``options``; as it reads back either way (lists, not tuples)."""
    folder = cache_dir()
    key = _key(kind, scenario, options) if folder is not None else None
    if key is not None:
        try:
            entry = json.loads(_entry(folder, key, ".json").read_text())
            if entry["key"] == key:
                return entry["value"]
        except (OSError, ValueError, KeyError, TypeError):
            pass
    value = json.loads(json.dumps(compute()))
    if key is not None:
        _write(_entry(folder, key, ".json"), lambda f: f.write(json.dumps({"key": key, "value": value}).encode()))
    return value


def bound_of(scenario) -> dict:
    """:func:`common.theory.bound_of`, from the cache when it holds it."""
    def compute():
        from common.theory import bound_of

        return bound_of(scenario)

    return _json_entry("bound_of", scenario, compute)


def bound_report(scenario, lam: float | None = 0.01, best_lambda: bool = False, disc_radius: float | None = None,
                 gh: float | None = None) -> dict:
    """:func:`common.theory.bound_report` (``triseek bound``'s), from the cache when it holds it."""
    options = {"lam": None if lam is None or best_lambda else float(lam), "best_lambda": bool(best_lambda),
               "disc_radius": None if disc_radius is None else float(disc_radius), "gh": None if gh is None else float(gh)}

    def compute():
        from common.theory import bound_report

        return bound_report(scenario, **options)

    return _json_entry("bound_report", scenario, compute, options)


def ideal_run(scenario, horizon: float):
    """:func:`common.ideal.ideal_run`, from the cache when it holds it (only a computed run is
    kept: a refusal may be the host's, the integration's wall-time limit)."""
    from common.ideal import IdealRun

    folder = cache_dir()
    key = _key("ideal_run", scenario, initial=scenario.initial, horizon=[horizon]) if folder is not None else None
    if key is not None:
        try:
            with np.load(_entry(folder, key, ".npz"), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta["key"] == key:
                    t, positions, error = z["t"], z["positions"], z["error"]
                    if t.ndim == 1 and positions.shape == (len(t), 3, 2) and error.shape == t.shape:
                        return IdealRun(t=t, positions=positions, error=error,
                                        time_to_within={float(r): w for r, w in meta["time_to_within"]},
                                        min_abs_det_R=meta["min_abs_det_R"], corollary1_holds=meta["corollary1_holds"],
                                        solve_s=meta["solve_s"], n_rhs=meta["n_rhs"]), None
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile):  # torn, or not ours
            pass
    from common.ideal import ideal_run as compute

    run, reason = compute(scenario, horizon)
    if key is not None and run is not None:
        meta = {"key": key, "time_to_within": sorted(run.time_to_within.items()), "min_abs_det_R": run.min_abs_det_R,
                "corollary1_holds": run.corollary1_holds, "solve_s": run.solve_s, "n_rhs": run.n_rhs}
        _write(_entry(folder, key, ".npz"), lambda f: np.savez(f, t=run.t, positions=run.positions, error=run.error,
                                                               meta=np.array(json.dumps(meta))))
    return run, reason
