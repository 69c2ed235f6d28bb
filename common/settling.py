"""What a run did once it settled: the quantities the delay-aware bound assumes (docs/delay-bound.md).

Over the final window of a run (the last :data:`FINAL_WINDOW_S` simulated seconds): the oldest
information any agent used (D2), the fastest any agent moved (D3), the steps without a gradient
estimate (D6), and how far the leader was from the source. A sweep row carries them, so every
run can be set against :func:`common.theory.delay_bound` at the age it actually saw.
"""

from __future__ import annotations

import numpy as np

#: Simulated seconds at the end of a run over which "from some time on" is measured.
FINAL_WINDOW_S = 100.0


def final_window(positions: np.ndarray, rows: dict, source: np.ndarray, dt: float) -> dict:
    """``positions`` (N + 1, 3, 2) at each step (NaN where an agent published none), ``rows``:
    per agent, its :class:`~common.messages.StepRow` list. Ages are ``None`` where no step in
    the window formed a g; the speed is over steps where both ends are known."""
    n = positions.shape[0] - 1
    first = max(0, n - int(round(FINAL_WINDOW_S / dt)))
    ages, without = [], 0
    for agent_rows in rows.values():
        for r in agent_rows:
            if r.step < first or r.step >= n:
                continue
            if r.gx is None:
                without += 1
            elif r.age_s is not None:
                ages.append(r.age_s)
    window = positions[first:]
    speed = np.linalg.norm(np.diff(window, axis=0), axis=-1) / dt
    speed = speed[np.isfinite(speed)]
    err = np.linalg.norm(window[:, 0] - source, axis=-1)
    err = err[np.isfinite(err)]
    return {"info_age_final_s": max(ages) if ages else None,
            "speed_final_mps": float(speed.max()) if speed.size else None,
            "no_gradient_final_steps": without,
            "max_error_final_m": float(err.max()) if err.size else None,
            "final_window_s": (n - first) * dt}
