"""``liftmon study`` and ``liftmon study-compare``: the model-sensor selection study (Figure 6)."""

from __future__ import annotations

import argparse
import json
import os

from liftcore.cli.common import CommandError, json_option, print_json

# --- study ------------------------------------------------------------------------------------------

#: The default condition of ``liftmon study``. The realistic condition (a real lift never matches
#: its model) aggregated over drawn lifts would be the better default if its findings did not depend
#: on which lifts were drawn; measured, they do (README, "Study conditions"): seeds 1-3 and 4-6 disagree
#: on findings 1, 2, 4 and 5 and on the first choice. So the default stays the exact-parameter study,
#: deterministic and comparable run to run, and the lifts are asked for explicitly.
DEFAULT_MISMATCH = "none"
DEFAULT_SEEDS: tuple[int, ...] = ()
DEFAULT_HELP = ("none, the exact-parameter study: the median over drawn lifts still changes its findings "
                "and first choice with the seed set, see README 'Study conditions'")


def parse_seeds(text: str) -> list[int]:
    """``N`` (seeds 1..N), ``K,L,...`` or ``K-L``."""
    try:
        text = text.strip()
        if "," in text:
            seeds = [int(v) for v in text.split(",") if v.strip()]
        elif "-" in text[1:]:
            a, b = text.split("-", 1)
            seeds = list(range(int(a), int(b) + 1))
        else:
            seeds = list(range(1, int(text) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N, K,L,... or K-L, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct seeds, at least one, got {text!r}")
    return seeds


def cmd_study(args: argparse.Namespace) -> int:
    from liftcore.estimation.family import ModelError
    from liftcore.physics.mismatch import Mismatch
    from liftcore.progress import study_progress
    from liftcore.study.condition import StudyCondition
    from liftcore.study.run import run_study

    progress, close_bar = study_progress()
    def split(text):
        return [v.strip() for v in text.split(",") if v.strip()] if text else None

    try:
        spec = args.mismatch if args.mismatch is not None else DEFAULT_MISMATCH
        mismatch = Mismatch.parse(spec, seed=args.mismatch_seed or 1, groups=args.mismatch_groups)
        seeds = None
        if args.mismatch_seeds is not None and args.mismatch_seed is not None:
            raise ValueError("give --mismatch-seed (one lift) or --mismatch-seeds (several), not both")
        if args.mismatch_seeds is not None:
            if not mismatch.active:
                raise ValueError("--mismatch-seeds needs a model mismatch (--mismatch nominal or a scale > 0)")
            seeds = args.mismatch_seeds
        elif args.mismatch_seed is None and args.mismatch is None and mismatch.active:
            seeds = list(DEFAULT_SEEDS)  # the default: the median of several drawn lifts
        condition = StudyCondition(args.preset, frame=args.frame, mismatch=mismatch)
        results = run_study(condition, args.out, models=split(args.models), sensors=split(args.sensors),
                            n_trips=args.trips, jobs=args.jobs, q0_basis=args.q0, seeds=seeds,
                            progress=progress)
    except (ModelError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    finally:
        close_bar()
    top = results["recommendation"][:3]
    if args.json:
        print_json({"condition": results["condition"]["label"], "pairs": len(results["pairs"]),
                     "seconds": results["seconds"], "recommendation": top,
                     "findings": [{"id": f["id"], "reproduced": f["reproduced"]} for f in results["findings"]],
                     "results": f"{args.out}/results.json", "report": f"{args.out}/report.html"})
        return 0
    print(f"study of {len(results['pairs'])} pairs in {results['seconds']:.0f} s ({results['condition']['label']}): "
          f"{args.out}/results.json, {args.out}/report.html")
    for r in top:
        print(f"  {r['rank']}. {r['model']} ({r['groups']}) + {r['sensors']}: {'; '.join(r['reasons'][:2])}")
    return 0


def cmd_study_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from liftcore.files import atomic_write_json, atomic_write_text
    from liftcore.study.findings import compare_studies
    from liftcore.study.report import comparison_report

    studies = []
    for d in args.studies:
        f = Path(d) / "results.json"
        if not f.exists():
            raise CommandError(f"{d} has no results.json (run liftmon study --out {d} first)")
        studies.append(json.loads(f.read_text()))
    comparison = compare_studies(studies)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "comparison.json", comparison)
    atomic_write_text(out / "comparison.html", comparison_report(comparison))
    if args.json:
        print_json(comparison)
        return 0
    for f in comparison["findings"]:
        print(f"({f['id']}) " + " | ".join(c["reproduced"] for c in f["conditions"]))
    print(f"{out}/comparison.json, {out}/comparison.html")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon study``."""
    from liftcore.physics.params import preset_names

    st = sub.add_parser("study", help="model-sensor selection study (the paper's Figure 6)",
                        description="Evaluate every applicable (model, sensor set) pair on synthetic "
                                    "trips: PBH condition, RMSE of the unknown inputs, covariance "
                                    "growth; write DIR/results.json and DIR/report.html. Resumable.")
    st.add_argument("--preset", required=True, choices=preset_names(), help="lift parameters of the study")
    st.add_argument("--models", help="comma-separated catalogue models (default: all)")
    st.add_argument("--sensors", help="comma-separated sensor sets (default: y1..y18)")
    st.add_argument("--trips", type=int, default=4, metavar="N", help="synthetic trips per pair")
    st.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                    help="worker processes (default: the number of CPUs)")
    st.add_argument("--out", required=True, metavar="DIR", help="output directory (resumes if it exists)")
    st.add_argument("--q0", choices=("magnitude", "engineered"), default="engineered",
                    help="Q0 of the automatic tuning: process noise on the unknown inputs (default), "
                         "or the paper's 1 %% of each state's magnitude (see liftcore.estimation.tuning)")
    st.add_argument("--mismatch", default=None, metavar="none|nominal|SCALE",
                    help="model mismatch: the synthetic lift's parameters and sensor calibration differ "
                         "from the estimator's by seeded draws within documented tolerances "
                         "(liftcore.physics.mismatch; nominal = scale 1); none: the estimator is exact "
                         f"(default: {DEFAULT_HELP})")
    st.add_argument("--mismatch-seed", type=int, default=None, metavar="N",
                    help="seed of the mismatch draw: one lift (an anecdote; see --mismatch-seeds)")
    st.add_argument("--mismatch-seeds", type=parse_seeds, default=None, metavar="N|K,L,...|K-L",
                    help="several drawn lifts: N (seeds 1..N), a list or a range; the study runs on each "
                         "and reports per pair the median over the lifts (with min/max), a pair flagged "
                         "if flagged on a majority; findings and recommendation from the median")
    st.add_argument("--mismatch-groups", metavar="G,...",
                    help="only these tolerance groups (masses, rope, support, drive, controller, sensors)")
    st.add_argument("--frame", choices=("as-built", "stiff"), default="as-built",
                    help="machine frame: the preset's, or 20x stiffer supports (same damping ratios)")
    json_option(st)
    st.set_defaults(func=cmd_study)


def register_compare(sub: argparse._SubParsersAction) -> None:
    """``liftmon study-compare``."""
    sc = sub.add_parser("study-compare", help="the paper's findings across several studies' conditions",
                        description="Read DIR/results.json of several studies (e.g. without and with model "
                                    "mismatch) and tabulate, per paper finding, whether each reproduces it.")
    sc.add_argument("studies", nargs="+", metavar="DIR", help="study output directories")
    sc.add_argument("--out", required=True, metavar="DIR", help="writes DIR/comparison.json and comparison.html")
    json_option(sc)
    sc.set_defaults(func=cmd_study_compare)
