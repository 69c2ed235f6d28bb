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

from deploy.study.stats import cells, compare

COMP, GATE = "network.compensation", "network.min_sine"


def _fmt(c: dict) -> str:
    if c["median_final_error_m"] is None:
        return "–"
    m, lo, hi = c["median_final_error_m"], c["ci_low"], c["ci_high"]
    return f"{m:.3g} [{lo:.3g}, {hi:.3g}]"


def _variants(summary):
    return [(e, g, c) for e in ("latest", "aligned") for g in sorted({r[GATE] for r in summary["results"]})
            for c in ("none", "predict")]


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

    out += ["", "**Runs that diverge** (end beyond 10 m, or fail), of all runs up to each delay:", "",
            "| estimator | gate | compensation | " + " | ".join(f"≤ {d:g} s" for d in delays) + " | never within 1 m (all) |",
            "|---|---|---|" + "---|" * (len(delays) + 1)]
    for e, g, c in _variants(summary):
        mine = [r for r in table if (r["estimator"], r[GATE], r[COMP]) == (e, g, c)]
        cols = []
        for d in delays:
            sel = [r for r in mine if r["delay"] <= d]
            div = sum(round(r["diverged_fraction"] * r["n"]) for r in sel)
            cols.append(f"{div} / {sum(r['n'] for r in sel)}")
        never = sum(round(r["never_within_1m_fraction"] * r["n"]) for r in mine)
        out.append(f"| `{e}` | {g:g} | `{c}` | " + " | ".join(cols) + f" | {never} / {sum(r['n'] for r in mine)} |")

    out += ["", f"**Median final error at {d_max:g} s within 0.05 m of the ideal run's**, of {len(losses)} loss cells:", ""]
    for e, g, c in _variants(summary):
        ok = [l for l in losses if by[(d_max, l, e, g, c)]["median_final_error_m"] is not None
              and abs(by[(d_max, l, e, g, c)]["median_final_error_m"] - ideal) <= 0.05]
        out.append(f"- `{e}`, gate {g:g}, `{c}`: {len(ok)} of {len(losses)} (losses {', '.join(f'{l:g}' for l in ok) or 'none'})")

    out += ["", "**`predict` − `none`** (paired by seed; a difference counts where its 95 % interval excludes 0):", "",
            "| estimator | gate | delay | cells better | cells worse | cells indistinguishable | largest improvement (m) | largest harm (m) |",
            "|---|---|---|---|---|---|---|---|"]
    comp = compare(summary, COMP, "none", "predict")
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

    out += ["", "**`aligned` − `latest`** (same pairing), over all delays and losses:", "",
            "| gate | compensation | cells where `aligned` is better | worse | indistinguishable |", "|---|---|---|---|---|"]
    est = compare(summary, "estimator", "latest", "aligned")
    for g in sorted({r[GATE] for r in est}):
        for c in ("none", "predict"):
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
