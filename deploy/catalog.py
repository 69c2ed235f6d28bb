"""What ``deploy/`` ships as package data -- scenarios, sweeps, Zenoh configs, the Foxglove
layout -- and finding a scenario file: a path on disk, or the name of a shipped one."""

from __future__ import annotations

import os
from pathlib import Path

from common.scenario import Scenario, ScenarioError, load_scenario

DEFAULT_SCENARIO = "paper-field1"
#: The package data's folders (installed with the package).
DATA_DIR = Path(__file__).resolve().parent
SCENARIOS_DIR, SWEEPS_DIR, ZENOH_DIR = DATA_DIR / "scenarios", DATA_DIR / "sweeps", DATA_DIR / "zenoh"


def shipped_scenarios() -> dict[str, Path]:
    """Names and paths of the scenarios shipped as package data."""
    return {p.stem: p for p in sorted(SCENARIOS_DIR.glob("*.toml"))}


def scenario_path(name_or_path: str) -> Path:
    """``name_or_path`` if it is a file, else the shipped scenario of that name, else the path if
    there is anything there (reading it says what is wrong: a directory, a FIFO, a symlink loop)."""
    path = Path(name_or_path)
    try:
        if path.is_file():
            return path
    except OSError:  # a name too long for the file system: not a file
        pass
    shipped = shipped_scenarios()
    if name_or_path in shipped:
        return shipped[name_or_path]
    if name_or_path and os.path.lexists(path):  # False, not an error, for a name too long
        return path
    raise ScenarioError(
        name_or_path, "",
        f"no such file, and not a shipped scenario (shipped: {', '.join(sorted(shipped))})",
    )


def load(name_or_path: str) -> Scenario:
    """Load and validate a scenario by path or shipped name; raises ``ScenarioError``."""
    return load_scenario(scenario_path(name_or_path))
