"""Where each class's objects are lost: the recall of a trained model's stages.

    python benchmarks/stage_recall.py --checkpoint RUN/final.pt --data ROOT [--split val]
        [--frames N] [--threads N] [--set model.KEY=v ...]

For every moderate ground-truth object of the model's classes, the best bird's-eye IoU
(rotated, tlnet.geometry.iou_bev) reached by the boxes of each stage:

* ``pool``: every anchor of its class, before the objectness filter (the grid's reach);
* ``anchors``: the anchors that the front-view objectness keeps;
* ``proposals``: the RPN's top K after NMS, of every class (a multi-class model's proposals
  of other classes count too);
* ``refined``: every proposal after the refinement's regression for its class, before the
  final NMS, the score threshold and the stereo depth alignment (where the regression
  moves boxes away from their objects, this drops below ``proposals``);
* ``detections``: the final boxes labelled with its class, any score (what the final NMS
  and the score threshold leave, then aligned where ``model.stereo_align`` is on);
* ``dets >= 0.3``: those scoring at least 0.3.

The recall at an IoU is the fraction of objects whose best box reaches it. A stage mostly
loses objects the one before it had, but a box that is moved can also find one: an anchor
by the RPN's deltas, a proposal by the refinement's, a detection by the stereo depth
alignment. The IoUs are KITTI's BEV thresholds of each class (0.5 for all three; 0.7 for Car
too; 0.25 for Pedestrian and Cyclist; 0.3 for Car is TLNet's). Also
the mean number of boxes of each stage per frame. Inference-only overrides as ``tlnet infer
--set``. Choose nothing from these figures on the frames a final evaluation uses.
"""

from __future__ import annotations

import argparse

import numpy as np

from tlnet import provenance
from tlnet.data.dataset import KittiDataset
from tlnet.evaluation.kitti import objects_in_difficulty
from tlnet.geometry import iou_bev
from tlnet.inference import load_model
from tlnet.model.detector import make_input

STAGES = ("pool", "anchors", "proposals", "refined", "detections", "dets >= 0.3")
IOUS = {"Car": (0.3, 0.5, 0.7), "Pedestrian": (0.25, 0.5), "Cyclist": (0.25, 0.5)}
NEAR = 4.0  # m: a box whose centre is farther than this overlaps the object by IoU ~0 at most


def best_iou(gt: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(G,) best BEV IoU of each of ``gt`` (G, 7) with ``boxes`` (B, 7); only boxes within
    NEAR metres (x, z) of an object are measured, which makes a pool of 10^5 anchors cheap."""
    best = np.zeros(len(gt))
    if len(gt) == 0 or len(boxes) == 0:
        return best
    for g in range(len(gt)):
        near = np.flatnonzero(np.hypot(boxes[:, 0] - gt[g, 0], boxes[:, 2] - gt[g, 2]) < NEAR)
        if len(near):
            best[g] = iou_bev(gt[g:g + 1], boxes[near]).max()
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=100, help="first N frames of the split (0: all)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="inference-only model.KEY=value")
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    model, cfg = load_model(args.checkpoint, "cpu", args.overrides)
    classes = list(cfg.model.classes)
    print(provenance.describe(model.precision))
    ds = KittiDataset(args.data, args.split, stereo=cfg.model.mode == "stereo")
    n = len(ds) if args.frames <= 0 else min(args.frames, len(ds))
    best = {c: {s: [] for s in STAGES} for c in classes}
    counts = {s: 0 for s in ("pool", "anchors", "proposals", "refined", "detections")}
    for i in range(n):
        frame = ds[i]
        inp = make_input(frame, cfg.model)
        out = model.predict(inp)
        pool, _, _, pool_label = model.anchor_pool(inp)
        anchors, anchor_label = model.select_anchors(out["objectness"], inp, with_classes=True)
        counts["pool"] += len(pool)
        counts["anchors"] += len(anchors)
        counts["proposals"] += len(out["proposals"])
        counts["refined"] += len(out["refined_boxes"])
        counts["detections"] += len(out["boxes"])
        for k, c in enumerate(classes):
            objs = frame.labels.of_type(c)
            gt = objs.boxes[objects_in_difficulty(objs, "moderate")]
            if len(gt) == 0:
                continue
            own = out["labels"] == k
            strong = own & (out["scores"] >= 0.3)
            for stage, boxes in (("pool", pool[pool_label == k]), ("anchors", anchors[anchor_label == k]),
                                 ("proposals", out["proposals"]), ("refined", out["refined_boxes"][out["refined_labels"] == k]),
                                 ("detections", out["boxes"][own]),
                                 ("dets >= 0.3", out["boxes"][strong])):
                best[c][stage].append(best_iou(gt, boxes))
    print(f"{args.checkpoint} ({cfg.model.mode}, classes {','.join(classes)}), {n} frames of {args.split}; "
          f"moderate objects; boxes per frame: " + ", ".join(f"{s} {v / max(n, 1):.0f}" for s, v in counts.items()))
    print("| class | objects | BEV IoU | " + " | ".join(STAGES) + " | median best IoU (proposals) |")
    print("|---" * (len(STAGES) + 4) + "|")
    for c in classes:
        if not best[c]["pool"]:
            print(f"| {c} | 0 | - |" + " - |" * (len(STAGES) + 1))
            continue
        arr = {s: np.concatenate(v) for s, v in best[c].items()}
        for t in IOUS[c]:
            cells = " | ".join(f"{100 * np.mean(arr[s] >= t):.1f} %" for s in STAGES)
            print(f"| {c} | {len(arr['pool'])} | {t:g} | {cells} | {np.median(arr['proposals']):.3f} |")


if __name__ == "__main__":
    main()
