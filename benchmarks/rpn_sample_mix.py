"""What the RPN (or the refinement) trains on: each class's share of a trained model's mini-batch.

    python benchmarks/rpn_sample_mix.py --checkpoint RUN/final.pt --data ROOT [--split train]
        [--frames 40] [--threads N] [--set model.rpn_sample_per_class=false ...] [--stage refine]

For the first N frames of the split, the anchors the model's objectness keeps, matched to
the ground truth as in training (``TLNet.match_rpn``), and one
mini-batch drawn as the training's RPN step draws it (``TLNet.sample_rpn``, seeded per
frame). Prints per class and per frame: the ground truths, the anchors kept, their
positives and negatives, and the positives and negatives of the mini-batch. ``--set``
takes any model setting (not only inference ones): the draw of another sampling rule on
the same anchors.

``--stage refine``: the refinement's training boxes instead, as stage 3 makes them
(``TLNet.match_refine``): the RPN's proposals on every kept anchor, the ground truths and
their ``refine_gt_copies``, matched to any class's ground truth. Per class (the class of the
matched ground truth): positives among the proposals, positives among the truths and their
copies, the positives of the mini-batch, and the near misses: negatives (of all the boxes,
not only the mini-batch's) at IoU >= 0.25 with a ground truth of the class, crops that show
most of the object but train as background; and the centred negatives: negatives whose
bird's-eye-view centre lies within 0.3 m of an object of the class, whatever their IoU (a
box of the wrong size or turned the wrong way on the object). The mini-batch's negatives
have no class and are counted once.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from tlnet import provenance
from tlnet.config import apply_override, refine_iou_small, validate
from tlnet.data.dataset import KittiDataset
from tlnet.inference import load_model
from tlnet.model.anchors import iou_bev_axis_aligned, to_axis_aligned
from tlnet.model.detector import make_input
from tlnet.model.matching import sample

COLUMNS = ("objects", "anchors", "positives", "negatives", "batch positives", "batch negatives")
REFINE_COLUMNS = ("objects", "positive proposals", "positive truths and copies", "batch positives",
                  "near-miss negatives", "centred negatives", "batch negatives (all classes)")
NEAR_MISS_IOU = 0.25  # a negative this close to a ground truth shows most of the object
CENTRED_RADIUS = 0.3  # metres: a negative whose BEV centre is this near an object's is centred on it


def refine_counts(model, inp, anchors, labels, feat, rng) -> np.ndarray:
    """(classes, 6) counts of REFINE_COLUMNS for one frame, the refinement's training draw."""
    m = model.cfg
    props = model.training_proposals(anchors, labels, model.project_rois(anchors, inp), model.rpn_map(feat), inp)
    boxes, pos, neg, best = model.match_refine(props, inp.gt_boxes, rng, inp.gt_labels)
    p, q = sample(pos, neg, m.refine_batch, m.refine_pos_fraction, rng)
    cls = inp.gt_labels[best] if len(inp.gt_boxes) else np.full(len(boxes), -1)
    near = np.zeros(len(boxes), bool)
    centred = np.zeros((len(boxes), len(m.classes)), bool)
    if len(inp.gt_boxes) and len(boxes):
        iou = iou_bev_axis_aligned(to_axis_aligned(boxes), to_axis_aligned(inp.gt_boxes))
        near = neg & (iou[np.arange(len(boxes)), best] >= NEAR_MISS_IOU)
        # (N, G) BEV centre distances: a negative counts once per class it is centred on
        d = np.hypot(boxes[:, None, 0] - inp.gt_boxes[None, :, 0], boxes[:, None, 2] - inp.gt_boxes[None, :, 2])
        for k in range(len(m.classes)):
            mine = inp.gt_labels == k
            centred[:, k] = neg & (d[:, mine] <= CENTRED_RADIUS).any(axis=1) if mine.any() else False
    from_rpn = np.arange(len(boxes)) < len(props)
    return np.array([[(inp.gt_labels == k).sum(), (pos & from_rpn & (cls == k)).sum(),
                      (pos & ~from_rpn & (cls == k)).sum(), (cls[p] == k).sum(), (near & (cls == k)).sum(),
                      centred[:, k].sum(), len(q)] for k in range(len(m.classes))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="model.KEY=value")
    ap.add_argument("--stage", default="rpn", choices=("rpn", "refine"))
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    model, cfg = load_model(args.checkpoint, "cpu", [])
    for item in args.overrides:
        apply_override(cfg, item)
    validate(cfg)
    model.cfg = m = cfg.model
    ds = KittiDataset(args.data, args.split, stereo=m.mode == "stereo")
    n = min(args.frames, len(ds))
    columns = COLUMNS if args.stage == "rpn" else REFINE_COLUMNS
    tot = np.zeros((len(m.classes), len(columns)))
    for i in range(n):
        inp = make_input(ds[i], m)
        with torch.no_grad():
            _, feat, obj = model.features([inp])
            prob = torch.softmax(obj[0].float(), 0)[1].cpu().numpy()
            anchors, labels = model.select_anchors(prob, inp, with_classes=True)
            if args.stage == "refine":
                if len(anchors):
                    tot += refine_counts(model, inp, anchors, labels, feat, np.random.default_rng(i))
                continue
        pos, neg, _ = model.match_rpn(anchors, labels, inp.gt_boxes, inp.gt_labels)
        p, q = model.sample_rpn(pos, neg, labels, np.random.default_rng(i))
        for k in range(len(m.classes)):
            mine = labels == k
            tot[k] += [(inp.gt_labels == k).sum(), mine.sum(), (pos & mine).sum(), (neg & mine).sum(),
                       (labels[p] == k).sum(), (labels[q] == k).sum()]
    if args.stage == "rpn":
        print(f"{args.checkpoint}: {n} frames of {args.split}, rpn_batch {m.rpn_batch}, rpn_pos_fraction "
              f"{m.rpn_pos_fraction}, rpn_sample_per_class {m.rpn_sample_per_class}; per frame:")
    else:
        print(f"{args.checkpoint}: {n} frames of {args.split}, refinement: refine_batch {m.refine_batch}, "
              f"refine_pos_iou {m.refine_pos_iou}, small classes' (pos, neg) {refine_iou_small(m)}, "
              f"add_gt_proposals {m.add_gt_proposals}, refine_gt_copies {m.refine_gt_copies}, "
              f"refine_centre_radius {m.refine_centre_radius}; per frame:")
    print("| class | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for k, c in enumerate(m.classes):
        print(f"| {c} | " + " | ".join(f"{v / max(n, 1):.1f}" for v in tot[k]) + " |")


if __name__ == "__main__":
    main()
