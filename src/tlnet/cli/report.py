"""``tlnet report``: Markdown tables of evaluated run folders, with what produced each row."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("report", help="Markdown tables (the paper's, per seed, per class) built from run folders",
                       description="Reads RUN/eval.json, RUN/provenance.json and RUN/config.json of each run folder "
                                   "and prints the paper's Car tables, mean +- std over seeds (folders named "
                                   "ROW_sSEED), every class at KITTI's thresholds, and the commit, threads, device, "
                                   "precision and command of each row.")
    p.add_argument("runs", nargs="+", help="run folders (each with eval.json)")
    p.add_argument("--r40", action="store_true", help="AP|R40 instead of AP|R11 (the paper's)")
    p.add_argument("--out", default=None, help="also write the report to this Markdown file")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..atomic import atomic_write_text
    from ..evaluation.report import build_report

    text = build_report(args.runs, "R40" if args.r40 else "R11")
    print(text)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    return 0
