"""``liftmon lift check FILE``: a lift type's datasheet, and the parameters liftmon derives from it."""

from __future__ import annotations

import argparse

from liftcore.cli.common import CommandError, json_option, print_json


def cmd_lift_check(args: argparse.Namespace) -> int:
    from liftcore.physics import datasheet

    try:
        lift = datasheet.load(args.file) if not args.builtin else datasheet.builtin(args.file)
    except FileNotFoundError:
        raise CommandError(f"no such datasheet: {args.file}") from None
    except (datasheet.DatasheetError, KeyError) as exc:
        raise CommandError(f"{args.file}: {exc}") from None
    rows = lift.table()
    if args.json:
        print_json({"name": lift.name, "landings_m": list(lift.landings), "parameters": rows})
        return 0
    counts = {k: sum(r["source"] == k for r in rows) for k in ("datasheet", "derived", "typical", "override")}
    print(f"{lift.name}: {len(rows)} parameters, {len(lift.landings)} landings "
          f"{lift.landings[0]:g}..{lift.landings[-1]:g} m; "
          + ", ".join(f"{n} {k}" for k, n in counts.items() if n))
    width = max(len(r["parameter"]) for r in rows)
    for r in rows:
        print(f"  {r['parameter']:<{width}}  {r['value']:>12.6g} {r['unit']:<9} {r['source']:<9} {r['how']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon lift check``."""
    from liftcore.physics.datasheet import builtin_names

    p = sub.add_parser("lift", help="lift types from their datasheets (check FILE)",
                       description="A lift type is a datasheet file (TOML, liftcore.physics.datasheet); liftmon "
                                   "derives the full parameter set from it.")
    psub = p.add_subparsers(dest="lift_action", metavar="check", required=True)
    c = psub.add_parser("check", help="derive a datasheet's parameters and print each with its source",
                        description="Read a lift type's datasheet, check it (missing, unknown, out-of-range and "
                                    "inconsistent fields are refused, naming the field) and print every derived "
                                    "parameter with its value, unit and source (datasheet, derived, typical, "
                                    "override). Exit status 0 if the datasheet describes a lift liftmon models.")
    c.add_argument("file", metavar="FILE", help="the datasheet (.toml), or with --builtin a shipped lift type's name")
    c.add_argument("--builtin", action="store_true", help="FILE names a lift type shipped with liftmon (liftcore/physics/lift_types/: "
                                                          + ", ".join(builtin_names()) + ")")
    json_option(c)
    c.set_defaults(func=cmd_lift_check)
