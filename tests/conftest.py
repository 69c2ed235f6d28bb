import os
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "deploy" / "scenarios"

# Derandomised in CI so a red run can be reproduced; no deadlines on a shared 2-core machine.
settings.register_profile("ci", derandomize=True, deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", deadline=None, max_examples=100)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture
def field1_doc() -> dict:
    """The shipped paper-field1 scenario as a TOML dict, for tests to mutate."""
    return tomllib.loads((SCENARIOS / "paper-field1.toml").read_text())


@pytest.fixture
def triseek_cmd() -> list[str]:
    """The ``triseek`` command run through this interpreter (a real OS process)."""
    return [sys.executable, "-m", "deploy.cli"]
