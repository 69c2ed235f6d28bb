"""README.md's set-up commands are the ones CI and users run."""

from tests.conftest import ROOT, readme_commands


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    cmds = readme_commands()
    assert len(cmds) == 2, cmds
    main_job, tests = cmds
    assert "triseek" in main_job and "pytest" in tests
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in ci, "the last command of .ci/run must be README's test command, verbatim"
