"""``triseek bench sweep``: the degradation sweep's speed, in-process with 2 jobs against 1, and
with the Zenoh engine."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from deploy.bench.core import sized
from deploy.catalog import SWEEPS_DIR


def run_sweeps(size: str = "full", zenoh: bool = True) -> dict:
    """The issue's sweep targets: the shipped delay-loss sweep cut to a 5 x 5 grid x 3 seeds
    (one estimator, ``latest``) in-process with 2 jobs, and a 3 x 3 x 1 grid with the Zenoh
    engine; baseline: the same in-process grid with 1 job."""
    from deploy.study.sweep import load_sweep, run_sweep

    shipped = load_sweep(SWEEPS_DIR / "delay-loss.toml")
    grid = dataclasses.replace(shipped, estimators=("latest",))
    if size != "full":
        grid = dataclasses.replace(grid, delays=grid.delays[:2], losses=grid.losses[:2], seeds=grid.seeds[:1],
                                   duration=sized(size, grid.duration, 100.0, 20.0))
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        two = run_sweep(grid, "inproc", jobs=2, out=tmp / "inproc2", plots=False)
        one = run_sweep(grid, "inproc", jobs=1, out=tmp / "inproc1", plots=False)
        out["inproc"] = {"runs": two["runs"], "duration_s": grid.duration, "wall_s_2_jobs": two["wall_s"],
                         "wall_s_1_job": one["wall_s"], "speedup_2_jobs": one["wall_s"] / two["wall_s"],
                         "simulated_s_per_wall_s_2_jobs": two["simulated_s_per_wall_s"],
                         "simulated_s_per_wall_s_per_run_1_job": grid.duration / (one["wall_s"] / one["runs"])}
        if zenoh:
            # on the base scenario's clock: lockstep
            z = dataclasses.replace(grid, delays=(0.0, 5.0, 20.0), losses=(0.0, 0.5, 0.9), seeds=grid.seeds[:1])
            z = dataclasses.replace(z, **sized(size, {}, {"delays": (0.0, 5.0), "losses": (0.0,), "duration": 50.0},
                                               {"delays": (5.0,), "losses": (0.0,), "duration": 20.0}))
            zr = run_sweep(z, "zenoh", jobs=1, out=tmp / "zenoh", plots=False)
            out["zenoh"] = {"runs": zr["runs"], "duration_s": z.duration, "clock": zr["clock"],
                            "wall_s": zr["wall_s"],
                            "deadline_misses": [r["deadline_misses"] for r in zr["results"]],
                            "final_error_m": [r["final_error_m"] for r in zr["results"]]}
    return out
