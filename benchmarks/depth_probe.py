"""Does the model tell the right depth from a wrong one? Ground truths slid along their ray.

Usage:
    python benchmarks/depth_probe.py --checkpoint C --data ROOT [--split val] [--frames 200]
        [--shifts=-4,-3,-2,-1,-0.5,0,0.5,1,2,3,4] [--max-depth 50] [--plot depth_probe.png]

Every labelled Car of the frames (moderate or easier, nearer than ``--max-depth`` m) is moved along
the left camera's ray through its centre by each shift (metres of depth; the left image
of the box barely changes, its right image moves by the change of disparity), and the
trained model scores the moved box:

* ``refine p``: the refinement head's Car probability of the moved box taken as a
  proposal (mono and stereo): how sharply the detector's confidence peaks at the true
  depth. A model that reads depth well scores the true box highest.
* ``rpn p``: the RPN's objectness of the moved box taken as an anchor: the same question
  for the stage whose winners become the proposals.
* ``dz after``: median depth error of the moved box once the refinement head's
  regression is applied: 0 would be a head that brings every shifted box back; equal
  to the shift, a head that does not correct depth at all.
* ``dz aligned`` (stereo only): the same once the stereo depth alignment
  (:mod:`tlnet.model.alignment`, ``model.stereo_align``) has moved the regressed box, with
  the checkpoint's search settings, whether or not its config turns the step on.
* ``s rpn`` / ``s refine`` (stereo only): the mean over channels of the coherence s_i of
  the left/right RoI pair of the moved box, on the model's own RPN and refinement crops:
  TLNet's premise is that s_i is highest when the 3D box is where the object is.
* ``s image`` / ``r image`` (stereo only): the coherence on the input pixels themselves
  (the three colour channels, cropped on the refinement grid), with the model's variant
  and mean-centred (``official``, a correlation): whether the pair itself holds the depth
  signal at this resolution, whatever the backbone learnt.

Prints the means per shift and draws them (``--plot``). No training, a minute or two.
"""

from __future__ import annotations

import numpy as np
import torch

from tlnet import provenance
from tlnet.atomic import atomic_path
from tlnet.data.dataset import KittiDataset
from tlnet.geometry import slide_along_ray
from tlnet.evaluation.kitti import probe_frames
from tlnet.inference import load_model
from tlnet.model.anchors import decode_refine
from tlnet.model.coherence import coherence_scores
from tlnet.model.detector import make_input

import common  # benchmarks/ is on sys.path when run as a script


def slide(boxes: np.ndarray, P2: np.ndarray, dz) -> np.ndarray:
    """(N, 7) boxes moved along the left camera's ray through their bottom centre by ``dz`` metres of depth."""
    return slide_along_ray(boxes, P2, dz)


def parse_args(argv=None):
    ap = common.parser(__doc__)
    common.add_checkpoint(ap, required=True)
    common.add_data(ap)
    common.add_split(ap, "val")
    common.add_frames(ap, 200)
    ap.add_argument("--shifts", type=common.comma_list(float), default=[-4, -3, -2, -1, -0.5, 0, 0.5, 1, 2, 3, 4],
                    help="depth shifts in m (default -4,-3,-2,-1,-0.5,0,0.5,1,2,3,4; write --shifts=-4,...)")
    ap.add_argument("--max-depth", type=float, default=50.0, help="cars nearer than this (m; default 50)")
    ap.add_argument("--plot", default=None)
    common.add_threads(ap)
    return ap.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    provenance.use_threads(args.threads)
    shifts = args.shifts
    model, cfg = load_model(args.checkpoint, "cpu")
    print(provenance.describe(model.precision))
    stereo = model.stereo
    ds = KittiDataset(args.data, args.split, stereo=stereo)
    sums = {k: np.zeros(len(shifts)) for k in ("refine p", "rpn p", "s rpn", "s refine", "s image", "r image")}
    dz_after = [[] for _ in shifts]
    dz_aligned = [[] for _ in shifts]
    count = 0
    with torch.no_grad():
        for _, frame, gt in probe_frames(ds, args.frames, args.max_depth):
            inp = make_input(frame, cfg.model)
            images = inp.images.to(model.device)
            _, feat, _ = model.features(inp)
            rpn_map = model.rpn_map(feat)
            for k, dz in enumerate(shifts):
                boxes = slide(gt, frame.P2, dz)
                # one RoIAlign per stage: the same crops feed the head and, in stereo, s_i
                rois = model.project_rois(boxes, inp)
                refine_crops = model.roi_crops(feat, boxes, inp, "refine", rois)
                rpn_crops = model.roi_crops(rpn_map, boxes, inp, "rpn", rois)
                # under model.refine_geometry the head also reads the slid box's depth and RoI size
                # under model.refine_context the head also reads the grown crops
                head_in = (model.roi_features(feat, boxes, inp, "refine", rois) if cfg.model.refine_context
                           else model.fuse_crops(*refine_crops, "refine"))
                cls, box, ori = model.run_refine(head_in, model.geometry_inputs(boxes, inp, rois))
                sums["refine p"][k] += torch.softmax(cls, 1)[:, 1].sum().item()
                logits, _ = model.run_head(model.rpn, model.fuse_crops(*rpn_crops, "rpn"))
                sums["rpn p"][k] += torch.softmax(logits, 1)[:, 1].sum().item()
                refined = decode_refine(boxes, torch.cat([box, ori], 1).double().numpy(), cfg.model.orientation)
                dz_after[k].append(np.abs(refined[:, 2] - gt[:, 2]))
                if stereo:
                    dz_aligned[k].append(np.abs(model.align(refined, inp).boxes[:, 2] - gt[:, 2]))
                    image_crops = model.roi_crops(images, boxes, inp, "refine")
                    for name, (left, right), variant in (("s rpn", rpn_crops, cfg.model.coherence),
                                                         ("s refine", refine_crops, cfg.model.coherence),
                                                         ("s image", image_crops, cfg.model.coherence),
                                                         ("r image", image_crops, "official")):
                        sums[name][k] += coherence_scores(left, right, variant).mean(1).sum().item()
            count += len(gt)
    keys = ["refine p", "rpn p", "dz after"] + (["dz aligned", "s rpn", "s refine", "s image", "r image"]
                                                 if stereo else [])
    means = {k: sums[k] / max(count, 1) for k in keys if k in sums}
    means["dz after"] = np.array([np.median(np.concatenate(v)) if v else np.nan for v in dz_after])
    if stereo:
        means["dz aligned"] = np.array([np.median(np.concatenate(v)) if v else np.nan for v in dz_aligned])
    print(f"{args.checkpoint}: {cfg.model.mode}, {count} cars (moderate, z < {args.max_depth:g} m) of {min(args.frames, len(ds))} "
          f"{args.split} frames")
    print("| shift (m) | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for k, dz in enumerate(shifts):
        print(f"| {dz:+.1f} | " + " | ".join(f"{means[n][k]:.4f}" for n in keys) + " |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cols = min(3, len(keys))
        rows = -(-len(keys) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.7 * rows), squeeze=False)
        for ax in axes.flat[len(keys):]:
            ax.axis("off")
        for ax, name in zip(axes.flat, keys):
            ax.plot(shifts, means[name], "o-")
            ax.axvline(0.0, color="grey", lw=0.8)
            ax.set_xlabel("depth shift of the true box (m)")
            ax.set_title(name, fontsize=9)
        fig.suptitle(f"{cfg.model.mode}: {args.checkpoint}", fontsize=8)
        fig.tight_layout()
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
