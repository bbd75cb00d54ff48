"""Inference cost per frame on this machine: total, backbone forward, and the share outside it.

Usage:
    python benchmarks/inference_cost.py --data ROOT [--split val] [--frames 20]
        [--checkpoint RUN/final.pt | --preset cpu --mode stereo]

With --checkpoint the trained model is timed (its objectness map decides how many
anchors reach the RPN); without it a freshly initialised model of the preset is timed,
where max_anchors caps the anchor count (a worst case for the RoI stages).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.inference import load_model
from tlnet.model.detector import TLNet, make_input


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--checkpoint")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--mode", default="stereo", choices=("mono", "stereo"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    if args.checkpoint:
        model, cfg = load_model(args.checkpoint, "cpu")
    else:
        cfg = make_config(args.preset, args.overrides, mode=args.mode)
        torch.manual_seed(0)
        model = TLNet(cfg.model).eval()
    ds = KittiDataset(args.data, args.split, stereo=cfg.model.mode == "stereo", with_labels=False)
    frames = [ds[i] for i in range(min(args.frames, len(ds)))]
    inputs = [make_input(f, cfg.model) for f in frames]
    with torch.inference_mode():
        model.predict(inputs[0])  # warm-up
        total, backbone, anchors = [], [], []
        for inp in inputs:
            t0 = time.perf_counter()
            model.backbone(inp.images)
            t1 = time.perf_counter()
            out = model.predict(inp)
            t2 = time.perf_counter()
            backbone.append(t1 - t0)
            total.append(t2 - t1)
            anchors.append(out["num_anchors"])
    tot, bb = float(np.mean(total)), float(np.mean(backbone))
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}")
    print(f"preset {cfg.preset}, mode {cfg.model.mode}, input {cfg.model.image_width}x{cfg.model.image_height}, "
          f"{len(inputs)} frames, mean anchors into the RPN {np.mean(anchors):.0f}")
    print(f"inference {tot * 1000:.1f} ms/frame, backbone forward {bb * 1000:.1f} ms, "
          f"outside the backbone {100 * (tot - bb) / tot:.1f}%")


if __name__ == "__main__":
    main()
