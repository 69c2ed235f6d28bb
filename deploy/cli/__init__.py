"""The ``triseek`` command.

Each subcommand parses its arguments, builds its inputs and calls a library function; results are
data first (``--json``), and human output and pictures are made from that data. A malformed
scenario exits with code 2 and one line naming the file, the key and what was expected.

One module per command family adds its commands (its ``COMMANDS``): :mod:`.theory` (ideal,
bound), :mod:`.run` (run, start, router, keystore, netem), :mod:`.study` (sweep, sweep-stats,
compare), :mod:`.review` (review, trace recover) and :mod:`.bench`; :mod:`._common` holds what
several share.
"""

from __future__ import annotations

import argparse
import sys

from common.law import SingularFormationError
from common.scenario import ScenarioError
from common.io.trace import TraceError
from deploy.cli import bench, review, run, study, theory
from deploy.cli._common import UsageError

__all__ = ["UsageError", "build_parser", "main"]

#: The order ``triseek --help`` lists the commands in; a command of a family missing here fails
#: every call, so a new one is placed, not appended by accident.
_HELP_ORDER = ("ideal", "bound", "run", "start", "router", "bench", "sweep", "sweep-stats", "keystore", "compare",
               "netem", "review", "trace")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="triseek", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True)
    commands = {}
    for family in (theory, run, study, review, bench):
        commands.update(family.COMMANDS)
    for name in sorted(commands, key=_HELP_ORDER.index):
        commands[name](subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, UsageError, TraceError) as err:
        print(f"triseek: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # the ideal run's failure (e.g. its time limit) in a command that needs it
        ideal = sys.modules.get("common.ideal")  # not imported: not its error (and scipy stays unloaded)
        if ideal is None or not isinstance(err, ideal.IdealError):
            raise
        print(f"triseek: {getattr(args, 'scenario', None) or getattr(args, 'sweep', '')}: {err}", file=sys.stderr)
        return 2
    except SingularFormationError as err:
        print(f"triseek: {args.scenario}: the control law failed: {err}; with formation.orientation = "
              f"\"as_given\" Assumption 2 may not hold, so R(t) can become singular", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `triseek ... | head`: the reader left; say nothing more
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
