"""What several ``triseek`` commands share: the usage error, the argument types (numbers, paths,
run ids, hosts: every value a user gives is checked here, before anything is made), the parser
that says a bad argument in one line, the network flags (defined once, as zenoh-python's
``examples/common/common.py`` does the transport flags) and the text and JSON printers of a result."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np


def _number(kind, minimum, strict: bool, maximum=None):
    """An argparse type: ``kind`` (int or float), finite, ``> minimum`` if strict else ``>= minimum``
    (and ``<= maximum``, given one)."""
    word = "a whole number" if kind is int else "a number"
    bound = f"{'>' if strict else '>='} {minimum:g}" + (f" and <= {maximum:g}" if maximum is not None else "")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None
        if (not np.isfinite(value) or (value <= minimum if strict else value < minimum)
                or (maximum is not None and value > maximum)):
            raise argparse.ArgumentTypeError(f"expected {word} {bound}, got {text!r}")
        return value

    return parse


#: The number argument types: a float > 0, a float >= 0, a whole number >= 1, a seed (a whole number >= 0).
positive = _number(float, 0, strict=True)
non_negative = _number(float, 0, strict=False)
count = _number(int, 1, strict=False)
seed = _number(int, 0, strict=False)
#: A whole number of 16 bits but 0: a port, the bytes of a packet a capture keeps.
u16 = _number(int, 1, strict=False, maximum=65535)


class UsageError(Exception):
    """Arguments that are each valid but do not fit together, or a path that cannot serve; exit code 2."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose error is one line on stderr (the usage is ``--help``'s), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# -- paths: what each kind of path option must be, checked before anything is made ------------


def _dangling(p: Path) -> bool:
    return p.is_symlink() and not p.exists()


def _makeable(p: Path) -> str | None:
    """Why a missing ``p`` could not be made as a folder or a file by this user, or ``None``."""
    up = Path(os.path.abspath(p)).parent
    while not up.exists():
        if _dangling(up):
            return f"{up} is a symbolic link to nothing"
        up = up.parent
    if not up.is_dir():
        return f"{up} is not a folder"
    if not os.access(up, os.W_OK | os.X_OK):
        return f"{up} is not writable"
    return None


def folder_problem(p: Path, *, empty: bool = False) -> str | None:
    """Why ``p`` cannot be a folder to write into (made if missing; ``empty``: holding nothing
    yet), or ``None``."""
    if _dangling(p):
        return "a symbolic link to nothing"
    if p.exists():
        if not p.is_dir():
            return "exists and is not a folder"
        if not os.access(p, os.W_OK | os.X_OK):
            return "a folder this user cannot write"
        if empty and any(p.iterdir()):
            return "not empty; a keystore is made in a new or empty folder"
        return None
    return _makeable(p)


def _kind(check):
    """An argparse type from ``check(Path) -> problem or None``: the text as given, or the problem said."""

    def parse(text: str) -> str:
        if not text or "\0" in text:
            raise argparse.ArgumentTypeError(f"expected a path, got {text!r}")
        problem = check(Path(text))
        if problem:
            raise argparse.ArgumentTypeError(f"{text}: {problem}")
        return text

    return parse


def _file_out_problem(p: Path) -> str | None:
    if _dangling(p):
        return "a symbolic link to nothing"
    if p.exists():
        if not p.is_file():
            return "exists and is not a regular file"
        return None if os.access(p, os.W_OK) else "a file this user cannot write"
    return _makeable(p)


def _file_in_problem(p: Path) -> str | None:
    if not p.exists():
        return "a symbolic link to nothing" if _dangling(p) else "no such file"
    if not p.is_file():
        return "a folder, not a file" if p.is_dir() else "not a regular file"
    return None if os.access(p, os.R_OK) else "a file this user cannot read"


def _folder_in_problem(p: Path) -> str | None:
    if not p.exists():
        return "a symbolic link to nothing" if _dangling(p) else "no such folder"
    if not p.is_dir():
        return "not a folder"
    return None if os.access(p, os.R_OK | os.X_OK) else "a folder this user cannot read"


#: The path argument types: a folder to write into (made if missing), a new or empty folder, a
#: file to write (its folders made if missing), a file to read, a folder to read.
out_folder = _kind(folder_problem)
new_folder = _kind(lambda p: folder_problem(p, empty=True))
out_file = _kind(_file_out_problem)
in_file = _kind(_file_in_problem)
in_folder = _kind(_folder_in_problem)


def checked_folder(p: Path, what: str) -> Path:
    """``p``, a folder to write into that no option named (a default), or :class:`UsageError`."""
    problem = folder_problem(p)
    if problem:
        raise UsageError(f"{p}: {problem}; {what}")
    return p


def run_id(text: str) -> str:
    """An argparse type: a run id (:func:`common.keys.check_run_id`)."""
    from common import keys

    try:
        return keys.check_run_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def role_address(text: str) -> tuple[str, str]:
    """An argparse type: ``ROLE=ADDRESS``, a role that gets a certificate and an address or host
    name it names (:func:`common.io.security.check_host`)."""
    from common.io.security import ROLES, check_host

    role, sep, host = text.partition("=")
    if not sep or role not in ROLES:
        raise argparse.ArgumentTypeError(f"expected ROLE=ADDRESS with ROLE one of {', '.join(ROLES)}, got {text!r}")
    try:
        return role, check_host(host)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: {err}") from None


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
    print_radio_links({name: c for name, c in sorted(netem.get("links", {}).items()) if "radio_packets" in c},
                      "packets", "radio_packets", "radio lost", "radio_lost", ages=True)


def print_radio_links(links: dict, unit: str, count_key: str, lost_label: str, lost_key: str,
                      ages: bool = False) -> None:
    """The radio model against what each link lost: ``links`` (link -> its counters) decided
    ``count_key`` ``unit`` each at a mean PER, the count the model says they lose ± its sd, and
    what they lost (``lost_key``); with ``ages``, how old the positions were (the packet plane)."""
    if not links:
        return
    print(f"\n{'radio link':18s} {unit:>9s} {'model PER':>10s} {'lost: model':>12s} {'± sd':>8s} {lost_label:>10s}"
          + (f" {'position age p50':>17s} {'max':>8s}  (simulated ms)" if ages else ""))
    for name, c in links.items():
        per = "-" if c["radio_per"] is None else f"{c['radio_per']:.4f}"
        line = (f"{name:18s} {c[count_key]:9d} {per:>10s} {c['radio_lost_expected']:12.1f} {c['radio_lost_sd']:8.1f} "
                f"{c[lost_key]:10d}")
        if ages:
            age = [("-" if c.get(k) is None else f"{c[k]:.1f}") for k in ("radio_age_p50_ms", "radio_age_max_ms")]
            line += f" {age[0]:>17s} {age[1]:>8s}"
        print(line)


def add_network_arguments(p) -> None:
    """The flags that choose a run's network: where link faults act, Zenoh's links, security, congestion."""
    from common.scenario import CONGESTION, EMULATIONS, TRANSPORTS

    p.add_argument("--emulation", choices=EMULATIONS, help="where link faults act: app (the receiving process "
                   "drops and holds messages; the default) or packet (every process in a network namespace, "
                   "faults on its packets; root; wall clock, real time unless --time-scale)")
    p.add_argument("--transport", choices=TRANSPORTS, help="Zenoh's links: tcp (reliable, the default), udp "
                   "(the states best effort: QUIC datagrams, or plain UDP with --insecure) or quic (reliable, TLS 1.3 "
                   "over UDP); udp and quic need packet emulation")
    p.add_argument("--insecure", action="store_true", help="plain TCP (or UDP) with no authentication or access "
                   "control (the default is mutual TLS with a per-run CA and an ACL per role)")
    p.add_argument("--congestion", choices=CONGESTION, help="a put to a full queue: block (the default: nothing "
                   "lost, the publisher waits) or drop (wall clock)")
