"""``liftmon`` command line: the domain commands (simulate, estimate, study, study-compare, fmu, calibrate,
whatif, lift, warmup, schema). They parse arguments and call the library (summaries: :mod:`liftcore.summary`).

The service commands (serve, worker, upload, ...) live in ``app.cli``, which composes these with its
own; ``liftcore`` never imports ``app``. Wrong arguments exit with status 2 and a message naming
the argument.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

from liftcore import __version__
from liftcore.cli import calibration, estimate, fmu, lift, simulate, study, tools
from liftcore.cli.common import CommandError, HelpFormatter, SubcommandParser


def register(sub: argparse._SubParsersAction) -> None:
    """Add the domain commands to a ``liftmon`` sub-parser set (in the order ``liftmon --help`` lists them)."""
    simulate.register(sub)
    estimate.register(sub)
    study.register(sub)
    fmu.register(sub)
    study.register_compare(sub)
    calibration.register(sub)
    lift.register(sub)
    tools.register(sub)


def build_parser(extra: Sequence[Callable[[argparse._SubParsersAction], None]] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="liftmon", description="Guide-rail condition monitoring for lift fleets.",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"liftmon {__version__}",
                        help="print the installed version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=SubcommandParser)
    register(sub)
    for reg in extra:
        reg(sub)
    return parser


def run(argv: Sequence[str] | None, parser: argparse.ArgumentParser) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        parser.exit(2, f"liftmon {args.command}: error: {exc}\n")
    except KeyboardInterrupt:
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    return run(argv, build_parser())
