"""What a run did once it settled: the quantities the delay-aware bound assumes (docs/delay-bound.md).

Over the final window of a run (the last :data:`FINAL_WINDOW_S` simulated seconds): the oldest
information any agent's g was formed from (D2), the fastest any agent moved and the largest
formation error (D3), the steps without a gradient estimate or without a measurement (D6), and
the leader's largest distance from the source. A sweep row carries them, so every run can be
set against :func:`common.delay_bound.delay_bound` at the age it actually saw. And over the
whole run (:func:`run_shape`), what says whether it diverged: where the leader started and how
flat the flown triangle got once formed (:func:`deploy.study.stats.outcome`).
"""

from __future__ import annotations

import numpy as np

from common.formation import sine_between

#: Simulated seconds at the end of a run over which "from some time on" is measured.
FINAL_WINDOW_S = 100.0
#: Simulated seconds at the start of a run in which the triangle is still forming: the robots
#: start where the scenario puts them, and only the triangle flown after this is held to a shape.
FORMING_S = 10.0


def final_window(positions: np.ndarray, rows: dict, source: np.ndarray, formation: np.ndarray, dt: float) -> dict:
    """The settled quantities of one run over its last :data:`FINAL_WINDOW_S` (module docstring).

    Parameters
    ----------
    positions : array ``(N + 1, 3, 2)``
        Every agent's position at each step, metres (NaN where an agent published none).
    rows : dict
        Per agent, its :class:`~common.messages.StepRow` list.
    source : array ``(2,)``
        :math:`x^*`, metres.
    formation : array ``(2, 2)``
        The design rows :math:`r_1^*, r_2^*`, metres.
    dt : float
        The control period, simulated seconds.

    Returns
    -------
    dict
        ``info_age_final_s`` (``None`` where no step in the window formed a g),
        ``speed_final_mps`` (any agent's), ``leader_speed_final_mps`` and
        ``formation_error_final_m`` (``None`` when a position in the window is unknown: a step
        without a measurement), ``no_gradient_final_steps``,
        ``unmeasured_final_steps``, ``max_error_final_m``, ``final_window_s``.
    """
    n = positions.shape[0] - 1
    first = max(0, n - int(round(FINAL_WINDOW_S / dt)))
    ages, without, unmeasured = [], 0, 0
    for agent_rows in rows.values():
        for r in agent_rows:
            if r.step < first or r.step >= n:
                continue
            unmeasured += int(not r.published)
            if r.gx is None:
                without += 1
            elif r.age_s is not None:
                ages.append(r.age_s)
    window = positions[first:]
    known = bool(np.isfinite(window).all())
    # per step and agent (m/s); the fastest of all, and of the leader
    speeds = np.linalg.norm(np.diff(window, axis=0), axis=-1) / dt if known and len(window) > 1 else None
    formation_error = (float(np.linalg.norm(window[:, 1:] - window[:, :1] - formation, axis=-1).max())
                       if known else None)
    err = np.linalg.norm(window[:, 0] - source, axis=-1)
    err = err[np.isfinite(err)]
    return {"info_age_final_s": max(ages) if ages else None,
            "speed_final_mps": None if speeds is None else float(speeds.max()),
            "formation_error_final_m": formation_error,
            "leader_speed_final_mps": None if speeds is None else float(speeds[:, 0].max()),
            "no_gradient_final_steps": without,
            "unmeasured_final_steps": unmeasured,
            "max_error_final_m": float(err.max()) if err.size else None,
            "final_window_s": (n - first) * dt}


def run_shape(positions: np.ndarray, source: np.ndarray, dt: float) -> dict:
    """``initial_error_m``, the leader's distance from the source at the start, and
    ``min_sine_after_10s``, the smallest |sin θ12| of the triangle the three robots flew after the
    first :data:`FORMING_S` (``None`` if no step there has all three positions; two robots at one
    place count as 0); ``positions`` as for :func:`final_window`."""
    late = positions[int(round(FORMING_S / dt)):]
    known = np.isfinite(late).all(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        sine = np.abs(sine_between(late[known, 1] - late[known, 0], late[known, 2] - late[known, 0]))
    sine = np.nan_to_num(sine, nan=0.0)  # two robots at one place: as flat as a triangle gets
    return {"initial_error_m": float(np.linalg.norm(positions[0, 0] - source)),
            "min_sine_after_10s": float(sine.min()) if sine.size else None}
