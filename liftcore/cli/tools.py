"""``liftmon warmup`` (compile the models) and ``liftmon schema`` (the trip-log JSON Schema)."""

from __future__ import annotations

import argparse
import sys

from liftcore.cli.common import json_option, print_json


def cmd_warmup(args: argparse.Namespace) -> int:
    import time

    from liftcore.estimation.family import build_model
    from liftcore.physics import twin
    from liftcore.progress import progress_bar

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    from liftcore.monitoring import kernels

    steps = ([("twin", twin.warmup)] + [(m, lambda m=m: build_model(m)) for m in models]
             + [("KPI kernels", kernels.warmup)])
    t0 = time.perf_counter()
    seconds = {}
    with progress_bar(len(steps), "warmup", unit="model") as bar:
        for name, step in steps:
            bar.set_postfix_str(f"compiling {name}")
            t = time.perf_counter()
            step()
            seconds[name] = time.perf_counter() - t
            bar.update(1)
    total = time.perf_counter() - t0
    if args.json:
        print_json({"seconds": total, "models": seconds})
        return 0
    print(f"twin and estimation model{'s' if len(models) > 1 else ''} {', '.join(models)} ready in {total:.1f} s "
          f"(generated code and numba cache reused by later runs)")
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from liftcore.files import atomic_write_text
    from liftcore.trip.schema import schema_text

    text = schema_text()
    if args.output:
        atomic_write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon warmup`` and ``liftmon schema``."""
    w = sub.add_parser("warmup", help="generate and compile the twin and the default estimation model (numba cache)")

    w.add_argument("--models", default="x5np", metavar="M,...",
                   help="estimation models to compile besides the twin (catalogue names or groups)")
    json_option(w)
    w.set_defaults(func=cmd_warmup)

    sch = sub.add_parser("schema", help="print (or write) the JSON Schema of the trip-log format",
                         description="The versioned JSON Schema of a trip log's JSON form, generated from "
                                     "liftcore.trip (docs/trip-log.schema.json is its published copy).")
    sch.add_argument("-o", "--output", metavar="PATH", help="write it to PATH instead of stdout")
    sch.set_defaults(func=cmd_schema)
