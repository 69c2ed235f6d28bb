"""The ``triseek`` command.

Each subcommand parses its arguments, builds its inputs and calls a library function; results are
data first (``--json``), and human output and pictures are made from that data. A bad input --
a malformed scenario, an argument, a path that cannot serve, a keystore a run cannot use --
exits with code 2 and one line naming the file, the option or the key and what was expected.

One module per command family adds its commands (its ``COMMANDS``): :mod:`.theory` (ideal,
bound, radio), :mod:`.run` (run, start, router, keystore, netem), :mod:`.study` (sweep, sweep-stats,
compare), :mod:`.review` (review, trace recover) and :mod:`.bench`; :mod:`._common` holds what
several share.

This module imports nothing heavy at its top: ``main`` is in place before numpy, Zenoh and the
command families are imported, so a Ctrl-C during those imports is one line too.
"""

from __future__ import annotations

import sys

__all__ = ["UsageError", "build_parser", "main"]

#: The order ``triseek --help`` lists the commands in; a command of a family missing here fails
#: every call, so a new one is placed, not appended by accident.
_HELP_ORDER = ("ideal", "bound", "radio", "run", "start", "router", "bench", "sweep", "sweep-stats", "keystore", "compare",
               "netem", "review", "trace")


def __getattr__(name: str):
    if name == "UsageError":  # imported when asked for: deploy.cli._common imports numpy
        from deploy.cli._common import UsageError

        return UsageError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def build_parser():
    from deploy.cli import bench, review, run, study, theory
    from deploy.cli._common import Parser

    parser = Parser(prog="triseek", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True)
    commands = {}
    for family in (theory, run, study, review, bench):
        commands.update(family.COMMANDS)
    for name in sorted(commands, key=_HELP_ORDER.index):
        commands[name](subparsers)
    return parser


#: The signals :func:`interrupt` has turned into KeyboardInterrupt in this process.
SIGNALLED: list[int] = []


def interrupt(signum, _frame):
    """The handler of SIGINT (and, in a run or a sweep, SIGTERM): a KeyboardInterrupt, noted in
    :data:`SIGNALLED` -- a C extension whose init it breaks raises ImportError instead."""
    SIGNALLED.append(signum)
    raise KeyboardInterrupt


def raise_if_interrupted() -> None:
    """The KeyboardInterrupt of a signal :func:`interrupt` took whose exception was lost: raised
    inside a call Python makes on its own (a weakref's callback, a finalizer: "Exception ignored
    in ..."), it never reaches the code that was running. Asked where a run moves on."""
    if SIGNALLED:
        raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    # ours to handle unless the embedding program set a handler of its own; a SIGINT ignored
    # from the start (a script's `cmd &`) included, as `triseek run` overrides that anyway
    own = threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signal.SIGINT) in (signal.default_int_handler, signal.SIG_IGN)
    old = signal.signal(signal.SIGINT, interrupt) if own else None
    SIGNALLED.clear()  # (main may run more than once in a process: a test's)
    try:
        from common.io.proc import use_one_blas_thread

        use_one_blas_thread()  # before numpy: this process and those it starts
        return _main(argv)
    except (KeyboardInterrupt, ImportError) as err:  # at any point, the first imports included
        if isinstance(err, ImportError) and not SIGNALLED:
            raise
        print("triseek: interrupted", file=sys.stderr)
        return 130
    finally:
        if own and signal.getsignal(signal.SIGINT) is interrupt:
            signal.signal(signal.SIGINT, old)


def _main(argv: list[str] | None) -> int:
    from common.law import SingularFormationError
    from common.scenario import ScenarioError
    from common.io.trace import TraceError
    from deploy.cli._common import UsageError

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
    except BrokenPipeError:  # `triseek ... | head`: the reader left; say nothing more
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
    except OSError as err:  # a path the checks of deploy.cli._common could not foresee (a read-only mount)
        print(f"triseek: {err.filename if err.filename is not None else args.command}: "
              f"{err.strerror or err}", file=sys.stderr)
        return 2
