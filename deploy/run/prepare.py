"""The one way into a run's folder: a run id, what a run refuses, the resolved scenario written
once, the summary written whole."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

from common import keys
from common.io.jsonout import dumps
from common.io.trace import TRACE_FILE, TraceError
from common.scenario import Scenario, as_run_reads_it, to_toml
from deploy.run.protocol import LaunchError


#: The run's resolved scenario in its folder: what every process of the run reads.
SCENARIO_FILE = "scenario.toml"


def run_id_for(name: str) -> str:
    """A run id unique on this host: the scenario's name, the UTC time and this process's PID."""
    return keys.check_run_id(f"{name}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}")


def prepare(scenario: Scenario, out_dir: Path, overrides: dict | None = None, *, layout: str = "peer",
            secure: bool = True, auth: str = "tls", live: bool = False, pace: float | None = None
            ) -> tuple[Scenario, Path]:
    """The one way into a run's folder: ``scenario`` with ``overrides`` as the run's processes will
    read it, checked against what a run refuses, written once to ``out_dir/scenario.toml``.

    Nothing is written when it raises. ``layout``, ``secure``, ``auth``, ``live`` (a live view)
    and ``pace`` are the :class:`Launcher`'s that will run it.

    Parameters
    ----------
    scenario : Scenario
        As loaded (the user's file, a trace's scenario, a sweep point).
    out_dir : Path
        The run's folder; made here.
    overrides : dict, optional
        Dotted keys, see :func:`common.scenario.with_overrides`.
    layout, secure, auth
        As :func:`refusals` takes them.

    Returns
    -------
    (Scenario, Path)
        The scenario as the run's processes read it (its ``path`` the file written) and that file.

    Raises
    ------
    ScenarioError
        The scenario with its overrides is invalid; the error names the user's file.
    TraceError
        ``out_dir`` already holds a trace: a run never writes into another run's folder.
    RunRefused
        :func:`refusals` gives a reason.
    """
    if (out_dir / TRACE_FILE).exists():
        raise TraceError(f"{out_dir / TRACE_FILE}: a trace is already there; a run never writes into "
                         "another run's folder (give another --out)")
    # validated as the run's processes will read it, before the folder exists: an error names
    # the user's file (and the overrides), never a half-made run folder
    scenario = as_run_reads_it(scenario, overrides)
    refused = refusals(scenario, layout, secure, auth, live=live, pace=pace)
    if refused:
        raise RunRefused(refused)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(mode=0o700, exist_ok=True)  # private, as every file in it (private_file)
    path = out_dir / SCENARIO_FILE
    with open(path, "w", opener=private_file) as f:
        f.write(to_toml(scenario.resolved()))
    return dataclasses.replace(scenario, path=str(path)), path


def private_file(path, flags: int) -> int:
    """The ``opener`` (:func:`open`) of every file the launcher makes in a run's folder: created
    0600, so another local user cannot read it even in a folder they can enter (docs/security.md)."""
    return os.open(path, flags, 0o600)


def share_with_group(out_dir: Path) -> None:
    """Let the owner's group read a finished run's folder (``triseek run --group-readable``):
    the folder 0750, each regular file in it 0640; links are not followed. Never other users."""
    fd = os.open(out_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    try:
        os.fchmod(fd, 0o750)
        for entry in os.scandir(fd):
            if entry.is_file(follow_symlinks=False):
                os.chmod(entry.name, 0o640, dir_fd=fd)  # the folder is the owner's alone: no swap
    finally:
        os.close(fd)


class RunRefused(LaunchError):
    """A run that :func:`refusals` refuses; raised by :func:`prepare` before anything is made."""


def refusals(scenario: Scenario, layout: str, secure: bool, auth: str, *, live: bool = False,
             pace: float | None = None) -> str | None:
    """Why a run of ``scenario`` is refused, or ``None``: the one list of what a run refuses,
    checked once (by :func:`prepare`) before anything is made. Whether this machine can make
    network namespaces is the machine's question, asked where they are made (:mod:`deploy.netem.netns`).

    ``layout`` is one of :data:`deploy.run.topology.LAYOUTS`, ``secure`` False for ``--insecure``,
    ``auth`` ``"tls"`` or ``"password"``, ``live`` True for a live view, ``pace`` a lockstep pace.
    """
    if pace is not None and scenario.run.clock != "lockstep":
        return "--pace holds a lockstep run to a speed; a wall-clock run goes at its own (--time-scale)"
    if live and scenario.emulation == "packet":
        return ("--live serves the app plane's runs (a packet run's processes are in namespaces the live view is "
                "not in)")
    if layout == "router" and scenario.link_faults_by("zenoh") == "packet" and scenario.links_faulted:
        if scenario.radio is not None:
            return (f"{scenario.path}: network.radio: the packet plane's radio is between two robots, which needs the "
                    "peer layout: through a router every packet crosses the agent-router and router-agent links, "
                    "and the router is no robot")
        return ("packet-level link faults need the peer layout: through a router every message crosses the "
                "agent-router and router-agent links, not the agent-to-agent link the plan names")
    if scenario.transport in ("udp", "quic") and secure and auth != "tls":
        return ("over UDP a run's processes prove their roles by certificates (QUIC, TLS 1.3): --auth password "
                "needs --transport tcp")
    if scenario.transport == "quic" and not secure:
        return ("QUIC is TLS 1.3: a QUIC run's processes prove their roles by their certificates (drop --insecure, "
                "or use --transport udp --insecure for plain UDP)")
    if auth == "password" and layout != "router":
        return ("user/password authentication (--auth password) is checked only on the listening side of a link, so "
                "in a peer mesh half the links would not know who is at the other end: it needs --layout router")
    return None


def write_summary(path: Path, summary: dict) -> bool:
    """Write ``summary`` as JSON to ``path`` whole or not at all (a reader never sees half a
    file); when the disk refuses, say so on stderr -- the command prints the summary anyway."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", opener=private_file) as f:
            f.write(dumps(summary))
        tmp.replace(path)
        return True
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        print(f"triseek: error: cannot write {path}: {err.strerror or err}; the summary is only printed", file=sys.stderr)
        return False
