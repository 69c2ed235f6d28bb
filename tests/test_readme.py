"""README.md's set-up commands are the ones CI and users run."""

import re

from tests.conftest import ROOT


def _commands():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Set up\n(.*?)\n## ", text, re.S).group(1)
    return re.findall(r"```sh\n(.*?)\n```", block, re.S)


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    cmds = _commands()
    assert len(cmds) == 2, cmds
    main_job, tests = cmds
    assert "triseek" in main_job and "pytest" in tests
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in ci, "the last command of .ci/run must be README's test command, verbatim"
