"""``tlnet demo``: the newcomer's path, from nothing to a mono-vs-stereo report."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("demo", help="generate synthetic scenes, train mono and stereo, evaluate, write a report",
                       description="Runs the whole pipeline on synthetic stereo scenes (no KITTI, no GPU needed) "
                                   "and writes OUT/report.md with the paper's tables, curves and pictures. "
                                   "Finished steps are reused; --force starts over.")
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--frames", type=int, default=240, help="synthetic frames, half train / half val (default: 240)")
    p.add_argument("--seed", type=int, default=0,
                   help="seeds the synthetic scenes and the trainings (default 0): seeds 0, 1, 2 are three seeds")
    p.add_argument("--minutes", type=float, default=10.0,
                   help="size the schedule so that the whole demo ends within this many minutes on this machine "
                        "(default 10; its steps are measured first); a resumed demo keeps its plan (OUT/plan.json)")
    p.add_argument("--iterations", type=_iterations, default=None, metavar="N[,M]",
                   help="train the first (base) mono model N iterations instead, and mono and stereo M each from "
                        "it (default M = N): replays a recorded plan (its report says which) exactly on any "
                        "machine")
    p.add_argument("--force", action="store_true", help="delete OUT and start over")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override the demo preset, e.g. --set train.stage_iters=50,50,100,20")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _iterations(text: str) -> tuple:
    """'N' or 'N,M' -> (N, M or None)."""
    import argparse

    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        counts = []
    if len(counts) not in (1, 2) or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"expected N or N,M (iterations >= 1), got {text!r}")
    return counts[0], (counts[1] if len(counts) == 2 else None)


def run(args) -> int:
    from ..demo import paper_tables, run_demo
    from ..evaluation.report import r40_line

    if args.minutes <= 0:
        from ..errors import TLNetError
        raise TLNetError("--minutes must be > 0")
    base, fine = args.iterations if args.iterations is not None else (None, None)
    res = run_demo(args.out, args.frames, args.seed, args.force, not args.no_progress, args.overrides,
                   minutes=args.minutes, iterations=base, fine_iterations=fine)
    print("\nCar, synthetic val split, AP|R11 (easy / moderate / hard)\n")
    print(paper_tables(res["results"]))
    # R11 alone flatters a barely trained row (its first recall point): the KITTI server's R40 too
    print("\n" + r40_line(res["results"]) + " (every R40 table: the report)")
    print(f"\nreport: {res['report']} ({res['seconds']:.0f} s)")
    return 0
