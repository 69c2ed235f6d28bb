"""Pictures made from results (matplotlib, imported lazily, drawn off-screen)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from common import roster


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


_AGENT_COLORS = ("tab:red", "tab:blue", "tab:green")
_AGENT_NAMES = tuple(roster.name(r) + (" (leader)" if r == roster.LEADER else "") for r in roster.AGENTS)


def _contours(ax, field, lo, hi, n=200, levels=14):
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    fv = field.value(np.stack([gx, gy], -1))
    cs = ax.contour(gx, gy, fv, levels=levels, cmap="Greys", linewidths=0.6)
    ax.clabel(cs, fontsize=6, fmt="%.5g")


def plot_review(result: dict, series: dict, outdir: str | Path) -> list[Path]:
    """The pictures of ``triseek review --plots DIR``; returns the files written."""
    plt = _pyplot()
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    sc = series["scenario"]
    src = np.asarray(sc.source)
    title = f"{sc.name} — run {result['metadata'].get('run_id', '?')} ({result['metadata'].get('engine', '?')})"
    bound = result.get("bound_m")
    written = []

    # 1. trajectories over the field, formation snapshots, the bound's disc
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(14, 6.2))
    pos = series["positions"]
    ideal = series["ideal"]
    allpts = np.vstack([p for _, p in pos.values() if len(p)] + [src[None, :]])
    lo, hi = allpts.min(0) - 10, allpts.max(0) + 10
    zr = max(1.5, 1.3 * (bound or 0), 4 * (result["final_error_m"] or 0))
    for a, (l, h), name in ((ax, (lo, hi), "trajectories over the field f(x)"),
                            (zoom, (src - zr, src + zr), f"near the source (±{zr:.3g} m)")):
        _contours(a, sc.field, l, h)
        if ideal is not None:  # None: not computed (review's ideal_reason says why)
            a.plot(ideal.positions[:, 0, 0], ideal.positions[:, 0, 1], color="k", ls="--", lw=1,
                   label="leader, ideal system")
        for i, (role, (steps, p)) in enumerate(pos.items()):
            if len(p):
                a.plot(p[:, 0], p[:, 1], color=_AGENT_COLORS[i], lw=1.1, label=_AGENT_NAMES[i] + ", this run")
        # formation snapshots: the triangle at a few steps held by all three
        common = sorted(set.intersection(*(set(pos[r][0].tolist()) for r in roster.AGENTS)))
        for k in (common[:: max(1, len(common) // 6)] + common[-1:]) if common else []:
            tri = np.array([pos[r][1][np.searchsorted(pos[r][0], k)] for r in roster.AGENTS + (roster.LEADER,)])
            a.plot(tri[:, 0], tri[:, 1], color="0.35", lw=0.8)
        if bound is not None:
            a.add_patch(plt.Circle(src, bound, fill=False, color="tab:purple", ls="-.", lw=1.2,
                                   label=f"Theorem 1 bound {bound:.3g} m"))
        a.plot(*src, marker="*", color="gold", mec="k", ms=14, ls="none", label="source x*")
        a.set_xlim(l[0], h[0]); a.set_ylim(l[1], h[1]); a.set_aspect("equal")
        a.set_xlabel("x (m)"); a.set_ylabel("y (m)"); a.set_title(name)
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(title + ": trajectories and formation (grey triangles: snapshots)")
    fig.tight_layout(rect=(0, 0.06 if bound is None else 0, 1, 1))
    if bound is None:
        fig.text(0.01, 0.01, "\n".join(textwrap.wrap("No Theorem 1 bound (LMI): " + (result.get("bound_reason") or ""),
                                                     180)), fontsize=7, color="tab:purple")
    written.append(_save(fig, out / "trajectories.png", plt))

    # 2. error vs time: run, ideal, bound
    fig, ax = plt.subplots(figsize=(10, 5))
    ax.semilogy(series["t"], series["error"], color="tab:red", label="this run: ‖x0 − x*‖")
    if ideal is not None:
        ax.semilogy(ideal.t, ideal.error, color="k", ls="--", lw=1, label="ideal system, same start")
    if bound is not None:
        ax.axhline(bound, color="tab:purple", ls="-.", label=f"Theorem 1 bound (limsup) {bound:.3g} m")
    else:  # say so: a missing line must not read as a bound too large to draw
        ax.text(0.01, 0.02, "\n".join(textwrap.wrap("no Theorem 1 bound (LMI): " + (result.get("bound_reason") or "-"),
                                                     110)), transform=ax.transAxes, fontsize=7, color="tab:purple")
    for r in (1.0, 0.3):
        ax.axhline(r, color="grey", ls=":", lw=0.8)
        t = result["time_to_within_s"].get(str(r))
        if t is not None:
            ax.annotate(f"within {r} m at {t:.0f} s", (t, r), fontsize=8, xytext=(5, 5), textcoords="offset points")
    ax.set_xlabel("t (simulated s)"); ax.set_ylabel("leader's distance to the source (m)")
    if ideal is not None:
        against = (f"(ideal {result['ideal_final_error_m']:.4g} m), largest deviation from the ideal leader "
                   f"{result['max_deviation_from_ideal_m']:.3g} m")
    else:
        against = f"(ideal system {result.get('ideal_reason') or 'not computed'})"
    ax.set_title("\n".join([title] + textwrap.wrap(f"final error {_g(result['final_error_m'])} m {against}", 120)),
                 fontsize=10)
    ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8)
    fig.tight_layout()
    written.append(_save(fig, out / "error.png", plt))

    # 3. gradient-estimate error vs time
    fig, ax = plt.subplots(figsize=(10, 5))
    for i, role in enumerate(roster.AGENTS):
        if role in series["gradient"]:
            t, e, true_norm = series["gradient"][role]
            ax.semilogy(t, np.maximum(e, 1e-16), color=_AGENT_COLORS[i], lw=(2.6, 1.4, 0.8)[i], ls=("-", "--", ":")[i],
                        label=f"‖g − ∇f(x0)‖, {_AGENT_NAMES[i]}")
    if roster.LEADER in series["gradient"]:
        t, _e, true_norm = series["gradient"][roster.LEADER]
        ax.semilogy(t, true_norm, color="k", lw=0.8, ls="--", label="‖∇f(x0)‖ (for scale)")
    ax.set_xlabel("t (simulated s)"); ax.set_ylabel("gradient-estimate error")
    ax.set_title(f"{title}\nerror of the gradient estimate (eq. g) each agent used, against the true gradient at the "
                 "leader", fontsize=10)
    ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8)
    fig.tight_layout()
    written.append(_save(fig, out / "gradient_error.png", plt))

    # 4. per-link delay histograms
    delays = series["delays"]
    links = sorted(link for link, d in delays.items() if len(d))  # (a link that delivered nothing has none)
    if links:
        cols = 3
        rows = (len(links) + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(13, 2.6 * rows), squeeze=False)
        for a, link in zip(axes.flat, links):
            d = delays[link]
            st = result["links"][link]
            a.hist(d, bins=50, color="tab:blue", alpha=0.8)
            a.set_yscale("log")
            a.set_title(f"{link}: {st['delivered']} delivered, {st['lost']} lost\n"
                        f"p50 {st['delay_p50_s']:.3g} s, p99 {st['delay_p99_s']:.3g} s, max {st['delay_max_s']:.3g} s",
                        fontsize=8)
            a.set_xlabel("delay publish → receive (simulated s)", fontsize=8)
            a.set_ylabel("messages (log)", fontsize=8)
            a.tick_params(labelsize=7)
        for a in list(axes.flat)[len(links):]:
            a.axis("off")
        fig.suptitle(f"{title}: delivery delay per directed link, as the receiver saw it", fontsize=10)
        fig.tight_layout()
        written.append(_save(fig, out / "link_delays.png", plt))
    return written


def _g(value) -> str:
    return "-" if value is None else f"{value:.4g}"


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweep(summary: dict, outdir: str | Path) -> list[Path]:
    """Final error, time to 1 m and peak gradient-estimate error against delay: one line per
    loss rate (mean over seeds, the band spans min to max), one column per estimator, with the
    ideal system and the Theorem 1 bound."""
    plt = _pyplot()
    out = Path(outdir)
    res = summary["results"]
    estimators = sorted({r["estimator"] for r in res}, key=["latest", "aligned"].index)
    losses = sorted({r["loss"] for r in res})
    delays = sorted({r["delay"] for r in res})
    cmap = plt.get_cmap("viridis")
    metrics = (("final_error_m", "final error ‖x0(T) − x*‖ (m)", True),
               ("time_to_1m_s", "time to within 1 m (s)", False),
               ("peak_gradient_error", "peak ‖g − ∇f(x0)‖ of the leader", True))
    written = []
    ideal, bound = summary["ideal"], summary["bound"]
    for key, label, log in metrics:
        fig, axes = plt.subplots(1, len(estimators), figsize=(6.2 * len(estimators), 4.6), squeeze=False,
                                 sharey=True)
        for ax, est in zip(axes[0], estimators):
            for n, loss in enumerate(losses):
                mean, lo, hi, never = [], [], [], []
                for d in delays:
                    vals = [r.get(key) for r in res if r["estimator"] == est and r["loss"] == loss and r["delay"] == d]
                    ok = [v for v in vals if v is not None and np.isfinite(v)]
                    never.append(len(vals) - len(ok))
                    mean.append(np.mean(ok) if ok else np.nan)
                    lo.append(min(ok) if ok else np.nan)
                    hi.append(max(ok) if ok else np.nan)
                color = cmap(n / max(1, len(losses) - 1))
                ax.plot(delays, mean, "o-", color=color, ms=4, label=f"loss {loss:g}")
                ax.fill_between(delays, lo, hi, color=color, alpha=0.15)
                for d, m, nv in zip(delays, mean, never):
                    if nv:
                        ax.annotate(f"{nv}× never", (d, m if np.isfinite(m) else 0), fontsize=6, color=color)
            if key == "final_error_m":
                ax.axhline(ideal["final_error_m"], color="k", ls="--", lw=1, label="ideal system")
                if bound.get("bound_m") is not None:
                    ax.axhline(bound["bound_m"], color="tab:purple", ls="-.", label="Theorem 1 bound")
            elif key == "time_to_1m_s" and ideal.get("time_to_1m_s") is not None:
                ax.axhline(ideal["time_to_1m_s"], color="k", ls="--", lw=1, label="ideal system")
            if log:
                ax.set_yscale("log")
            ax.set_xlabel("delay on each agent-to-agent link (simulated s)")
            ax.set_title(f"estimator: {est}")
            ax.grid(True, which="both", alpha=0.3)
        axes[0][0].set_ylabel(label)
        axes[0][-1].legend(fontsize=7, loc="best")
        note = (f"{summary['sweep']}: {summary['runs']} runs ({summary['engine']}), {summary['duration_s']:g} s each, "
                f"jitter ±{summary['jitter_fraction']:g}×delay; lines: mean over seeds, bands: min–max")
        if bound.get("bound_m") is None:
            note += "; no Theorem 1 bound for this scenario (LMI infeasible)"
        fig.suptitle(note, fontsize=9)
        fig.tight_layout()
        written.append(_save(fig, out / f"{key.replace('_m', '').replace('_s', '')}.png", plt))
    return written


def plot_comparison(summaries: dict, path: str | Path) -> Path:
    """Sweeps of the same grid run different ways (``label -> summary``, e.g. app, TCP, UDP),
    side by side per grid cell: delivered fraction, state delay p99, the leader's peak gradient
    error and the final error against the ideal system's."""
    plt = _pyplot()
    labels = list(summaries)
    cells = sorted({(r["delay"], r["loss"]) for s in summaries.values() for r in s["results"]})
    metrics = (("delivered_fraction", "states delivered (agent links)", False),
               ("delay_p99_s", "state delay p99 (s)", True),
               ("peak_gradient_error", "peak ‖g − ∇f(x0)‖ (leader)", True),
               ("final_error_m", "final error ‖x0(T) − x*‖ (m)", False))
    fig, axes = plt.subplots(len(metrics), 1, figsize=(max(7.0, 1.3 * len(cells) * len(labels) / 2), 10.5), sharex=True)
    width = 0.8 / len(labels)
    x = np.arange(len(cells))
    for ax, (key, title, log) in zip(axes, metrics):
        for n, label in enumerate(labels):
            vals = []
            for d, l in cells:
                got = [r.get(key) for r in summaries[label]["results"] if r["delay"] == d and r["loss"] == l]
                got = [v for v in got if v is not None and np.isfinite(v)]
                vals.append(np.median(got) if got else np.nan)
            ax.bar(x + (n - (len(labels) - 1) / 2) * width, vals, width, label=label)
        if key == "final_error_m":
            ax.axhline(next(iter(summaries.values()))["ideal"]["final_error_m"], color="k", ls="--", lw=1,
                       label="ideal system")
        if log:
            ax.set_yscale("log")
        ax.set_ylabel(title, fontsize=8)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=len(labels) + 1)
    axes[-1].set_xticks(x, [f"{d:g} s\nloss {l:g}" for d, l in cells], fontsize=8)
    axes[-1].set_xlabel("delay (one way) and loss on each agent-to-agent link")
    first = next(iter(summaries.values()))
    fig.suptitle(f"{first['sweep']}: " + " vs ".join(labels) + f" ({first['duration_s']:g} s per run)", fontsize=9)
    fig.tight_layout()
    return _save(fig, Path(path), plt)


BAND_PANELS = 6
#: Panels side by side on a page of :func:`plot_sweep_bands`.
BAND_COLUMNS = 2


def plot_sweep_bands(summary: dict, outdir: str | Path, by: str | None = None) -> list[Path]:
    """From ``summary["cells"]`` (:func:`deploy.study.stats.cells`): the median final error
    against the delay with its bootstrap 95 % band (log y when the medians span more than a
    decade) over the fraction of runs that diverged, one line per level of ``by``, one panel per
    combination of the other axes -- at most :data:`BAND_PANELS` to a file
    (``final_error_bands.png``, ``final_error_bands-2.png``, ...) -- with the ideal run's final
    error of each line's scenario as a dashed reference."""
    import json

    plt = _pyplot()
    out = Path(outdir)
    table = summary["cells"]
    axes = [a for a in summary.get("axes", ["delay", "loss", "estimator"]) if a != "delay"]
    levels = {a: list(dict.fromkeys(json.dumps(c[a]) for c in table)) for a in axes}
    if by is None:
        varied = [a for a in axes if len(levels[a]) > 1]
        by = "estimator" if "estimator" in varied else (varied[0] if varied else "loss")
    elif by not in levels:
        by = {"network.estimator": "estimator"}.get(by, by)
        if by not in levels:
            raise ValueError(f"--by {by!r}: not an axis of these results (axes: {', '.join(axes)})")
    rest = [a for a in axes if a != by]
    panels = list(dict.fromkeys(json.dumps([c[a] for a in rest]) for c in table))
    delays = sorted({c["delay"] for c in table})
    # rows that record where the leader started: diverged by deploy.study.stats.diverged's rule
    shaped = any("initial_error_m" in r for r in summary.get("results", []))
    cmap = plt.get_cmap("viridis")
    written = []
    for page in range(0, len(panels), BAND_PANELS):
        chunk = panels[page:page + BAND_PANELS]
        # panels in rows of at most BAND_COLUMNS, each an error axis over a divergence axis: a
        # page as wide as a document's column
        cols = min(BAND_COLUMNS, len(chunk))
        rows_n = -(-len(chunk) // cols)
        fig, grid = plt.subplots(2 * rows_n, cols, figsize=(4.4 * cols + 0.8, 5.0 * rows_n + 0.6), squeeze=False,
                                 gridspec_kw={"height_ratios": [2.2, 1] * rows_n})
        for spare in range(len(chunk), rows_n * cols):
            grid[2 * (spare // cols)][spare % cols].set_visible(False)
            grid[2 * (spare // cols) + 1][spare % cols].set_visible(False)
        for i, panel in enumerate(chunk):
            err_ax, div_ax = grid[2 * (i // cols)][i % cols], grid[2 * (i // cols) + 1][i % cols]
            medians = []
            for n, level in enumerate(levels[by]):
                rows = {c["delay"]: c for c in table
                        if json.dumps([c[a] for a in rest]) == panel and json.dumps(c[by]) == level}
                if not rows:
                    continue
                color = (plt.get_cmap("tab10")(n) if len(levels[by]) <= 10
                         else cmap(n / max(1, len(levels[by]) - 1)))
                xs = [d for d in delays if d in rows]
                med = [_nan(rows[d]["median_final_error_m"]) for d in xs]
                medians.extend(m for m in med if np.isfinite(m))
                err_ax.plot(xs, med, "o-", color=color, ms=4, label=f"{by} {json.loads(level)}")
                err_ax.fill_between(xs, [_nan(rows[d]["ci_low"]) for d in xs], [_nan(rows[d]["ci_high"]) for d in xs],
                                    color=color, alpha=0.18)
                for ideal in {rows[d].get("ideal_final_error_m") for d in xs} - {None}:
                    err_ax.axhline(ideal, color=color, ls="--", lw=0.9, alpha=0.8)
                div_ax.plot(xs, [rows[d]["diverged_fraction"] for d in xs], "o-", color=color, ms=4)
            positive = [m for m in medians if m > 0]
            if positive and max(positive) > 10 * min(positive):
                err_ax.set_yscale("log")
            err_ax.plot([], [], "k--", lw=0.9, label="ideal system")
            values = json.loads(panel)
            err_ax.set_title(", ".join(f"{a} {v}" for a, v in zip(rest, values)) or summary["sweep"], fontsize=9)
            err_ax.grid(True, which="both", alpha=0.3)
            div_ax.set_ylim(-0.05, 1.05)
            div_ax.grid(True, alpha=0.3)
            div_ax.set_xlabel("delay on each faulty link (simulated s)")
        for r in range(rows_n):
            grid[2 * r][0].set_ylabel("median final error ‖x0(T) − x*‖ (m)")
            grid[2 * r + 1][0].set_ylabel("fraction diverged" + ("" if shaped else " (> 10 m)"))
        grid[0][0].legend(fontsize=7, loc="best")
        n = max(c["n"] for c in table)
        fig.suptitle(f"{summary['sweep']}: median over ≤ {n} seeds per cell, band: bootstrap 95 % interval of the "
                     f"median; {summary.get('duration_s', 0):g} s runs"
                     + ("\ndiverged: ended beyond 10 m and farther from x* than it started, or flew a flat triangle "
                        "(|sin θ12| < 0.05) after 10 s" if shaped else ""), fontsize=9)
        fig.tight_layout()
        suffix = "" if page == 0 else f"-{page // BAND_PANELS + 1}"
        written.append(_save(fig, out / f"final_error_bands{suffix}.png", plt))
    return written


def _nan(v) -> float:
    return float(v) if v is not None else np.nan


def plot_radio(name: str, radio, path: str | Path, sizes: list[int]) -> Path:
    """The radio model's packet error rate against distance (log x), one line per message size
    (the model's overhead added), with the SNR on a second axis (:class:`common.radio.Radio`)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    d = np.geomspace(1.0, 10_000.0, 400)
    for n in sizes:
        ax.plot(d, [radio.per_at_snr(radio.snr_db(x), n) for x in d], label=f"{n} B (+{radio.overhead_bytes} B overhead)")
    snr = ax.twinx()
    snr.plot(d, [radio.snr_db(x) for x in d], "k:", lw=1)
    snr.set_ylabel("SNR (dB, dotted)")
    ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("distance between the two robots (m)")
    ax.set_ylabel("packet error rate")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center left")
    shadow = f", shadowing sigma {radio.shadowing_db:g} dB not drawn" if radio.shadowing_db else ""
    ax.set_title(f"{name}: log-distance n = {radio.path_loss_exponent:g}, PL0 {radio.pl0_db:.1f} dB, "
                 f"{radio.tx_power_dbm:g} dBm over {radio.noise_floor_dbm:g} dBm, {radio.error_model}{shadow}", fontsize=9)
    fig.tight_layout()
    return _save(fig, Path(path), plt)
