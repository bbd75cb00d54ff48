"""The NMS and box voting after the stereo alignment, scanned offline on stored detections.

Usage:
    tlnet infer --checkpoint RUN/final.pt --data ROOT --split val300 --out KEEP \\
        --set model.stereo_align=true --set model.align_nms_iou=1      # keeps every aligned box
    python benchmarks/post_align.py --data ROOT --split val300 --results KEEP \\
        [--nms 0.5,0.01] [--vote 0,0.3,0.5] [--classes Car,Pedestrian]

With ``align_nms_iou=1`` the detector writes every aligned box with its aligned score, before
the second NMS. This script then applies, per frame and per class, what
``model.align_nms_iou=N`` and ``model.align_vote_iou=V`` do in the detector (the same function,
``tlnet.model.postprocess.after_alignment``) for every pair (N, V), projects
the voted boxes into the left image again, and prints AP_3D and AP_BEV, moderate, R40 (R11).
Without voting the rows are exactly those of a full inference run at that NMS. The result
files hold two decimals, so a voted box's 2D box (which decides its difficulty) can differ
from a full run's by a rounding; confirm the chosen pair with ``tlnet infer --set``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from PIL import Image

from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import Objects, read_labels
from tlnet.errors import TLNetError
from tlnet.evaluation import evaluate
from tlnet.inference import to_objects
from tlnet.model.postprocess import after_alignment


def post_align(det: Objects, P2: np.ndarray, image_size, nms_iou: float, vote_iou: float) -> Objects:
    """One frame's detections (every aligned box) after the NMS at ``nms_iou`` (1: none) and
    box voting at ``vote_iou`` (0: none), per class, best score first, as the detector does."""
    if not len(det):
        return det
    names = sorted(set(det.types))
    labels = np.array([names.index(t) for t in det.types])
    scores = np.asarray(det.score, np.float64)
    order, kept = after_alignment(det.boxes, scores, labels, nms_iou, vote_iou)
    if vote_iou <= 0:
        return det.select(order)  # the boxes as written, 2D boxes included
    # a voted box's 2D box is its projection, as the detector writes it
    return to_objects(kept, scores[order], P2, image_size, [names[k] for k in labels[order]])


def scan(gts: list, dets: list, calibs: list, sizes: list, nms: list, votes: list, classes: tuple) -> dict:
    """{(nms, vote): evaluate(...)} of every pair."""
    out = {}
    for n in nms:
        for v in votes:
            fixed = [post_align(d, P2, size, n, v) for d, P2, size in zip(dets, calibs, sizes)]
            out[(n, v)] = evaluate(gts, fixed, classes)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--results", required=True, help="results of an aligned inference with align_nms_iou=1")
    ap.add_argument("--split", default="val")
    ap.add_argument("--nms", default="0.5,0.01", help="align_nms_iou values (1: none)")
    ap.add_argument("--vote", default="0,0.3,0.5", help="align_vote_iou values (0: none)")
    ap.add_argument("--classes", default="Car")
    args = ap.parse_args()
    classes = tuple(args.classes.split(","))
    try:
        ds = KittiDataset(args.data, args.split)
        gts = [ds.labels(fid) for fid in ds.ids]
        dets = [read_labels(f"{args.results}/{fid}.txt", require_score=True) for fid in ds.ids]
        calibs = [ds.calib(fid).P["P2"] for fid in ds.ids]
    except TLNetError as exc:  # a missing or malformed file: one line that names it
        sys.exit(f"post_align.py: {exc}")
    sizes = [Image.open(ds.path("image_2", fid, ".png")).size for fid in ds.ids]
    res = scan(gts, dets, calibs, sizes, [float(x) for x in args.nms.split(",")],
               [float(x) for x in args.vote.split(",")], classes)
    print(f"{len(ds)} frames of {args.split}, moderate, R40 (R11)")
    for cls in classes:
        ious = ("0.3", "0.5") if cls == "Car" else ("0.25", "0.5")
        cols = [f"AP_3D@{i}" for i in ious] + [f"AP_BEV@{i}" for i in ious]
        print(f"{cls}: align_nms_iou / align_vote_iou | " + " | ".join(cols))
        for (n, v), r in res.items():
            vals = [r[cls][m][i] for m in ("3d", "bev") for i in ious]
            print(f"  {n:g} / {v:g} | " + " | ".join(f"{x['R40']['moderate']:.2f} ({x['R11']['moderate']:.2f})"
                                                      for x in vals))


if __name__ == "__main__":
    main()
