"""The tables of docs/degradation-study.md, "Beating the delay", from the study's results.

    python -m deploy.study.report deploy/sweeps/delay-compensation-results/results.json

prints them as Markdown: every number is computed here from the committed results (per-cell
medians with bootstrap 95 % intervals, divergence fractions and the comparisons by
:mod:`deploy.study.stats`), so the page can be checked against the file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from deploy.study.stats import FLAT_SINE, cells, compare

DIVERGED_WORDS = (f"fail, end beyond 10 m and farther from the source than they started, or fly a "
                  f"triangle with |sin θ12| < {FLAT_SINE:g} after the first 10 s")

COMP, GATE = "network.compensation", "network.min_sine"


def _fmt(c: dict) -> str:
    if c["median_final_error_m"] is None:
        return "–"
    m, lo, hi = c["median_final_error_m"], c["ci_low"], c["ci_high"]
    return f"{m:.3g} [{lo:.3g}, {hi:.3g}]"


def _comps(summary) -> list[str]:
    """The compensations in the results, in the order the sweep lists them."""
    return list(dict.fromkeys(r[COMP] for r in summary["results"]))


def _variants(summary):
    return [(e, g, c) for e in ("latest", "aligned") for g in sorted({r[GATE] for r in summary["results"]})
            for c in _comps(summary)]


def _comparison_rows(comp: list[dict], delays) -> list[str]:
    """Per estimator, gate and delay: how many loss cells the second level beats, loses to, or
    cannot be told from, and the largest difference each way."""
    out = []
    for e in ("latest", "aligned"):
        for g in sorted({r[GATE] for r in comp}):
            for d in delays:
                sel = [r for r in comp if (r["estimator"], r[GATE], r["delay"]) == (e, g, d) and r["difference"] is not None]
                better = [r for r in sel if r["excludes_zero"] and r["difference"] < 0]
                worse = [r for r in sel if r["excludes_zero"] and r["difference"] > 0]
                imp = min((r["difference"] for r in sel), default=0.0)
                harm = max((r["difference"] for r in sel), default=0.0)
                out.append(f"| `{e}` | {g:g} | {d:g} s | {len(better)} | {len(worse)} | {len(sel) - len(better) - len(worse)} "
                           f"| {abs(min(imp, 0.0)):.3g} | {max(harm, 0.0):.3g} |")
    return out


def report(summary: dict) -> str:
    table = cells(summary)
    by = {(c["delay"], c["loss"], c["estimator"], c[GATE], c[COMP]): c for c in table}
    delays = sorted({c["delay"] for c in table})
    losses = sorted({c["loss"] for c in table})
    ideal = summary["ideal"]["final_error_m"]
    out = [f"Runs: {len(summary['results'])}; ideal run's final error {ideal:.4f} m; cells of "
           f"{table[0]['n']} seeds. Medians (m) with bootstrap 95 % intervals.", ""]

    out += [f"**Median final error at {max(delays):g} s of delay** (m), by loss:", "",
            "| estimator | gate | compensation | " + " | ".join(f"loss {l:g}" for l in losses) + " |",
            "|---|---|---|" + "---|" * len(losses)]
    d_max = max(delays)
    for e, g, c in _variants(summary):
        out.append(f"| `{e}` | {g:g} | `{c}` | " + " | ".join(_fmt(by[(d_max, l, e, g, c)]) for l in losses) + " |")

    def count(sel, field):
        return sum(round(r[field] * r["n"]) for r in sel)

    shaped = any("initial_error_m" in r for r in summary["results"])  # else the rule of old rows
    out += ["", f"**Runs that diverge** ({DIVERGED_WORDS if shaped else 'end beyond 10 m, or fail'}), of all "
            "runs up to each delay; in brackets those whose triangle went flat:", "",
            "| estimator | gate | compensation | " + " | ".join(f"≤ {d:g} s" for d in delays) + " | never within 1 m (all) |",
            "|---|---|---|" + "---|" * (len(delays) + 1)]
    for e, g, c in _variants(summary):
        mine = [r for r in table if (r["estimator"], r[GATE], r[COMP]) == (e, g, c)]
        cols = []
        for d in delays:
            sel = [r for r in mine if r["delay"] <= d]
            cols.append(f"{count(sel, 'diverged_fraction')} ({count(sel, 'flattened_fraction')}) / {sum(r['n'] for r in sel)}")
        never = count(mine, "never_within_1m_fraction")
        out.append(f"| `{e}` | {g:g} | `{c}` | " + " | ".join(cols) + f" | {never} / {sum(r['n'] for r in mine)} |")

    def per_delay(title: str, cell) -> list[str]:
        """A table with a row per variant and a column per delay, ``cell(e, g, c, d)`` in each."""
        return (["", title, "", "| estimator | gate | compensation | " + " | ".join(f"{d:g} s" for d in delays) + " |",
                 "|---|---|---|" + "---|" * len(delays)]
                + [f"| `{e}` | {g:g} | `{c}` | " + " | ".join(cell(e, g, c, d) for d in delays) + " |"
                   for e, g, c in _variants(summary)])

    def converged(e, g, c, d):
        sel = [r for r in table if (r["estimator"], r[GATE], r[COMP], r["delay"]) == (e, g, c, d)]
        return f"{count(sel, 'converged_fraction')} / {count(sel, 'approaching_fraction')}"

    def as_often(e, g, c, d):
        hits = sum(all(by[(d, l, e, g, c)]["converged_fraction"] >= by[(d, l, e, g, o)]["converged_fraction"]
                       for o in _comps(summary)) for l in losses)
        return f"{hits} / {len(losses)}"

    def time_to_1m(e, g, c, d):
        v = by[(d, 0.0, e, g, c)]["median_time_to_1m_s"]
        return "–" if v is None else f"{v:.1f}"

    out += per_delay("**Converged / approaching** (not diverged; final error within 1 m, or not yet), of the runs "
                     "at each delay, all losses:", converged)
    out += per_delay("**Cells where a compensation converges at least as often as every other** (converged "
                     "fraction ≥ each other compensation's in the same cell), of the cells at each delay:", as_often)
    out += per_delay("**Median time to 1 m** (s, over the runs that got there; `–`: none did), no loss:", time_to_1m)

    pairs = [("none", "predict")] + ([("predict", "throttle")] if "throttle" in _comps(summary) else [])
    for n, (a, b) in enumerate(pairs):
        how = ("paired by seed; a difference counts where its 95 % interval excludes 0" if n == 0
               else "the same pairing and rule")
        out += ["", f"**`{b}` − `{a}`** ({how}):", "",
                "| estimator | gate | delay | cells better | cells worse | cells indistinguishable | largest improvement (m) | largest harm (m) |",
                "|---|---|---|---|---|---|---|---|"]
        out += _comparison_rows(compare(summary, COMP, a, b), delays)

    out += ["", "**`aligned` − `latest`** (same pairing), over all delays and losses:", "",
            "| gate | compensation | cells where `aligned` is better | worse | indistinguishable |", "|---|---|---|---|---|"]
    est = compare(summary, "estimator", "latest", "aligned")
    for g in sorted({r[GATE] for r in est}):
        for c in _comps(summary):
            sel = [r for r in est if (r[GATE], r[COMP]) == (g, c) and r["difference"] is not None]
            better = sum(r["excludes_zero"] and r["difference"] < 0 for r in sel)
            worse = sum(r["excludes_zero"] and r["difference"] > 0 for r in sel)
            out.append(f"| {g:g} | `{c}` | {better} | {worse} | {len(sel) - better - worse} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m deploy.study.report RESULTS.json", file=sys.stderr)
        return 2
    print(report(json.loads(Path(args[0]).read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
