"""Pictures made from results (matplotlib, imported lazily, drawn off-screen)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_ideal(scenario, run, steady_state_error: float, path: str | Path) -> None:
    """Trajectories over the field's contours (with a zoom on the source) and error vs time."""
    plt = _pyplot()
    fig, (ax, zoom, err) = plt.subplots(1, 3, figsize=(16, 5.2), gridspec_kw={"width_ratios": [1.1, 1, 1.2]})
    pos, src = run.positions, scenario.source
    colors = ("tab:red", "tab:blue", "tab:green")
    lo = np.minimum(pos.reshape(-1, 2).min(0), src) - 10
    hi = np.maximum(pos.reshape(-1, 2).max(0), src) + 10
    for a, (l, h), title in ((ax, (lo, hi), "trajectories over f(x)"), (zoom, (src - 1.5, src + 1.5), "near the source (±1.5 m)")):
        gx, gy = np.meshgrid(np.linspace(l[0], h[0], 200), np.linspace(l[1], h[1], 200))
        fv = scenario.field.value(np.stack([gx, gy], -1))
        cs = a.contour(gx, gy, fv, levels=14, cmap="Greys", linewidths=0.7)
        a.clabel(cs, fontsize=6, fmt="%.7g")
        for i in range(3):
            a.plot(pos[:, i, 0], pos[:, i, 1], color=colors[i], lw=1.2, label=f"agent {i}" + (" (leader)" if i == 0 else ""))
        tri = np.vstack([pos[-1], pos[-1][:1]])
        a.plot(tri[:, 0], tri[:, 1], "k-", lw=1.0)
        a.plot(*src, marker="*", color="gold", mec="k", ms=14, ls="none", label="source x*")
        a.set_xlim(l[0], h[0]); a.set_ylim(l[1], h[1])
        a.set_aspect("equal"); a.set_title(title); a.set_xlabel("x (m)"); a.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=8)
    zoom.plot(pos[0, :, 0], pos[0, :, 1], "ko", ms=3)
    err.semilogy(run.t, run.error, color="tab:red", label="ideal ‖x0 − x*‖")
    err.axhline(steady_state_error, color="k", ls="--", lw=1, label=f"steady state {steady_state_error:.4f} m")
    for r, t in run.time_to_within.items():
        if t is not None:
            err.axvline(t, color="grey", ls=":", lw=1)
            err.annotate(f"within {r} m\nat {t:.0f} s", (t, r), fontsize=8, xytext=(5, 5), textcoords="offset points")
    err.set_xlabel("t (s)"); err.set_ylabel("leader error (m)"); err.set_title("convergence of the ideal closed loop")
    err.grid(True, which="both", alpha=0.3); err.legend(fontsize=8)
    fig.suptitle(f"{scenario.name}: ideal continuous-time system (eqs. xiDot, vi, g)")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
