"""`yaw-retuner`: the command line (docs/design.md §9). Argparse wiring only: each command is a module of
`commands/` (NAME, HELP, DESCRIPTION, add_arguments, run), registered in COMMANDS; the work lives in the library.

Exit codes: 0 success, 1 a well-formed request with no answer (an infeasible tuning target),
2 bad input (arguments, files), 130 interrupted.
"""
from __future__ import annotations

import argparse
import signal
import sys

from . import __version__
from .cli_common import PROG, CliError
from .core.blas import one_blas_thread
from .commands import (adapt, calibrate, dataset, demo, envelope, evaluate, identify, inspect, play, predict, replay,
                       rule, train)

# In the order `--help` lists them.
COMMANDS = (rule, envelope, dataset, train, predict, calibrate, adapt, evaluate, demo, replay, play, identify, inspect)


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr (and exit 2), not the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Learned run-time re-tuning of a yaw-rate PI controller.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for command in COMMANDS:
        c = sub.add_parser(command.NAME, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(c)
        c.set_defaults(func=command.run)
    return p


def _terminate(signum, frame):
    raise KeyboardInterrupt   # unwind through the same clean-up as Ctrl-C: no partial files


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    one_blas_thread()
    try:
        return args.func(args)
    except CliError as e:
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        note = getattr(args, "interrupt_note", "nothing was written")
        print(f"{PROG} {args.command}: interrupted; {note}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
