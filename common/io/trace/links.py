"""The per-link table of a run, from its receivers' own reports, computed on the trace's columns
(:mod:`common.io.trace.tables`) without a Python object per message."""

from __future__ import annotations

import math

import numpy as np

from common import messages, roster
from common.io.trace.read import TraceContents
from common.radio import RadioLinks


def last_step(scenario) -> int:
    """The run's last step ``N = duration / dt`` (its agents step ``0 .. N``)."""
    ratio = scenario.run.duration / scenario.run.dt
    return int(round(ratio)) if math.isfinite(ratio) else 2**63


def run_steps(tr: TraceContents, n: int | None) -> dict:
    """Per agent, the step rows (:class:`~common.io.trace.tables.StepTable`) that can be the
    run's: for steps up to ``n``, with at most ``n + 1`` field queries (all, for ``n`` ``None``)."""
    out = {}
    for role, rows in tr.steps.items():
        c = rows.columns()
        out[role] = rows if n is None else rows.where((c["step"] <= n) & (c["queries"] <= n + 1))
    return out


def link_stats(tr: TraceContents, scenario=None, findings: list[str] | None = None) -> tuple[dict, dict]:
    """``({"i->j": stats}, {"i->j": delays array})`` from the receivers' own reports.

    Lost = messages the sender sent on the link that the receiver never got: for states, the
    steps the sender reports as published (up to the receiver's own last step but one: the last
    step only measures and publishes, nobody waits for the others' last states); for queries,
    up to the number the agent reports having issued; for replies, one per query the field
    service took from that agent. The delays are those of each sequence number's first
    delivery, in the order the receiver took them (s).

    A row that cannot be a message of the run -- from a sender that is no process of the run,
    or (given the ``scenario``) with a sequence number or a time no run of its length has -- is
    left out, and ``findings`` says how many."""
    n = last_step(scenario) if scenario is not None else None
    span = None
    if scenario is not None:
        d = scenario.run.duration
        span = (-(d + 3600.0), 2 * d + 3600.0)  # generous: wall-clock runs stamp around their start
    ends = set(roster.LINK_ENDS)
    by_link: dict[tuple[str, str], tuple] = {}  # -> (the receiver's columns, its rows that can be the run's, code)
    odd = {"sender": 0, "first": None, "seq": 0, "time": 0}
    for receiver, table in tr.received.items():
        c = table.columns()
        # the receiver is one of the run's (the trace reader sees to it); the sender must be another
        named = np.array([s in ends and s != receiver for s in table.names], dtype=bool)
        good = named[c["sender"]]
        if not good.all():
            odd["sender"] += int(np.count_nonzero(~good))
            if odd["first"] is None:
                odd["first"] = (table.names[int(c["sender"][np.argmin(good)])], receiver)
        if n is not None:
            seq_ok = c["seq"] <= n + 1
            odd["seq"] += int(np.count_nonzero(good & ~seq_ok))
            good &= seq_ok
        if span is not None:
            sent, recv = c["sent_s"], c["recv_s"]
            time_ok = (span[0] <= sent) & (sent <= span[1]) & (span[0] <= recv) & (recv <= span[1])
            odd["time"] += int(np.count_nonzero(good & ~time_ok))
            good &= time_ok
        for code in np.unique(c["sender"][good]).tolist():
            by_link[(table.names[code], receiver)] = (c, good, code)
    if findings is not None:
        if odd["sender"]:
            sender, receiver = odd["first"]
            findings.append(f"{odd['sender']} receive-report rows name a sender that is no link of the run "
                            f"(e.g. {sender[:40]!r} in {roster.name(receiver)}'s): not used")
        if odd["seq"]:
            findings.append(f"{odd['seq']} receive-report rows have a sequence number beyond what a {n}-step run "
                            "sends: not used")
        if odd["time"]:
            findings.append(f"{odd['time']} receive-report rows have times no message of the run can have: not used")
    steps = {r: s.columns() for r, s in run_steps(tr, n).items()}
    field_got = {sender: np.unique(_rows(*by_link[(sender, receiver)])[0]).size for sender, receiver in by_link
                 if receiver == roster.FIELD}
    published = {r: c["step"][c["published"] != 0] for r, c in steps.items()}
    queries = {r: int(c["queries"].max()) if c["queries"].size else 0 for r, c in steps.items()}
    last = {r: int(c["step"][-1]) for r, c in steps.items() if c["step"].size}
    states = {r: (held.upto(n) if n is not None else held).steps for r, held in tr.states.items()}
    # (in a packet run the link emulator applies the radio, per packet, and counts it: judge._packets)
    radio = (RadioLinks(scenario.radio, scenario.run.seed) if scenario is not None and scenario.radio
             and scenario.link_faults_by(tr.metadata.get("engine")) == "app" else None)
    links, delays = {}, {}
    for sender, receiver in sorted(by_link):
        model = None
        seq, delay = _rows(*by_link[(sender, receiver)])  # one link's at a time: the largest part of the judge's memory
        got, at = np.unique(seq, return_index=True)
        at.sort()  # each sequence number's first delivery, in the order taken
        if receiver == roster.FIELD or sender == roster.FIELD:
            # queries and replies are numbered 1, 2, ...: the highest known count, counted not listed
            known = queries.get(sender, 0) if receiver == roster.FIELD else field_got.get(receiver, 0)
            top = max(int(got[-1]), known)
            expected, lost = top, top - int(np.count_nonzero((got >= 1) & (got <= top)))
        else:
            sent_steps = published.get(sender)
            if sent_steps is None or not sent_steps.size:
                sent_steps = states.get(sender, np.zeros(0, dtype=np.uint64))
            upto = last.get(receiver, int(sent_steps[-1]) if sent_steps.size else 0)
            owed = sent_steps[sent_steps <= upto - 1] if upto >= 1 else sent_steps[:0]
            want = np.union1d(owed, got)
            expected, lost = int(want.size), int(np.setdiff1d(owed, got, assume_unique=True).size)
            if radio is not None and radio.covers(sender, receiver):
                model = _radio_model(radio, tr.states.get(sender), steps.get(receiver), owed)
        d = delay[at]
        link = f"{sender}->{receiver}"
        delays[link] = d
        links[link] = {
            "expected": expected,
            "delivered": int(got.size),
            "lost": lost,
            "duplicates": int(seq.size - got.size),
            "delay_p50_s": float(np.percentile(d, 50)),
            "delay_p99_s": float(np.percentile(d, 99)),
            "delay_max_s": float(d.max()),
        }
        if model is not None:
            links[link].update(model)
    if radio is not None:  # a radio link that delivered nothing still owed its states
        for sender in roster.AGENTS:
            for receiver in roster.AGENTS:
                link = f"{sender}->{receiver}"
                if sender == receiver or link in links or receiver not in last:
                    continue
                sent_steps = published.get(sender, states.get(sender, np.zeros(0, dtype=np.uint64)))
                owed = sent_steps[sent_steps <= last[receiver] - 1]
                links[link] = {"expected": int(owed.size), "delivered": 0, "lost": int(owed.size), "duplicates": 0,
                               "delay_p50_s": None, "delay_p99_s": None, "delay_max_s": None,
                               **_radio_model(radio, tr.states.get(sender), steps.get(receiver), owed)}
                delays[link] = np.zeros(0)
    return links, delays


def _radio_model(radio: RadioLinks, held, receiver_steps: dict | None, owed: np.ndarray) -> dict:
    """What the radio model says of the states a link owed (:func:`link_stats`): each one's PER,
    from the sender's position in it (``held``: the sender's states), the receiver's at that step
    (its step row of the step, or for a step it had not reached, its latest: ``receiver_steps``,
    its step rows' columns) and the state's encoded size -- the numbers the link decided it by.
    Their mean (``radio_per``), and the count they should lose with its standard deviation (a
    sum of Bernoulli trials): ``radio_lost_expected`` and ``radio_lost_sd``, beside ``lost``
    (which counts the link's every loss, the plan's own included)."""
    per = []
    if held is not None and receiver_steps is not None and receiver_steps["step"].size:
        steps, xs, ys = receiver_steps["step"], receiver_steps["x"], receiver_steps["y"]
        for k in owed.tolist():
            i = int(np.searchsorted(steps, k, side="right")) - 1
            if k in held and i >= 0:
                state = held[k]
                per.append(radio.state(state.position, (float(xs[i]), float(ys[i])), len(messages.encode(state)))[2])
    p = np.asarray(per, dtype=float)
    return {"radio_messages": int(p.size), "radio_per": float(p.mean()) if p.size else None,
            "radio_lost_expected": float(p.sum()), "radio_lost_sd": float(np.sqrt(np.sum(p * (1.0 - p))))}


def _rows(c: dict, good: np.ndarray, code: int) -> tuple[np.ndarray, np.ndarray]:
    """One link's rows of its receiver's columns ``c``: ``(seq, delay s)``, in the order taken."""
    rows = good & (c["sender"] == code)
    return c["seq"][rows], c["recv_s"][rows] - c["sent_s"][rows]
