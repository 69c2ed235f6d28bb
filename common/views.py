"""Foxglove views of a run: decoded JSON messages made from the raw wire messages.

The recorder (and ``triseek trace recover``, for a trace that lacks them) feeds every decoded
message to a :class:`ViewBuilder` and writes what it returns next to the raw channels:

=========================  ===========================  ===============================================
topic                      schema                       content
=========================  ===========================  ===============================================
``/triseek/fixtures``      ``foxglove.SceneUpdate``     once: the robots (spheres and labels locked to
                                                        their frames ``robot0..2``) and the source
``/tf``                    ``foxglove.FrameTransforms`` ``world`` -> ``robot0`` .. ``robot2``, once per
                                                        step, for the robots whose state of that step
                                                        arrived: a pose is always the robot's position
                                                        at the stamped step
``/triseek/scene``         ``foxglove.SceneUpdate``     the formation triangle as flown and as desired,
                                                        every :data:`SCENE_EVERY_S` simulated seconds
``/triseek/trails``        ``foxglove.SceneUpdate``     each robot's path over the last :data:`TRAIL_S`
                                                        s, every :data:`TRAIL_EVERY_S` s
``/triseek/field``         ``foxglove.Grid``            f(x) on a grid around the run's area (once)
``/triseek/log``           ``foxglove.Log``             every process's log records
``/triseek/agent/<i>/plot`` ``triseek.agent_plot/1``    per agent and step: distance to the source,
                                                        formation error, its gradient estimate, the
                                                        true gradient, the estimate's error, the age
                                                        of the neighbour data it used
``/triseek/radio``         ``triseek.radio_plot/1``     with ``[network.radio]``, per step whose three
                                                        states arrived: each directed agent link's
                                                        distance, SNR and the PER of the sender's state
                                                        of that step (:mod:`common.radio`)
=========================  ===========================  ===============================================

The Foxglove schema records are Foxglove's published JSON Schemas (``common/foxglove_schemas``,
from the ``@foxglove/schemas`` 2.1.0 package, MIT). Timestamps are simulated time.

*True gradient*: eq. (g) estimates ∇f at the leader's position (Lemma 2 bounds
``‖g − ∇f(x_0)‖``), so every agent's estimate at step ``k`` is compared with ∇f(x_0(k)).
"""

from __future__ import annotations

import base64
import json
import math
from functools import cache
from pathlib import Path

import numpy as np

from common import messages, roster
from common.radio import RadioLinks
from common.scenario import Scenario

SCHEMA_DIR = Path(__file__).resolve().parent / "foxglove_schemas"
FIXTURES, SCENE, TRAILS, TF = "/triseek/fixtures", "/triseek/scene", "/triseek/trails", "/tf"
FIELD, LOG, RADIO = "/triseek/field", "/triseek/log", "/triseek/radio"
AGENT_PLOT, RADIO_PLOT = "triseek.agent_plot/1", "triseek.radio_plot/1"
#: The directed agent links of the radio view, in its ``links`` order.
RADIO_LINKS = tuple((a, b) for a in roster.AGENTS for b in roster.AGENTS if a != b)
#: Simulated seconds of path shown behind each robot, the spacing of its points, and how often
#: the trails and the triangle are redrawn (decimated, to keep a trace small: docs/traces.md).
TRAIL_S, TRAIL_POINT_S, TRAIL_EVERY_S, SCENE_EVERY_S = 100.0, 1.0, 5.0, 0.5
#: A step still incomplete this many steps later is drawn with the states of it that arrived.
STALE_STEPS = 10
GRID_CELLS = 120

_COLORS = ((0.90, 0.30, 0.20), (0.20, 0.55, 0.90), (0.25, 0.75, 0.35))  # leader, follower 1, 2
_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "CRITICAL": 5}

_VEC2_OR_NULL = {"anyOf": [{"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
                            "required": ["x", "y"]}, {"type": "null"}]}
_NUM_OR_NULL = {"type": ["number", "null"]}
PLOT_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": AGENT_PLOT,
    "description": "One agent's view of one step (simulated seconds, metres)",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                       "nsec": {"type": "integer", "minimum": 0}},
                      "required": ["sec", "nsec"]},
        "step": {"type": "integer", "minimum": 0},
        "distance_to_source_m": {"type": "number"},
        "formation_error_m": _NUM_OR_NULL,
        "gradient_estimate": _VEC2_OR_NULL,
        "true_gradient": _VEC2_OR_NULL,
        "estimate_error": _NUM_OR_NULL,
        "data_age_s": _NUM_OR_NULL,
    },
    "required": ["timestamp", "step", "distance_to_source_m", "formation_error_m", "gradient_estimate",
                 "true_gradient", "estimate_error", "data_age_s"],
}


_TIMESTAMP = PLOT_JSON_SCHEMA["properties"]["timestamp"]
RADIO_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": RADIO_PLOT,
    "description": "The radio model on each directed agent link at one step (metres, dB)",
    "type": "object",
    "properties": {
        "timestamp": _TIMESTAMP,
        "step": {"type": "integer", "minimum": 0},
        "links": {"type": "array", "minItems": len(RADIO_LINKS), "maxItems": len(RADIO_LINKS), "items": {
            "type": "object",
            "properties": {"link": {"type": "string"}, "distance_m": {"type": "number"}, "snr_db": {"type": "number"},
                           "per": {"type": "number", "minimum": 0, "maximum": 1}},
            "required": ["link", "distance_m", "snr_db", "per"]}},
    },
    "required": ["timestamp", "step", "links"],
}


@cache
def schema_bytes(name: str) -> bytes:
    """The JSON Schema text of a view schema (a Foxglove one, ``triseek.agent_plot/1`` or
    ``triseek.radio_plot/1``)."""
    if name == AGENT_PLOT:
        return json.dumps(PLOT_JSON_SCHEMA).encode()
    if name == RADIO_PLOT:
        return json.dumps(RADIO_JSON_SCHEMA).encode()
    return (SCHEMA_DIR / f"{name}.json").read_bytes()


def plot_topic(agent: str) -> str:
    return f"/triseek/agent/{agent}/plot"


#: Each view topic's schema (the per-agent plots': :data:`AGENT_PLOT`).
SCHEMA_OF = {FIXTURES: "foxglove.SceneUpdate", SCENE: "foxglove.SceneUpdate", TRAILS: "foxglove.SceneUpdate",
             TF: "foxglove.FrameTransforms", FIELD: "foxglove.Grid", LOG: "foxglove.Log", RADIO: RADIO_PLOT,
             **{plot_topic(a): AGENT_PLOT for a in roster.AGENTS}}


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, z: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _color(rgb, a: float = 1.0) -> dict:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _entity(ns: int, eid: str, frame: str = "world", **prims) -> dict:
    ent = {"timestamp": _stamp(ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": frame != "world", "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
           "lines": [], "triangles": [], "texts": [], "models": []}
    ent.update(prims)
    return ent


def _line(points, rgb, kind: int, thickness: float = 2.0, alpha: float = 1.0) -> dict:
    return {"type": kind, "pose": _pose(0.0, 0.0), "thickness": thickness, "scale_invariant": True,
            "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points], "color": _color(rgb, alpha),
            "colors": [], "indices": []}


def _sphere(x, y, size, rgb) -> dict:
    return {"pose": _pose(float(x), float(y)), "size": {"x": size, "y": size, "z": size}, "color": _color(rgb)}


def _text(x, y, text, rgb) -> dict:
    return {"pose": _pose(float(x), float(y), 0.5), "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": _color(rgb), "text": text}


def _vec2(v) -> dict | None:
    return None if v is None else {"x": float(v[0]), "y": float(v[1])}


class ViewBuilder:
    """Turns the decoded messages of one run into view messages ``(topic, schema, log_ns, dict)``."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.source = np.asarray(scenario.source, dtype=float)
        self.formation = np.asarray(scenario.formation, dtype=float)
        self.dt = scenario.run.dt
        self.positions: dict[int, dict[str, tuple[float, float]]] = {}  # step -> sender -> position
        self.leader_at: dict[int, tuple[float, float]] = {}  # step -> leader position (for plots)
        self.trails: dict[str, list[tuple[float, float]]] = {r: [] for r in roster.AGENTS}
        self.last_scene_step = -1
        self.last_triangle_t = self.last_trail_t = self.last_trail_point_t = -np.inf
        self.robot_size = max(0.05, 0.15 * float(np.linalg.norm(self.formation, axis=1).max()))
        self.radio = RadioLinks(scenario.radio, scenario.run.seed) if scenario.radio is not None else None
        self.sizes: dict[int, dict[str, int]] = {}  # with a radio: step -> sender -> its state's bytes

    def topics(self) -> dict[str, str]:
        """The views this run has, topic -> schema: every one of :data:`SCHEMA_OF`, the radio's
        only with ``[network.radio]``."""
        return {t: schema for t, schema in SCHEMA_OF.items() if t != RADIO or self.radio is not None}

    # -- once ------------------------------------------------------------------------------
    def field_grid(self, extra_points=()) -> tuple:
        """``foxglove.Grid`` of f over the run's area: the start, the source and a margin."""
        pts = np.vstack([np.asarray(self.scenario.initial, dtype=float), self.source[None, :],
                         *(np.asarray(p, dtype=float).reshape(1, 2) for p in extra_points)])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = float(max((hi - lo).max(), 1.0))
        lo, size = lo - 0.2 * span, 1.4 * span
        cell = size / GRID_CELLS
        xs = lo[0] + (np.arange(GRID_CELLS) + 0.5) * cell
        ys = lo[1] + (np.arange(GRID_CELLS) + 0.5) * cell
        grid = np.stack(np.meshgrid(xs, ys), axis=-1)  # row-major: y then x
        values = self.scenario.field.value(grid).astype("<f4")
        msg = {"timestamp": _stamp(0), "frame_id": "world", "pose": _pose(float(lo[0]), float(lo[1]), -0.01),
               "column_count": GRID_CELLS, "cell_size": {"x": cell, "y": cell}, "row_stride": 4 * GRID_CELLS,
               "cell_stride": 4, "fields": [{"name": "value", "offset": 0, "type": 7}],
               "data": base64.b64encode(values.tobytes()).decode()}
        return FIELD, SCHEMA_OF[FIELD], 0, msg

    def fixtures(self) -> tuple:
        """The robots (locked to their frames, moved by ``/tf``) and the source."""
        ents = [_entity(0, f"robot{i}", frame=f"robot{i}", spheres=[_sphere(0.0, 0.0, self.robot_size, _COLORS[i])],
                        texts=[_text(0.0, 0.0, "leader" if i == 0 else f"follower {i}", _COLORS[i])])
                for i in range(3)]
        ents.append(_entity(0, "source", spheres=[_sphere(*self.source, self.robot_size, (1.0, 0.85, 0.1))],
                            texts=[_text(*self.source, "source x*", (1.0, 0.85, 0.1))]))
        return FIXTURES, SCHEMA_OF[FIXTURES], 0, {"deletions": [], "entities": ents}

    # -- per message -----------------------------------------------------------------------
    def on_message(self, topic: str, msg, log_ns: int) -> list[tuple]:
        if isinstance(msg, messages.State):
            return self._on_state(msg, log_ns)
        if isinstance(msg, messages.Report) and msg.sender in roster.AGENTS and msg.steps:
            return self._plots(msg.sender, msg.steps, log_ns)
        if isinstance(msg, messages.Log):
            return [(LOG, SCHEMA_OF[LOG], log_ns, {
                "timestamp": _stamp(log_ns), "level": _LEVELS.get(msg.level, 0), "message": msg.text,
                "name": msg.sender, "file": "", "line": 0})]
        return []

    def _on_state(self, st: messages.State, log_ns: int) -> list[tuple]:
        if st.sender not in self.trails:
            return []
        if st.sender == roster.LEADER:
            self.leader_at[st.step] = st.position
            if len(self.leader_at) > 4 * STALE_STEPS + 1000:
                for k in sorted(self.leader_at)[:1000]:
                    del self.leader_at[k]
        if st.step <= self.last_scene_step:
            return []
        self.positions.setdefault(st.step, {})[st.sender] = st.position
        if self.radio is not None:
            self.sizes.setdefault(st.step, {})[st.sender] = len(messages.encode(st))
        out = []
        for k in sorted(self.positions):
            held = self.positions[k]
            if len(held) < len(roster.AGENTS) and k > st.step - STALE_STEPS:
                break
            del self.positions[k]
            out += self._scene(k, held)
            if self.radio is not None:
                sizes = self.sizes.pop(k, {})
                if len(held) == len(roster.AGENTS):
                    out.append(self._radio(k, held, sizes))
            self.last_scene_step = k
        return out

    def _radio(self, k: int, pos: dict, sizes: dict) -> tuple:
        """``/triseek/radio`` at step ``k``: each directed link's distance, SNR and the PER of the
        sender's state of the step, as the link decided it (the receiver where its own state says)."""
        links = []
        for a, b in RADIO_LINKS:
            d, snr, per = self.radio.state(pos[a], pos[b], sizes[a])
            links.append({"link": f"{a}->{b}", "distance_m": d, "snr_db": snr, "per": per})
        t_ns = int(round(k * self.dt * 1e9))
        return RADIO, SCHEMA_OF[RADIO], t_ns, {"timestamp": _stamp(t_ns), "step": int(k), "links": links}

    def _scene(self, k: int, pos: dict) -> list[tuple]:
        """The views of step ``k`` from the states of that step that arrived (``pos``: sender ->
        position): ``/tf`` moves exactly those robots -- a pose is always where the robot was at
        the stamped step, never a stand-in -- and the triangle and trails need all three."""
        t_ns = log_ns = int(round(k * self.dt * 1e9))  # logged at the step's time, like the plots
        t = k * self.dt
        stamp = _stamp_json(t_ns)
        tf = ('{"transforms":[' + ",".join(_TF_ITEM % (stamp, i, _num(pos[r][0]), _num(pos[r][1]))
                                           for i, r in enumerate(roster.AGENTS) if r in pos) + "]}").encode()
        out = [(TF, SCHEMA_OF[TF], log_ns, tf)]
        if len(pos) < len(roster.AGENTS):
            return out
        p = [pos[r] for r in roster.AGENTS]
        if t - self.last_triangle_t >= SCENE_EVERY_S - 1e-9:
            self.last_triangle_t = t
            desired = [(p[0][0] + r[0], p[0][1] + r[1]) for r in self.formation]
            out.append((SCENE, SCHEMA_OF[SCENE], log_ns, {"deletions": [], "entities": [
                _entity(t_ns, "formation", lines=[
                    _line(p, (0.3, 0.3, 0.3), kind=1),  # the triangle as flown
                    _line([p[0], desired[0], desired[1]], (0.6, 0.6, 0.6), kind=1, thickness=1.0, alpha=0.6)])]}))
        if t - self.last_trail_point_t >= TRAIL_POINT_S - 1e-9:
            self.last_trail_point_t = t
            keep = int(TRAIL_S / TRAIL_POINT_S)
            for r in roster.AGENTS:
                self.trails[r] = (self.trails[r] + [pos[r]])[-keep:]
        if t - self.last_trail_t >= TRAIL_EVERY_S - 1e-9:
            self.last_trail_t = t
            out.append((TRAILS, SCHEMA_OF[TRAILS], log_ns, {"deletions": [], "entities": [
                _entity(t_ns, f"trail{r}", lines=[_line(self.trails[r], _COLORS[roster.index(r)], kind=0, thickness=1.5)])
                for r in roster.AGENTS if len(self.trails[r]) >= 2]}))
        return out

    def _plots(self, agent: str, rows: list, log_ns: int) -> list[tuple]:
        x0 = [self.leader_at.get(row[0]) for row in rows]
        known = [i for i, p in enumerate(x0) if p is not None]
        true_g = {}
        if known:  # one vectorised gradient evaluation per report
            grads = self.scenario.field.gradient(np.array([x0[i] for i in known], dtype=float))
            true_g = dict(zip(known, grads.tolist()))
        r_star = self.formation[roster.index(agent) - 1] if agent != roster.LEADER else None
        topic = plot_topic(agent)
        out = []
        for i, (k, x, y, gx, gy, age, *_rest) in enumerate(rows):
            tg = true_g.get(i)
            err = None if (tg is None or gx is None) else float(np.hypot(gx - tg[0], gy - tg[1]))
            formation_err = None
            if r_star is not None and x0[i] is not None:
                formation_err = float(np.hypot(x - x0[i][0] - r_star[0], y - x0[i][1] - r_star[1]))
            t_ns = int(round(k * self.dt * 1e9))
            msg = _PLOT % (_stamp_json(t_ns), int(k),
                           _num(float(np.hypot(x - self.source[0], y - self.source[1]))), _num(formation_err),
                           _vec_json(gx, gy), _vec_json(*tg) if tg is not None else "null", _num(err), _num(age))
            out.append((topic, SCHEMA_OF[topic], t_ns, msg.encode()))  # logged at the step's time
        return out


def encode(msg: dict | bytes) -> bytes:
    """JSON bytes of a view message (the hot ones come pre-encoded from templates)."""
    if isinstance(msg, bytes):
        return msg
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


# The two per-step views (transforms and plots) are formatted from templates, because json.dumps
# of the nested dicts would be most of the recorder's cost (docs/benchmarks.md, *Traces*). Every
# message is validated against its schema in tests/test_review.py, so the templates cannot drift
# from the schemas unnoticed.
_TF_ITEM = ('{"timestamp":%s,"parent_frame_id":"world","child_frame_id":"robot%d",'
            '"translation":{"x":%s,"y":%s,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}')
_PLOT = ('{"timestamp":%s,"step":%d,"distance_to_source_m":%s,"formation_error_m":%s,"gradient_estimate":%s,'
         '"true_gradient":%s,"estimate_error":%s,"data_age_s":%s}')


def _num(v) -> str:
    """A JSON number (``repr`` of a finite float is one) or ``null``."""
    if v is None:
        return "null"
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"not a finite number: {v}")
    return repr(v)


def _vec_json(x, y) -> str:
    return "null" if x is None else '{"x":%s,"y":%s}' % (_num(x), _num(y))


def _stamp_json(ns: int) -> str:
    return '{"sec":%d,"nsec":%d}' % (ns // 1_000_000_000, ns % 1_000_000_000)
