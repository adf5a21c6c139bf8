"""``liftmon calibrate`` and ``liftmon whatif``: an installation's twin from commissioning trips,
and a maintenance action's predicted effect."""

from __future__ import annotations

import argparse
import json
import sys

from liftcore.cli.common import CommandError, fault_spec, non_negative


def calibration_text(twin) -> str:
    """The fit of ``liftmon calibrate`` as text: mu_eq per rail and segment, the drive, fit, verdict."""
    rec = twin.calibration
    cab, drive = rec["cabin"], rec["drive"]

    def pm(est, fmt=".4f"):
        if not est:
            return "-"
        std = est.get("std")
        std_fmt = fmt if fmt == ".4f" else ".2g"
        return (f"{est['value']:{fmt}} +- {std:{std_fmt}}" if std is not None
                else f"{est['value']:{fmt}} (not identified)")

    lines = [f"calibration of a {twin.preset} twin from {len(rec['source_trips'])} trip(s): "
             + ", ".join(f"{t['trip_id']} ({t['load_kg']:g} kg, {t['directions']}, {t['travel_m']:.2f} m)"
                         for t in rec["source_trips"])]
    lines.append("cabin rails, mu_eq per segment (bottom first):")
    for row in cab.get("segments") or []:
        if not row["passed"]:
            lines.append(f"  segment {row['segment']}: not passed (slid {row['cover_m']:.2f} m), keeps "
                         f"{twin.mu['cabin-left'][row['segment']]:.4f}")
            continue
        split = "" if row["separable"] else "  (left/right not separable: both get the mean)"
        lines.append(f"  segment {row['segment']}: cabin-left {pm(row['cabin-left'])}  "
                     f"cabin-right {pm(row['cabin-right'])}{split}")
    lines.append("counterweight rails, mu_eq per segment (mean of cw-left and cw-right):")
    for row in drive.get("cw_segments") or []:
        lines.append(f"  segment {row['segment']}: {pm(row['mean'])}")
    lines.append("drive and masses:")
    for key, label, fmt in (("torque_per_logged_ampere", "torque per logged ampere (N m/A)", ".5g"),
                            ("bearing_damping", "bearing damping (N m s/rad)", ".4g"),
                            ("total_inertia", "inertia at the sheave J_r + m_cw r^2 (kg m^2)", ".4g"),
                            ("rotor_inertia", "rotor inertia (kg m^2)", ".4g"),
                            ("counterweight_effective_mass", "counterweight effective mass (kg)", ".5g"),
                            ("constant_torque", "constant torque C (N m)", ".5g")):
        lines.append(f"  {label}: {pm(drive.get(key), fmt)}")
    volt = drive.get("voltage") or {}
    for key, label, fmt in (("resistance", "stator resistance, logged amperes (Ohm)", ".4g"),
                            ("inductance_q", "q inductance, logged amperes (H)", ".4g"),
                            ("voltage_scale", "scale of the logged voltages", ".5f")):
        if volt.get(key):
            lines.append(f"  {label}: {pm(volt.get(key), fmt)}")
    lines.append(f"  tension cell gain: {pm(cab.get('tension_gain'), '.5f')}")
    lines.append(f"  cabin mass (kg): {pm(cab.get('cabin_mass'), '.5g')}")
    fit = cab.get("fit") or {}
    if fit:
        lines.append(f"fit: cabin force balance rms {fit['rms_N']:.3g} N (R^2 {fit['r2']:.6f}, "
                     f"{fit['samples']} samples); sheave torque balance rms {drive['fit']['rms_Nm']:.3g} N m "
                     f"(R^2 {drive['fit']['r2']:.6f})")
    ver = rec["verdict"]
    lines.append("verdict: " + ("activated" if ver["activate"] else "NOT activated"))
    lines += [f"  - {r}" for r in ver["reasons"]]
    return "\n".join(lines)


def cmd_calibrate(args: argparse.Namespace) -> int:

    from liftcore.calibration.calibrate import calibrate
    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.twin_file import Twin
    from liftcore.trip.codecs import load_trip
    from liftcore.trip.triplog import TripLogError

    logs = []
    for path in args.trips:
        try:
            logs.append(load_trip(path))
        except (TripLogError, OSError) as exc:
            raise CommandError(f"cannot use trip log {path!r}: {exc}") from None
    try:
        prior = Twin.load(args.twin) if args.twin else None
        twin = calibrate(logs, args.preset, prior=prior)
    except CalibrationError as exc:
        raise CommandError(str(exc)) from None
    assert twin.calibration is not None  # calibrate() records its fit
    active = twin.calibration["verdict"]["activate"]
    if active:
        twin.save(args.output)
    if args.json:
        json.dump({**twin.to_dict(), "output": args.output if active else None}, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(calibration_text(twin))
        print(f"wrote {args.output}" if active else f"{args.output} not written: the fit is not activated")
    return 0 if active else 1


def cmd_whatif(args: argparse.Namespace) -> int:

    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.twin_file import Twin
    from liftcore.calibration.whatif import parse_action, whatif

    try:
        twin = Twin.load(args.twin)
        actions = [parse_action(a) for a in args.action]
        result = whatif(twin, actions, extra_faults=args.fault or (), load_kg=args.load)
    except (CalibrationError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    edges = result["bin_edges_m"]
    print(f"what-if on the {twin.preset} twin at {args.load:g} kg: " + ", ".join(args.action))
    for direction, d in result["directions"].items():
        print(f"{direction}: predicted cabin friction (N) per height bin, before -> after (change)")
        for k, (b, a, c) in enumerate(zip(d["before_N"], d["after_N"], d["change_N"])):
            if b is None:
                continue
            print(f"  {edges[k]:7.2f}-{edges[k + 1]:<7.2f} m  {b:9.2f} -> {a:9.2f}  ({c:+.2f})")
        if d["max_change_N"] is not None:
            print(f"  largest change {d['max_change_N']:+.2f} N at {d['max_change_height_m']:.2f} m, "
                  f"rms {d['rms_change_N']:.2f} N")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon calibrate`` and ``liftmon whatif``."""
    from liftcore.physics.params import preset_names

    c = sub.add_parser("calibrate", help="calibrate an installation's twin from commissioning trips",
                       description="Fit mu_eq per rail segment, the drive's torque scale and losses, the "
                                   "tension cell's gain and the masses from commissioning trips (rope "
                                   "tension, cabin acceleration and position; known loads; both "
                                   "directions). Prints the fit with uncertainties and a verdict; writes "
                                   "the twin only when the fit is activated (exit status 1 otherwise).")
    c.add_argument("trips", nargs="+", metavar="TRIPS", help="commissioning trip logs (.parquet, .csv, .json)")
    c.add_argument("--preset", required=True, choices=preset_names(), help="the installation's preset (its nominal lift)")
    c.add_argument("--twin", metavar="TWIN.json", help="prior twin (default: the preset)")
    c.add_argument("-o", "--output", required=True, metavar="TWIN.json", help="the calibrated twin")
    c.add_argument("--json", action="store_true", help="print the twin and its fit as JSON")
    c.set_defaults(func=cmd_calibrate)

    w = sub.add_parser("whatif", help="predict a maintenance action's effect on the friction profile",
                       description="Simulate maintenance actions on the installation's twin and print "
                                   "the predicted cabin friction against height, before and after, per "
                                   "direction.")
    w.add_argument("--twin", required=True, metavar="TWIN.json", help="the installation's twin")
    w.add_argument("--action", required=True, action="append", metavar="ACTION",
                   help="repeatable: realign:HEIGHT[:RAIL] (remove the misalignment of that joint) or "
                        "mu:RAIL:SEGMENT:VALUE (a segment's new mu_eq; segment 0 is the bottom one)")
    w.add_argument("--fault", type=fault_spec, action="append", metavar="SPEC",
                   help="a fault the twin does not hold yet (e.g. the KPI's diagnosis), as for simulate")
    w.add_argument("--load", type=non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    w.add_argument("--json", action="store_true", help="print the result as JSON")
    w.set_defaults(func=cmd_whatif)

