"""What every ``liftmon`` command shares: the usage error, JSON output, help with defaults, argument
types and the option groups several commands take."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


class CommandError(Exception):
    """A usage error detected after parsing (bad value combination); exit status 2."""


def print_json(obj: Any) -> None:
    """A command's result as JSON on stdout (``--json``); numpy scalars as numbers."""
    json.dump(obj, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help with each option's default appended where the help does not already say it
    (``None``/``False`` defaults mean "not given" and are not shown)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        given = not (action.default is None or action.default is False or action.default == argparse.SUPPRESS)
        if given and action.option_strings and "default" not in text:
            text += " (default: %(default)s)"
        return text


def load_offset(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres (e.g. 0.1,0), got {text!r}") from None
    return x, y


def fault_spec(text: str):
    from liftcore.physics.rails import parse_fault
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def check_twin_fmu_mapping(args, needed) -> None:
    """``--twin-fmu FMU --mapping M``: the FMU opens and its mapping binds the outputs ``needed``
    (else a usage error). Reads its archive and XML only; no code of the FMU runs here."""
    from liftcore.fmi.mapping import FMUImportError
    from liftcore.fmi.twin import FMUTwin

    try:
        ft = FMUTwin(args.twin_fmu, args.mapping)
    except FMUImportError as exc:
        raise CommandError(f"--twin-fmu: {exc}") from None
    with ft:
        missing = ft.missing_outputs(needed)
    if missing:
        raise CommandError(f"--twin-fmu: the FMU (with mapping {ft.mapping.source}) gives no {', '.join(missing)}; "
                           f"map them in --mapping")


def twin_fmu_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--twin-fmu", metavar="FMU", help="an FMI 2.0 FMU (ME or CS, any tool's) as the twin instead "
                                                     "of the native one (see liftmon fmu check)")
    p.add_argument("--mapping", metavar="M", help="with --twin-fmu: mapping JSON of its variables to liftmon's")
    p.add_argument("--unsandboxed", action="store_true", help="with --twin-fmu: run it without the FMU sandbox "
                   "(where the sandbox cannot start here): only an FMU you trust")


def load_and_fault_options(p: argparse.ArgumentParser, fault_help: str) -> None:
    """The load and rail-fault options simulate and fmu share."""
    p.add_argument("--load", type=non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    p.add_argument("--load-offset", type=load_offset, default=(0.0, 0.0), metavar="X,Y",
                   help="load position on the car floor from its centre (m)")
    p.add_argument("--fault", type=fault_spec, action="append", metavar="SPEC", help=fault_help)


class SubcommandParser(argparse.ArgumentParser):
    """Every (sub)command's parser: options' defaults in their help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
