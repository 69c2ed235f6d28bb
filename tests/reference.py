"""Rows computed now against the rows committed with a study.

Within one machine a run is reproduced bit for bit (a lockstep run against the in-process one,
one seed twice: those tests compare with ``==``). A committed row may come from another CPU,
whose ``exp`` differs in the last bit (numpy's AVX-512 kernels, glibc's FMA variant), and a run
under faults carries that into its final error: re-run on an AVX2-only AMD EPYC, the delay-loss
sweep matched its committed final errors to 1e-9 in 61 of 150 rows, and differed by up to 280x
in one at 20 s of delay. What does not depend on the arithmetic -- the network's behaviour, drawn
from the run's seed: status, deadline misses, steps without a gradient in an ungated run -- is
the same in every row (150 of 150 there).

So against a committed study: the columns that are not floats exactly, always; the floats bit
for bit where the arithmetic is the same (the results' ``arithmetic`` fingerprint), to
:data:`ULPS` units in the last place where it is likely the same (results written before the
fingerprint existed, whose fault-free row is reproduced bit for bit); elsewhere only a
fault-free row's floats, to :data:`REL` or :data:`ABS`.
"""

import math

from deploy.study.sweep import arithmetic

#: relative agreement of a fault-free row's float across arithmetics
REL = 1e-9
#: absolute agreement, for floats near zero (a settled formation error of 1e-9 m)
ABS = 1e-9
#: units in the last place a faulted row's float may differ by where the arithmetic is likely,
#: not known, to be the one that wrote it (:func:`faulted_floats`)
ULPS = 4
#: never compared: the host's time
SKIP = ("wall_s",)


def _is_float(v) -> bool:
    return isinstance(v, float)


def _close(a, b, ulps: bool = False) -> bool:
    """``a`` (now) agrees with ``b`` (committed): to REL/ABS, or with ``ulps`` to :data:`ULPS`
    units in the last place; infinities and NaN only with themselves."""
    if not (isinstance(a, (int, float)) and not isinstance(a, bool)):
        return False
    if not (math.isfinite(a) and math.isfinite(b)):
        return a == b or (math.isnan(a) and math.isnan(b))
    if ulps:
        return abs(a - b) <= ULPS * math.ulp(max(abs(a), abs(b)))
    return math.isclose(a, b, rel_tol=REL, abs_tol=ABS)


def faulted_floats(doc: dict, fault_free_now: dict, fault_free_ref: dict) -> str:
    """How a faulted row's floats are compared with ``doc`` (a sweep's results.json): ``"exact"``
    where this machine computes as the one that wrote it (the results' ``arithmetic``
    fingerprint); ``"ulps"`` (within :data:`ULPS` units in the last place) where that is only
    likely -- results written before the fingerprint, whose fault-free row is reproduced bit
    for bit: an AVX-512 EPYC of this kind did so and still differed in the last bit in one
    faulted row of 150 (40.68215947404094 m against 40.68215947404093); ``"skip"`` otherwise.
    A fault-free row's floats: exactly where this says ``"exact"``, else :func:`differing`'s
    ``"close"``."""
    fingerprint = (doc.get("arithmetic") or {}).get("fingerprint")
    if fingerprint is not None:
        return "exact" if fingerprint == arithmetic()["fingerprint"] else "skip"
    return "ulps" if not differing(fault_free_now, fault_free_ref, floats="exact") else "skip"


def differing(row: dict, ref: dict, floats: str = "exact") -> dict:
    """The committed columns where ``row`` disagrees with ``ref``: key -> (now, committed).

    ``floats``: ``"exact"`` (bit for bit), ``"ulps"`` (within :data:`ULPS` units in the last
    place), ``"close"`` (to REL/ABS) or ``"skip"``; every other column is compared exactly."""
    out = {}
    for k, v in ref.items():
        if k in SKIP:
            continue
        now = row.get(k, "missing")
        if (_is_float(v) or _is_float(now)) and floats != "exact":
            ok = floats == "skip" or _close(now, v, ulps=floats == "ulps")
        else:
            ok = now == v
        if not ok:
            out[k] = (now, v)
    return out
