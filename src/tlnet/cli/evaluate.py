"""``tlnet eval``: KITTI 3D object evaluation of a result folder (AP_2D, AOS, AP_BEV, AP_3D, AP_LOC)."""

from __future__ import annotations

import argparse
import sys

_DESCRIPTION = """\
Evaluates KITTI-format results (one ID.txt per frame, 16 fields, score last) against
labels with the official KITTI object protocol (as in the devkit shipped with
AVOD/TLNet): AP_2D and AOS (2D IoU 0.7 Car / 0.5 Pedestrian, Cyclist), AP_BEV and AP_3D
(default IoU 0.7, 0.5, 0.3 for Car; 0.5, 0.25 otherwise), Easy / Moderate / Hard,
both AP|R11 (11 recall points, the metric of the TLNet paper) and AP|R40.

AP_LOC (TLNet's "Average Location Precision", NOT an official KITTI metric) is the
3D metric with the IoU test replaced by the distance d between the box centres
(x, y - h/2, z) of detection and ground truth: a pair matches when d < tau (strict);
pass 1 takes the highest-scoring detection within tau, pass 2 the nearest; classes,
Van/Person_sitting ignoring, difficulty filters, the detection min-height rule, the
41-point thresholds and R11/R40 are those of the 3D metric. Default tau: 2.0, 1.0,
0.5 m.

Frames are those of --split (default: every label file). A frame without a result
file counts as a frame with no detections (a warning; --strict makes it an error).
See docs/evaluation.md for the full protocol."""


def _float_list(option):
    def parse(text):
        try:
            vals = [float(t) for t in text.split(",") if t.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} needs comma-separated numbers, got {text!r}") from None
        if not vals:
            raise argparse.ArgumentTypeError(f"{option} needs at least one number")
        return vals
    return parse


def register(sub) -> None:
    p = sub.add_parser("eval", help="KITTI evaluation: AP_2D, AOS, AP_BEV, AP_3D (R11, R40) and AP_LOC",
                       description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--label-dir", required=True, help="ground-truth folder (label_2: ID.txt, 15 fields per line)")
    p.add_argument("--result-dir", required=True,
                   help="result folder (ID.txt, 16 fields, score last; or a folder with a data/ subfolder)")
    p.add_argument("--split", help="split file of frame ids (default: every label file in --label-dir)")
    p.add_argument("--classes", default="all",
                   help="comma-separated classes: Car, Pedestrian, Cyclist (default: all: every one of them the "
                        "labels hold; a table per class)")
    p.add_argument("--json", metavar="FILE", help="write the APs (percent) as JSON, written atomically")
    p.add_argument("--plots", metavar="DIR", help="write recall-precision curves (PNG) and the 41-point curves (CSV)")
    p.add_argument("--r40", action="store_true", help="print AP|R40 instead of AP|R11 (the JSON has both)")
    p.add_argument("--strict", action="store_true", help="a split frame without a result file is an error")
    p.add_argument("--iou-2d", type=_float_list("--iou-2d"), metavar="T[,T..]",
                   help="2D (and AOS) IoU thresholds for all classes (default 0.7 Car, 0.5 others)")
    p.add_argument("--iou-bev", type=_float_list("--iou-bev"), metavar="T[,T..]",
                   help="BEV IoU thresholds for all classes (default 0.7,0.5,0.3 Car; 0.5,0.25 others)")
    p.add_argument("--iou-3d", type=_float_list("--iou-3d"), metavar="T[,T..]",
                   help="3D IoU thresholds for all classes (default as --iou-bev)")
    p.add_argument("--loc-dist", type=_float_list("--loc-dist"), metavar="M[,M..]",
                   help="AP_LOC centre-distance thresholds in metres (default 2.0,1.0,0.5)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation import evaluate_folders, format_table, write_json

    classes = None if args.classes.strip().lower() == "all" else [c for c in args.classes.split(",") if c.strip()]
    result, curves = evaluate_folders(
        args.label_dir, args.result_dir, split=args.split, classes=classes, strict=args.strict,
        iou_2d=args.iou_2d, iou_bev=args.iou_bev, iou_3d=args.iou_3d, loc_dist=args.loc_dist,
        return_curves=True)
    meta = result["meta"]
    if meta["missing_result_files"]:
        print(f"tlnet eval: warning: {meta['missing_result_files']} of {meta['frames']} frames have no result "
              f"file (first: {meta['missing_result_ids'][0]}); counted as frames without detections",
              file=sys.stderr)
    if not meta["aos"].startswith("computed"):
        print(f"tlnet eval: warning: AOS {meta['aos']}", file=sys.stderr)
    print(format_table(result, r40=args.r40))
    if args.json:
        from ..provenance import collect, read_run

        # what evaluated what: this evaluation's code and command, and the run behind the results
        meta["provenance"] = collect()
        meta["run"] = read_run(args.result_dir)
        write_json(args.json, result)
    if args.plots:
        from ..evaluation.plots import write_curve_csvs, write_curve_plots

        write_curve_csvs(curves, args.plots)
        write_curve_plots(curves, args.plots)
    return 0
