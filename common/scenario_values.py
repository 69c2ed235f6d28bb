"""The values a scenario may hold: the limits that keep every computation of a run finite and
fast, typed reading of TOML tables that names the file and the key (:class:`_Reader`), the name
rule, and the field's source (:func:`find_source`).

Part of :mod:`common.scenario`, which re-exports what is public here.
"""

from __future__ import annotations

import math
import re

import numpy as np

from common.field import GaussianField
from common.scenario_toml import ScenarioError, _short

#: |sin| of the angle between two vectors below which they count as parallel / collinear.
PARALLEL_SINE = 1e-6
#: How far (m) a declared source may be from the maximum that Newton's method polishes it to.
SOURCE_TOLERANCE_M = 1e-6

#: A scenario's name: it names run folders (``runs/<name>-<time>-<pid>``) and Zenoh key chunks, so
#: one rule, checked at load time: 1 to 64 ASCII letters, digits, ``_``, ``.`` or ``-``, the first
#: not ``.`` (no hidden folder, no ``..``) nor ``-`` (a folder name that reads as an option).
NAME_MAX = 64
NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,%d}" % (NAME_MAX - 1))
#: Terms of a field: finding the source polishes from every centre (work quadratic in the terms)
#: and the field constants of ``triseek bound`` sample every term against every other. The
#: paper's fields have 1 and 3.
MAX_TERMS = 16
#: Steps of a run (``duration / dt``): the work of every agent and of the in-process world.
MAX_STEPS = 1_000_000
#: Simulated (and, on the wall clock, wall) seconds of a run: trace times are signed 64-bit
#: nanoseconds (at most 9.2e9 s), and so are fault times.
MAX_DURATION_S = 1e9
#: Shortest control period: trace stamps are nanoseconds, and ``staleness / dt`` must stay a
#: countable number of steps.
MIN_DT_S = 1e-6
#: ``[run] time_scale``, simulated seconds per wall second.
TIME_SCALE_RANGE = (1e-3, 1e3)
#: Largest coordinate (m) of a centre, source, position or formation vector, and shortest
#: formation side and initial distance between agents: squares and products of distances stay far
#: inside float range, and the formation is resolved to 1e-6 of its size at every position.
MAX_COORDINATE_M = 1e7
MIN_LENGTH_M = 1e-3
#: Eigenvalues of a term's ``q`` (1/m^2): Gaussian half-widths from 0.1 mm to 1e8 m.
Q_EIGENVALUE_RANGE = (1e-16, 1e8)
#: Amplitudes (signal units): the field, its derivatives and the gradient estimate (a difference
#: of values over the formation's size) stay normal floats (subnormal arithmetic is ~100x slower:
#: the field constants of an amplitude of 1e-300 took seconds per term) and finite.
AMPLITUDE_RANGE = (1e-100, 1e100)
#: Largest noise std (signal units), for the same reason.
MAX_SIGNAL = 1e100
#: One step of size ``dt`` multiplies a mode decaying like :math:`e^{-\lambda t}` by
#: :math:`1 - \lambda dt` (forward Euler, the agents' step, :func:`common.ideal.euler`) or by
#: :math:`1 - z + z^2/2 - z^3/6 + z^4/24` with :math:`z = \lambda dt` (classic RK4, ``triseek ideal
#: --batch``). Euler's factor is in [0, 1) for :math:`z \le 1`, negative beyond (the mode
#: overshoots) and at most -1 from 2 on (it diverges); RK4's is positive for every z and below 1
#: up to :math:`z = 2.7853` (the real root of :math:`z^3 - 4 z^2 + 12 z - 24`).
RK4_REAL_STABILITY = 2.785293563405282
#: TOML integers are 64-bit (tomllib reads any length; beyond this range a file is not TOML).
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def check_name(r: "_Reader", data: dict) -> str:
    """``data["name"]`` if it follows :data:`NAME` (the one rule for names of runs and Zenoh keys)."""
    name = r.string(data, "name")
    if not NAME.fullmatch(name):
        r.fail("name", f"expected 1 to {NAME_MAX} ASCII letters, digits, '_', '.' or '-', not starting with '.' or "
                       f"'-' (it names run folders and Zenoh keys), got {_short(name)}")
    return name


def find_source(gfield: GaussianField) -> np.ndarray | None:
    """Highest strict local maximum reached by Newton polishing from every term's centre."""
    best, best_value = None, -math.inf
    for c in gfield.centers:
        x = _polish_maximum(gfield, c)
        if x is not None and gfield.value(x) > best_value:
            best, best_value = x, float(gfield.value(x))
    return best


def _polish_maximum(gfield: GaussianField, start: np.ndarray, iterations: int = 200) -> np.ndarray | None:
    """Damped Newton ascent from ``start``; the maximiser if it is strict, else ``None``.

    Newton steps where the Hessian is negative definite, gradient steps elsewhere, halved until
    ``f`` increases. Written out (not scipy) so that loading a scenario stays light: every agent
    process loads one at start-up.
    """
    x = np.array(start, dtype=float)
    fx = float(gfield.value(x))
    for _ in range(iterations):
        g, h = gfield.gradient(x), gfield.hessian(x)
        eig = np.linalg.eigvalsh(h)
        if eig[-1] < 0:
            step = -np.linalg.solve(h, g)
        else:
            step = g / max(abs(eig[0]), np.linalg.norm(g), 1e-300)
        for _ in range(60):
            trial = x + step
            ft = float(gfield.value(trial))
            if ft >= fx:
                break
            step = step / 2
        else:
            break
        converged = np.linalg.norm(trial - x) <= 1e-13 * max(1.0, np.linalg.norm(x))
        x, fx = trial, ft
        if converged:
            break
    if np.linalg.eigvalsh(gfield.hessian(x))[-1] >= 0:
        return None
    return x


class _Reader:
    """Typed access to TOML tables that raises :class:`ScenarioError` naming file and key."""

    def __init__(self, path):
        self.path = path

    def fail(self, key: str, message: str):
        raise ScenarioError(self.path, key, message)

    def keys(self, table: dict, where: str, required: set[str], optional: set[str] = frozenset()) -> None:
        prefix = f"{where}." if where else ""
        for k in table:
            if k not in required | optional:
                allowed = ", ".join(sorted(required | optional))
                self.fail(f"{prefix}{k}", f"unknown key (expected one of: {allowed})")
        for k in sorted(required):
            if k not in table:
                self.fail(f"{prefix}{k}", "missing required key")

    def table(self, data: dict, key: str, name: str | None = None) -> dict:
        v = data[key]
        if not isinstance(v, dict):
            self.fail(name or key, f"expected a table [{name or key}], got {type(v).__name__}")
        return v

    def string(self, data: dict, key: str) -> str:
        v = data[key]
        if not isinstance(v, str) or not v:
            self.fail(key, f"expected a non-empty string, got {_short(v)}")
        return v

    def number(self, data: dict, key: str, where: str) -> float:
        v = data[key]
        if isinstance(v, int) and not isinstance(v, bool) and not _INT64_MIN <= v <= _INT64_MAX:
            self.fail(f"{where}.{key}", f"expected a finite number, got an integer beyond TOML's 64-bit range ({_short(v)})")
        if not _is_finite_number(v):
            self.fail(f"{where}.{key}", f"expected a finite number, got {_short(v)}")
        return float(v)

    def bounded(self, data: dict, key: str, where: str, low: float, high: float, unit: str) -> float:
        """``data[key]``, a number in ``[low, high]``."""
        v = self.number(data, key, where)
        if not low <= v <= high:
            self.fail(f"{where}.{key}", f"expected a number >= {low:g} and <= {high:g} ({unit}), got {v:g}")
        return v

    def choice(self, data: dict, key: str, where: str, allowed: tuple[str, ...]) -> str:
        """``data[key]``, one of ``allowed`` (the first when absent)."""
        v = data.get(key, allowed[0])
        if not isinstance(v, str) or v not in allowed:
            self.fail(f"{where}.{key}", f"expected one of {', '.join(map(repr, allowed))}, got {_short(v)}")
        return v

    def positive(self, data: dict, key: str, where: str) -> float:
        v = self.number(data, key, where)
        if not v > 0:
            self.fail(f"{where}.{key}", f"expected a positive number, got {v!r}")
        return v

    def integer(self, data: dict, key: str, where: str, minimum: int, maximum: int = _INT64_MAX) -> int:
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, int) or not minimum <= v <= maximum:
            self.fail(f"{where}.{key}", f"expected an integer in [{minimum}, {maximum}], got {_short(v)}")
        return v

    def vector(self, data: dict, key: str, where: str) -> np.ndarray:
        """``[x, y]`` in metres, each within :data:`MAX_COORDINATE_M`."""
        v = data[key]
        if not (isinstance(v, list) and len(v) == 2 and all(_is_finite_number(e) for e in v)):
            self.fail(f"{where}.{key}", f"expected [x, y], two finite numbers in metres, got {_short(v)}")
        if not all(abs(e) <= MAX_COORDINATE_M for e in v):
            self.fail(f"{where}.{key}", f"expected coordinates within +-{MAX_COORDINATE_M:g} m, got {_short(v)}")
        return np.array(v, dtype=float)

    def matrix(self, data: dict, key: str, where: str) -> np.ndarray:
        v = data[key]
        ok = isinstance(v, list) and len(v) == 2 and all(
            isinstance(row, list) and len(row) == 2 and all(_is_finite_number(e) for e in row) for row in v
        )
        if not ok:
            self.fail(f"{where}.{key}", f"expected a 2x2 matrix [[a, b], [c, d]] of finite numbers, got {_short(v)}")
        return np.array(v, dtype=float)


def _is_finite_number(v) -> bool:
    """A TOML number: not a bool, a 64-bit integer or a finite float."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if isinstance(v, int):
        return _INT64_MIN <= v <= _INT64_MAX  # and math.isfinite(10**400) would raise OverflowError
    return math.isfinite(v)
