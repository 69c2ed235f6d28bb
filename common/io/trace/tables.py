"""A trace's per-step and per-message rows as numpy columns, a few bytes a row.

The states, step rows and receive-report rows of a run grow with its length; they are held
here as they are read -- appended to typed arrays (:mod:`array`), settled into numpy columns
once -- and read by the judge and the review as whole columns. Each table is also the mapping
(or sequence) of decoded messages the rest of triseek reads (``table[step]`` is a
:class:`~common.messages.State` or a :class:`~common.messages.StepRow`), built one row at a
time on demand.

The decoder admits finite numbers only, so ``NaN`` in a float column stands for ``None``; the
decoder's integers are ``>= 0`` and msgpack's at most 64-bit, so integer columns are
``uint64``. A table iterates in step order.
"""

from __future__ import annotations

from array import array
from collections.abc import MutableMapping, Sequence

import numpy as np

from common.messages import ReceivedRow, State, StepRow

_NAN = float("nan")
_EMPTY_U64 = np.zeros(0, dtype=np.uint64)


def _opt(v: float) -> float | None:
    return None if v != v else v  # NaN: the cell was None


def _is_step(k) -> bool:
    return isinstance(k, (int, np.integer)) and not isinstance(k, bool) and 0 <= k < 2**64


def _row_of(steps: np.ndarray, step) -> int:
    """The row of ``step`` in the sorted column ``steps``; KeyError if it has none."""
    if not _is_step(step):
        raise KeyError(step)
    i = int(np.searchsorted(steps, step))
    if i == steps.size or int(steps[i]) != step:
        raise KeyError(step)
    return i


def _column(buf: array, dtype, width: int = 1) -> np.ndarray:
    """``buf`` as an owned numpy array (``width`` interleaved columns: shape ``(n, width)``)."""
    out = np.frombuffer(buf, dtype=dtype).copy() if len(buf) else np.zeros(0, dtype=dtype)
    return out.reshape(-1, width) if width > 1 else out


def _groups(step: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(order, first, last)``: a stable sort by step and, in its order, whether each row is
    the first or the last of its step."""
    order = np.argsort(step, kind="stable")
    s = step[order]
    change = s[1:] != s[:-1]
    return order, np.r_[True, change], np.r_[change, True]


class StateTable(MutableMapping):
    """One sender's :class:`~common.messages.State` per step: ``step -> State``.

    The first state taken for a step is kept; a later one that says the same (position and
    measurement) and adds the gradient the first lacked completes it; any other that differs
    is a conflict, counted in :attr:`conflicts` and never preferred -- the rule the agents
    follow, applied to the rows in the order they were taken.

    Columns (after :meth:`settle`, as :meth:`columns` gives them): ``step``, ``seq``
    (``uint64``); ``stamp``, ``x``, ``y``, ``measurement``, ``gx``, ``gy``, ``wall``, ``vx``,
    ``vy``, ``leader_stamp`` (float64, ``NaN`` for an absent gradient, velocity or leader stamp),
    sorted by step, one row a step: every field of the state, which it encodes back to.
    """

    FLOATS = ("stamp", "x", "y", "measurement", "gx", "gy", "wall", "vx", "vy", "leader_stamp")

    def __init__(self):
        self.sender: str | None = None
        self.conflicts = 0
        self._ints = np.zeros((0, 2), dtype=np.uint64)  # step, seq
        self._floats = np.zeros((0, len(self.FLOATS)))
        self._new_ints, self._new_floats = array("Q"), array("d")

    def add(self, s: State) -> None:
        """Take one more state of this sender (in the order the trace holds them)."""
        self.sender = s.sender
        self._new_ints.extend((s.step, s.seq))
        g, v = s.gradient or (_NAN, _NAN), s.velocity or (_NAN, _NAN)
        self._new_floats.extend((s.stamp, s.position[0], s.position[1], s.measurement, g[0], g[1], s.wall,
                                 v[0], v[1], _NAN if s.leader_stamp is None else s.leader_stamp))

    def settle(self) -> None:
        """Fold the rows taken since the last call into the columns (the rule above)."""
        if not len(self._new_ints):
            return
        ints = np.concatenate([self._ints, _column(self._new_ints, np.uint64, 2)])
        floats = np.concatenate([self._floats, _column(self._new_floats, np.float64, len(self.FLOATS))])
        self._new_ints, self._new_floats = array("Q"), array("d")
        step = ints[:, 0]
        if step.size < 2 or bool(np.all(step[1:] > step[:-1])):
            self._ints, self._floats = ints, floats
            return
        order, first, _last = _groups(step)
        ints, floats = ints[order], floats[order]
        group = np.cumsum(first) - 1
        starts = np.flatnonzero(first)
        said = floats[:, 1:4]  # position and measurement
        same = np.all(said == said[starts[group]], axis=1)
        has_g = ~np.isnan(floats[:, 4])
        # the kept row of a step: the first that says what its first row says and has a gradient,
        # else the first row
        cand = np.flatnonzero(same & has_g)
        cand_group, at = np.unique(group[cand], return_index=True)
        kept = starts.copy()
        kept[cand_group] = cand[at]
        grad = np.full((starts.size, 2), _NAN)
        grad[cand_group] = floats[cand[at], 4:6]
        differs = np.any(floats[:, 4:6] != grad[group], axis=1)
        self.conflicts += int(np.count_nonzero(~first & (~same | (has_g & differs))))
        self._ints, self._floats = ints[kept], floats[kept]

    # -- columns ----------------------------------------------------------------------------
    @property
    def steps(self) -> np.ndarray:
        """The steps held, ascending (``uint64``)."""
        self.settle()
        return self._ints[:, 0]

    @property
    def positions(self) -> np.ndarray:
        """``(n, 2)`` m: the position at each of :attr:`steps`."""
        self.settle()
        return self._floats[:, 1:3]

    def columns(self) -> dict:
        """Every column by name (views, not copies)."""
        self.settle()
        out = {"step": self._ints[:, 0], "seq": self._ints[:, 1]}
        out.update({name: self._floats[:, i] for i, name in enumerate(self.FLOATS)})
        return out

    def upto(self, last: int) -> StateTable:
        """The states for steps ``<= last`` (the table itself when that is all of them)."""
        self.settle()
        n = int(np.searchsorted(self._ints[:, 0], last, side="right")) if last < 2**64 else len(self)
        if n == len(self):
            return self
        out = StateTable()
        out.sender, out._ints, out._floats = self.sender, self._ints[:n], self._floats[:n]
        return out

    # -- the mapping ------------------------------------------------------------------------
    def _row(self, step) -> int:
        return _row_of(self.steps, step)

    def __getitem__(self, step) -> State:
        i = self._row(step)
        seq = int(self._ints[i, 1])
        stamp, x, y, m, gx, gy, wall, vx, vy, lead = self._floats[i].tolist()
        return State(self.sender, seq, int(step), stamp, (x, y), m, None if gx != gx else (gx, gy), wall,
                     None if vx != vx else (vx, vy), None if lead != lead else lead)

    def __setitem__(self, step, s: State) -> None:
        if s.step != step:
            raise ValueError(f"a state for step {s.step} cannot be held for step {step}")
        if step in self:
            del self[step]
        self.add(s)
        self.settle()

    def __delitem__(self, step) -> None:
        i = self._row(step)
        self._ints, self._floats = np.delete(self._ints, i, axis=0), np.delete(self._floats, i, axis=0)

    def __iter__(self):
        return iter(self.steps.tolist())

    def __len__(self) -> int:
        self.settle()
        return len(self._ints)

    def __repr__(self) -> str:
        return f"StateTable({self.sender!r}, {len(self)} states)"


class StepTable(MutableMapping):
    """One agent's :class:`~common.messages.StepRow` per step: ``step -> StepRow``; a later row
    for a step replaces the one held.

    Columns: ``step``, ``published``, ``queries`` (``uint64``); ``x``, ``y``, ``gx``, ``gy``,
    ``age_s`` (float64, ``NaN`` for ``None``), sorted by step.
    """

    INTS = ("step", "published", "queries")
    FLOATS = ("x", "y", "gx", "gy", "age_s")

    def __init__(self):
        self._ints = np.zeros((0, 3), dtype=np.uint64)
        self._floats = np.zeros((0, 5))
        self._new_ints, self._new_floats = array("Q"), array("d")

    def extend(self, rows) -> None:
        """Take a report's step rows (in the order the trace holds them)."""
        ints, floats = self._new_ints, self._new_floats
        for r in rows:
            ints.extend((r.step, r.published, r.queries))
            floats.extend((r.x, r.y, _NAN if r.gx is None else r.gx, _NAN if r.gy is None else r.gy,
                           _NAN if r.age_s is None else r.age_s))

    def settle(self) -> None:
        """Fold the rows taken since the last call into the columns (the last row of a step wins)."""
        if not len(self._new_ints):
            return
        ints = np.concatenate([self._ints, _column(self._new_ints, np.uint64, 3)])
        floats = np.concatenate([self._floats, _column(self._new_floats, np.float64, 5)])
        self._new_ints, self._new_floats = array("Q"), array("d")
        step = ints[:, 0]
        if step.size < 2 or bool(np.all(step[1:] > step[:-1])):
            self._ints, self._floats = ints, floats
            return
        order, _first, last = _groups(step)
        keep = order[last]
        self._ints, self._floats = ints[keep], floats[keep]

    def columns(self) -> dict:
        """Every column by name (views, not copies)."""
        self.settle()
        out = {name: self._ints[:, i] for i, name in enumerate(self.INTS)}
        out.update({name: self._floats[:, i] for i, name in enumerate(self.FLOATS)})
        return out

    def where(self, keep: np.ndarray) -> StepTable:
        """The rows where ``keep`` (a boolean column) holds (the table itself when it holds for all)."""
        self.settle()
        if bool(np.all(keep)):
            return self
        out = StepTable()
        out._ints, out._floats = self._ints[keep], self._floats[keep]
        return out

    def _row(self, step) -> int:
        self.settle()
        return _row_of(self._ints[:, 0], step)

    def __getitem__(self, step) -> StepRow:
        i = self._row(step)
        _step, published, queries = self._ints[i].tolist()
        x, y, gx, gy, age = self._floats[i].tolist()
        return StepRow(int(step), x, y, _opt(gx), _opt(gy), _opt(age), published, queries)

    def __setitem__(self, step, row: StepRow) -> None:
        if row.step != step:
            raise ValueError(f"a step row for step {row.step} cannot be held for step {step}")
        self.extend([row])
        self.settle()

    def __delitem__(self, step) -> None:
        i = self._row(step)
        self._ints, self._floats = np.delete(self._ints, i, axis=0), np.delete(self._floats, i, axis=0)

    def __iter__(self):
        self.settle()
        return iter(self._ints[:, 0].tolist())

    def __len__(self) -> int:
        self.settle()
        return len(self._ints)

    def __repr__(self) -> str:
        return f"StepTable({len(self)} rows)"


class ReceivedTable(Sequence):
    """One receiver's :class:`~common.messages.ReceivedRow` list, in the order its reports hold them.

    Columns: ``sender`` (an index into :attr:`names`, ``uint32``), ``seq`` (``uint64``),
    ``sent_s``, ``recv_s`` (float64).
    """

    def __init__(self):
        self.names: list[str] = []
        self._code: dict[str, int] = {}
        self._cols = {"sender": np.zeros(0, dtype=np.uint32), "seq": _EMPTY_U64,
                      "sent_s": np.zeros(0), "recv_s": np.zeros(0)}
        self._new = {"sender": array("I"), "seq": array("Q"), "sent_s": array("d"), "recv_s": array("d")}

    def extend(self, rows) -> None:
        """Take a report's received rows."""
        if not rows:
            return
        senders, seqs, sent, recv = zip(*rows)
        code = self._code
        for s in set(senders).difference(code):
            code[s] = len(self.names)
            self.names.append(s)
        new = self._new
        new["sender"].extend(map(code.__getitem__, senders))
        new["seq"].extend(seqs)
        new["sent_s"].extend(sent)
        new["recv_s"].extend(recv)

    def settle(self) -> None:
        """Fold the rows taken since the last call into the columns."""
        if not len(self._new["seq"]):
            return
        for name, buf in self._new.items():
            self._cols[name] = np.concatenate([self._cols[name], _column(buf, self._cols[name].dtype)])
        self._new = {name: array(buf.typecode) for name, buf in self._new.items()}

    def columns(self) -> dict:
        """Every column by name (views, not copies)."""
        self.settle()
        return dict(self._cols)

    def __getitem__(self, i):
        cols = self.columns()
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError("received row index out of range")
        return ReceivedRow(self.names[int(cols["sender"][i])], int(cols["seq"][i]), float(cols["sent_s"][i]),
                           float(cols["recv_s"][i]))

    def __iter__(self):
        cols = self.columns()
        names = self.names
        for code, seq, sent, recv in zip(cols["sender"].tolist(), cols["seq"].tolist(), cols["sent_s"].tolist(),
                                         cols["recv_s"].tolist()):
            yield ReceivedRow(names[code], seq, sent, recv)

    def __len__(self) -> int:
        self.settle()
        return len(self._cols["seq"])

    def __eq__(self, other) -> bool:
        if isinstance(other, (ReceivedTable, list, tuple)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None

    def __repr__(self) -> str:
        return f"ReceivedTable({len(self)} rows)"
