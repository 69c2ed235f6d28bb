"""What several ``triseek`` commands share: the usage error, the number argument types, the
network flags (defined once, as zenoh-python's ``examples/common/common.py`` does the transport
flags) and the text and JSON printers of a result."""

from __future__ import annotations

import argparse

import numpy as np


def _number(kind, minimum, strict: bool):
    """An argparse type: ``kind`` (int or float), finite, ``> minimum`` if strict else ``>= minimum``."""
    word = "a whole number" if kind is int else "a number"
    bound = f"{'>' if strict else '>='} {minimum:g}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None
        if not np.isfinite(value) or (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(f"expected {word} {bound}, got {text!r}")
        return value

    return parse


#: The number argument types: a float > 0, a whole number >= 1, a seed (a whole number >= 0).
positive = _number(float, 0, strict=True)
count = _number(int, 1, strict=False)
seed = _number(int, 0, strict=False)


class UsageError(Exception):
    """Arguments that are each valid but do not fit together; exit code 2."""


def to_text(value) -> str:
    """A value as text output shows it: ``-`` where there is none (never Python's ``None``)."""
    if value is None or (isinstance(value, (dict, list, tuple)) and not value):
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={to_text(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(to_text(v) for v in value) + "]"
    return str(value)


def to_json(result) -> str:
    """``result`` as strict JSON (:func:`common.io.jsonout.dumps`: a number that is not finite is ``null``)."""
    from common.io.jsonout import dumps

    return dumps(result)


def print_result(result: dict, as_json: bool) -> None:
    """``result`` as JSON, or as text: one row a key, its value as :func:`to_text` shows it."""
    if as_json:
        print(to_json(result))
        return
    for key, value in result.items():
        print(f"{key:24s} {to_text(value)}")


def print_present(result: dict) -> None:
    """``result``'s rows that apply: a key with no value (``None``, empty) is left out."""
    print_result({k: v for k, v in result.items() if not (v is None or (isinstance(v, (dict, list, tuple)) and not v))},
           False)


def print_packet_links(netem: dict) -> None:
    """The emulator's counters on the links between agents and the field service (all links: --json)."""
    from common.roster import LINK_ENDS

    print(f"\n{'link (packets)':18s} {'packets':>8s} {'lost':>6s} {'cut':>6s} {'q-drop':>6s} {'dup':>5s} "
          f"{'delay p50':>10s} {'p99':>8s} {'max':>8s}  (emulated, wall ms)")
    for name, c in sorted(netem.get("links", {}).items()):
        src, _, dst = name.partition("->")
        if src in LINK_ENDS and dst in LINK_ENDS:
            ms = [("-" if c.get(k) is None else f"{c[k]:.1f}") for k in ("delay_p50_ms", "delay_p99_ms", "delay_max_ms")]
            print(f"{name:18s} {c.get('packets', 0):8d} {c.get('lost', 0):6d} {c.get('partitioned', 0):6d} "
                  f"{c.get('queue_drops', 0):6d} {c.get('duplicated', 0):5d} {ms[0]:>10s} {ms[1]:>8s} {ms[2]:>8s}")


def add_network_arguments(p) -> None:
    """The flags that choose a run's network: where link faults act, Zenoh's links, security, congestion."""
    from common.scenario import CONGESTION, EMULATIONS, TRANSPORTS

    p.add_argument("--emulation", choices=EMULATIONS, help="where link faults act: app (the receiving process "
                   "drops and holds messages; the default) or packet (every process in a network namespace, "
                   "faults on its packets; root; wall clock, real time unless --time-scale)")
    p.add_argument("--transport", choices=TRANSPORTS, help="Zenoh's links: tcp (reliable, the default) or udp "
                   "(best effort; packet emulation)")
    p.add_argument("--insecure", action="store_true", help="plain TCP with no authentication or access control "
                   "(the default is mutual TLS with a per-run CA and an ACL per role); needed for --transport udp")
    p.add_argument("--congestion", choices=CONGESTION, help="a put to a full queue: block (the default: nothing "
                   "lost, the publisher waits) or drop (wall clock)")
