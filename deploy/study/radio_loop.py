"""The tables and the plot of docs/radio.md, *The stretch-loss loop*, from the three committed sweeps.

    python -m deploy.study.radio_loop [--plot PNG]

prints, as Markdown, every cell of ``radio-loop`` at the radio range where runs leave the steady
state, beside the ``radio-loop-fixed`` cell of the same delay and compensation whose fixed loss is
that radio's PER at the formation's 30 m, and the counts of runs off the steady state in each
study; then every cell of ``radio-scale`` (the formation's size as the axis, the radio's range
fixed at 32 m) at a scale where runs leave theirs, beside the ``radio-loop`` cell whose range gives
the same PER at the start (32 m / scale); ``--plot`` draws the final errors of the first two
against the delay.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from common.radio import Radio, power_for_range

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"
#: The formation's side (m), its radio's range (m) and the size in bytes of a local-mode state,
#: as radio-wide has them.
SIDE_M, RANGE_M, STATE_BYTES = 30.0, 32.0, 164
#: Where radio-wide's leader is after 300 s without a fault (the studies' clean cells: 17.66 m;
#: 17.4-17.7 m with the delays), and how far from it a run has left it (m).
STEADY_M, OFF_M = 17.6, 1.0


def _results(name: str) -> list[dict]:
    return json.loads((SWEEPS / f"{name}-results" / "results.json").read_text())["results"]


def _cells(name: str, *axes: str) -> dict:
    """A committed sweep's rows by their values of ``axes`` (the seeds of a cell together)."""
    cells = defaultdict(list)
    for r in _results(name):
        cells[tuple(r[a] for a in axes)].append(r)
    return cells


def _off(rows: list, scale: float = 1.0) -> list:
    """The runs more than :data:`OFF_M` from the steady state of a formation ``scale`` times radio-wide's."""
    return [r for r in rows if abs(r["final_error_m"] - scale * STEADY_M) > OFF_M]


def _header(*columns: str) -> None:
    print("| " + " | ".join(columns) + " |")
    print("| " + " | ".join("---" for _ in columns) + " |")


def per_at_side(range_m: float, exponent: float) -> float:
    """The PER of a local-mode state at the formation's side, for a radio of that range and exponent."""
    power = power_for_range(Radio(path_loss_exponent=exponent), range_m)
    return Radio(path_loss_exponent=exponent, tx_power_dbm=power).at(SIDE_M, STATE_BYTES)["per"]


def _scale_table(radio: dict) -> None:
    """radio-scale's cells where a run leaves its steady state (the leader settles at the
    formation's circumradius, so a scaled formation's steady state is scaled too), each beside
    radio-loop's cell of the range that starts it at the same PER."""
    cells = _cells("radio-scale", "formation.scale", "network.radio.path_loss_exponent", "delay", "network.compensation")
    scales = sorted({k[0] for k, rows in cells.items() if _off(rows, k[0])})
    print()
    _header("scale", "side (m)", "n", "PER at the side", "delay (s)", "compensation", "final error (m)", "steady (m)",
            "formation error (m)", "radio-loop range (m)", "its final error (m)")
    for (scale, n, delay, comp), rows in sorted(cells.items()):
        if scale not in scales:
            continue
        rng = min({k[0] for k in radio}, key=lambda r: abs(r - RANGE_M / scale))
        same = radio.get((rng, n, delay, comp), [])
        print(f"| {scale:g} | {SIDE_M * scale:.1f} | {n:g} | {per_at_side(RANGE_M / scale, n):.3f} | {delay:g} | {comp} "
              f"| {_seeds(rows, 'final_error_m')} | {scale * STEADY_M:.1f} | {_seeds(rows, 'formation_error_final_m')} "
              f"| {rng:g} | {_seeds(same, 'final_error_m')} |")
    print(f"\nradio-scale runs more than {OFF_M:g} m from their steady state (scale x {STEADY_M:g} m): "
          f"{sum(len(_off(rows, k[0])) for k, rows in cells.items())} of {sum(len(rows) for rows in cells.values())} "
          f"(scales {scales or 'none'}).")


def _matching(fixed: dict, p: float, delay: float, comp: str) -> tuple[float, list]:
    loss = min({k[0] for k in fixed}, key=lambda q: abs(q - p))
    return loss, fixed[(loss, delay, comp)]


def _seeds(rows: list, key: str) -> str:
    return " / ".join(f"{r[key]:.1f}" for r in sorted(rows, key=lambda r: r["seed"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.study.radio_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--plot", metavar="PNG", help="draw the final errors of both studies against the delay")
    args = ap.parse_args(argv)
    radio = _cells("radio-loop", "network.radio.range_m", "network.radio.path_loss_exponent", "delay",
                   "network.compensation")
    fixed = _cells("radio-loop-fixed", "loss", "delay", "network.compensation")
    ranges = sorted({k[0] for k, rows in radio.items() if _off(rows)})
    _header("range (m)", "n", "PER at 30 m", "delay (s)", "compensation", "radio: final error (m)",
            "its formation error (m)", "fixed loss", "final error (m)", "formation error (m)")
    for (rng, n, delay, comp), rows in sorted(radio.items()):
        if rng not in ranges:
            continue
        p = per_at_side(rng, n)
        loss, fs = _matching(fixed, p, delay, comp)
        print(f"| {rng:g} | {n:g} | {p:.3f} | {delay:g} | {comp} | {_seeds(rows, 'final_error_m')} "
              f"| {_seeds(rows, 'formation_error_final_m')} | {loss:g} | {_seeds(fs, 'final_error_m')} "
              f"| {_seeds(fs, 'formation_error_final_m')} |")
    n_radio = sum(len(rows) for rows in radio.values())
    n_fixed = sum(len(rows) for rows in fixed.values())
    print(f"\nRuns more than {OFF_M:g} m from the steady state ({STEADY_M:g} m): "
          f"radio {sum(len(_off(rows)) for rows in radio.values())} of {n_radio} (ranges {ranges or 'none'}), "
          f"fixed loss {sum(len(_off(rows)) for rows in fixed.values())} of {n_fixed}.")
    _scale_table(radio)
    if args.plot:
        _plot(radio, fixed, ranges, args.plot)
        print(f"\n{args.plot}")
    return 0


def _plot(radio: dict, fixed: dict, ranges: list, path: str) -> None:
    from common.io.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True, squeeze=False)
    for ax, comp in zip(axes[0], ("none", "predict")):
        for i, n in enumerate(sorted({k[1] for k in radio})):
            for rng in ranges:
                keys = sorted(k for k in radio if k[0] == rng and k[1] == n and k[3] == comp)
                delays = [k[2] for k in keys]
                ax.plot(delays, [max(r["final_error_m"] for r in radio[k]) for k in keys], "o-", color=f"C{i}",
                        label=f"radio: range {rng:g} m, n = {n:g} (worst seed)")
                p = per_at_side(rng, n)
                ax.plot(delays, [max(r["final_error_m"] for r in _matching(fixed, p, d, comp)[1]) for d in delays],
                        "s--", color=f"C{i}", alpha=0.6, label=f"fixed loss {p:.2f} (worst seed)")
        ax.set_title(f"compensation: {comp}")
        ax.set_xlabel("delay on each agent link (simulated s)")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("final error ‖x0(T) − x*‖ (m)")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle("radio-wide (30 m formation), 300 s: a radio at its range against the same loss fixed", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
