"""Accuracy and cost of inference-only settings on a trained checkpoint.

Usage:
    python benchmarks/inference_settings.py --checkpoint RUN/final.pt --data ROOT [--split val]
        [--frames N] [--threads N] [--classes Car,...] [--set model.key=v ...]
        --variant "name:model.key=v,model.key=v" [--variant ...]

Every variant (plus ``default``, the checkpoint's own settings and those of ``--set``, which
every variant starts from) runs over the same
frames: mean ms/frame of ``model.predict``, the backbone forward timed separately on the
same inputs (its share is what the rest costs), mean anchors into the RPN, and
AP_3D at IoU 0.3 and 0.5, AP_BEV at IoU 0.5 (R11 and R40) and AP_LOC at 1 m, moderate R11 unless
said, of each class of
``--classes`` (Car; for Pedestrian and Cyclist KITTI's lower IoU 0.25 replaces 0.3), one row
each. Only keys listed in
``tlnet.config.INFERENCE_KEYS`` may change, as with ``tlnet infer --set``. Choose settings
on frames the final evaluation does not use (e.g. another ``tlnet synth --seed``).
"""

from __future__ import annotations

import argparse
from collections import namedtuple
from collections.abc import Sequence

import numpy as np

from tlnet import provenance
from tlnet.config import apply_inference_overrides, config_from_dict
from tlnet.data.dataset import KittiDataset
from tlnet.evaluation import evaluate
from tlnet.inference import load_model, to_objects
from tlnet.model.detector import make_input

from inference_cost import time_frames  # benchmarks/ is on sys.path when run as a script


# what scoring a frame's detections needs of it; the images and inputs are not kept (holding
# 400 frames' inputs, the script reached 8.5 GB beside two trainings and was killed for memory)
Scored = namedtuple("Scored", "labels P2 image_size")


class LazyInputs(Sequence):
    """The model inputs of frames 0..n-1 of a dataset, built anew on each access."""

    def __init__(self, ds, n: int, cfg):
        self.ds, self.n, self.cfg = ds, n, cfg

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return make_input(self.ds[i], self.cfg)


def parse_variant(text: str) -> tuple:
    name, _, items = text.partition(":")
    return name, [s for s in items.split(",") if s]


def low_iou(cls: str) -> str:
    """The lower of the two IoUs the evaluator scores a class at (tlnet.evaluation)."""
    return "0.3" if cls == "Car" else "0.25"


def run_variant(model, frames, inputs, overrides, base_cfg, classes=("Car",)) -> dict:
    """One variant over the frames: {class: {"ms", "outside", "anchors", "3d03", "3d", "bev",
    "loc"}} ("3d03" at the class's lower IoU, :func:`low_iou`)."""
    cfg = config_from_dict(base_cfg.to_dict())
    apply_inference_overrides(cfg, overrides)
    model.cfg = cfg.model
    total, backbone, outs = time_frames(model, inputs)
    anchors = [out["num_anchors"] for out in outs]
    dets = [to_objects(out["boxes"], out["scores"], frame.P2, frame.image_size,
                       [cfg.model.classes[k] for k in out["labels"]]) for frame, out in zip(frames, outs)]
    result = evaluate([f.labels for f in frames], dets, classes=tuple(classes))
    tot, bb = float(np.mean(total)), float(np.mean(backbone))
    out = {}
    for cls in classes:
        ap = result[cls]
        out[cls] = {"ms": 1000 * tot, "outside": 100 * (tot - bb) / tot, "anchors": float(np.mean(anchors)),
                    "3d03": ap["3d"][low_iou(cls)]["R11"]["moderate"], "3d": ap["3d"]["0.5"]["R11"]["moderate"],
                    "bev": ap["bev"]["0.5"]["R11"]["moderate"],
                    "bev40": ap["bev"]["0.5"]["R40"]["moderate"], "loc": ap["loc"]["1.0"]["R11"]["moderate"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=0, help="first N frames of the split (0: all)")
    ap.add_argument("--variant", action="append", default=[], help='"name:model.key=v,model.key=v"')
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    ap.add_argument("--classes", default="Car", help="comma-separated classes scored (of the model's classes)")
    ap.add_argument("--set", action="append", default=[], dest="base",
                    help="model.key=v every variant (and default) starts from")
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    model, cfg = load_model(args.checkpoint, "cpu")
    classes = [c for c in args.classes.split(",") if c]
    if not classes or any(c not in cfg.model.classes for c in classes):
        ap.error(f"--classes {args.classes}: the checkpoint's classes are {', '.join(cfg.model.classes)}")
    ds = KittiDataset(args.data, args.split, stereo=cfg.model.mode == "stereo")
    n = len(ds) if args.frames <= 0 else min(args.frames, len(ds))
    frames = [Scored(f.labels, f.P2, f.image_size) for f in (ds[i] for i in range(n))]
    inputs = LazyInputs(ds, n, cfg.model)
    print(provenance.describe(model.precision))
    print(f"{args.checkpoint} ({cfg.model.mode}), {n} frames of {args.split}")
    print("| variant | settings | class | ms/frame | outside backbone | anchors | AP_3D@0.3 (Car) or @0.25 | "
          "AP_3D@0.5 | AP_BEV@0.5 | AP_BEV@0.5 R40 | AP_LOC@1m |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    if args.base:
        print(f"every row also: {' '.join(args.base)}")
    for name, overrides in [("default", [])] + [parse_variant(v) for v in args.variant]:
        for cls, r in run_variant(model, frames, inputs, args.base + overrides, cfg, classes).items():
            print(f"| {name} | {' '.join(overrides) or '-'} | {cls} | {r['ms']:.1f} | {r['outside']:.1f} % | "
                  f"{r['anchors']:.0f} | {r['3d03']:.2f} | {r['3d']:.2f} | {r['bev']:.2f} | {r['bev40']:.2f} | {r['loc']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
