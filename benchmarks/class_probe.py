"""What the refinement's classifier says on the true boxes: each labelled object of the
model's classes, fed to the refinement head as its own proposal.

    python benchmarks/class_probe.py --checkpoint C --data ROOT [--split val300] [--frames 80]
        [--bands 20,35] [--threads 1]

For every object of a class the checkpoint detects (moderate or easier, in the first
``--frames`` frames of the split), its exact 3D box is cropped as the refinement crops a
proposal (the same RoIAlign, stereo fusion, context crop and geometry inputs as the model's
config asks for), and the head's softmax is read. Prints, per true class and depth band,
the number of boxes, the mean probability of background and of each class, and how often
the most probable column is the true class. A head that has learnt a class calls its true
boxes that class: the ranking of detections cannot be better than what it says here, since
a proposal on an object is at best this box. Run it on training frames to ask whether the
head has fitted the class at all, and on val frames whether it generalises. No training;
a minute or two on one core.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from tlnet import provenance
from tlnet.data.dataset import KittiDataset
from tlnet.evaluation.kitti import objects_in_difficulty
from tlnet.inference import load_model
from tlnet.model.detector import make_input


def band_names(edges: list[float]) -> list[str]:
    """``[20, 35]`` -> ``['0-20 m', '20-35 m', '35+ m']``."""
    lows = [0.0] + edges
    return [f"{lo:g}-{hi:g} m" for lo, hi in zip(lows, edges)] + [f"{lows[-1]:g}+ m"]


def probe(model, cfg, ds, frames: int, edges: list[float]) -> dict:
    """(true class, depth band index) -> (n, C + 1) softmax rows of the refinement head on the
    exact boxes of the moderate-or-easier objects of the first ``frames`` frames of ``ds``."""
    classes = list(cfg.model.classes)
    rows: dict[tuple, list] = {}
    with torch.no_grad():
        for i in range(min(frames, len(ds))):
            frame = ds[i]
            feat = inp = None
            for c in classes:
                objs = frame.labels.of_type(c)
                keep = objects_in_difficulty(objs, "moderate")
                if not keep.any():
                    continue
                boxes = objs.boxes[keep]
                if inp is None:  # one backbone pass a frame, only for frames with objects
                    inp = make_input(frame, cfg.model)
                    _, feat, _ = model.features(inp)
                logits, _, _ = model.run_refine(*model.refine_features(feat, boxes, inp))
                prob = torch.softmax(logits.float(), 1).cpu().numpy()
                for p, b in zip(prob, np.searchsorted(edges, boxes[:, 2], side="right")):
                    rows.setdefault((c, int(b)), []).append(p)
    return {k: np.stack(v) for k, v in rows.items()}


def table(rows: dict, classes: list[str], edges: list[float]) -> list[str]:
    """Markdown lines: per true class and depth band (then all bands), the boxes, the mean
    probability of background and of each class, and the share whose argmax is the true class."""
    names = band_names(edges)
    cols = ["bg"] + list(classes)
    out = ["| true class, depth | boxes | " + " | ".join(f"p({c})" for c in cols) + " | argmax right |",
           "|---" * (len(cols) + 3) + "|"]
    for c in classes:
        per_band = [(name, rows[(c, b)]) for b, name in enumerate(names) if (c, b) in rows]
        if not per_band:
            continue
        for name, p in per_band + [("all", np.concatenate([p for _, p in per_band]))]:
            right = float(np.mean(p.argmax(1) == classes.index(c) + 1))
            out.append(f"| {c}, {name} | {len(p)} | " + " | ".join(f"{v:.2f}" for v in p.mean(0))
                       + f" | {100 * right:.0f} % |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--bands", default="20,35", help="depth band edges, metres (default 20,35)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    edges = [float(v) for v in args.bands.split(",") if v.strip()]
    model, cfg = load_model(args.checkpoint, "cpu")
    print(provenance.describe(model.precision))
    ds = KittiDataset(args.data, args.split, stereo=model.stereo)
    rows = probe(model, cfg, ds, args.frames, edges)
    print(f"{args.checkpoint} on the true boxes of {min(args.frames, len(ds))} {args.split} frames of {args.data} "
          "(moderate or easier)")
    print("\n".join(table(rows, list(cfg.model.classes), edges)))


if __name__ == "__main__":
    main()
