"""Inference cost per frame on this machine: total, backbone forward, and the share outside it.

Usage:
    python benchmarks/inference_cost.py --data ROOT [--split val] [--frames 20]
        [--checkpoint RUN/final.pt | --preset cpu --mode stereo]

``--breakdown`` also times each step of ``TLNet.predict`` (its named parts: backbone,
anchors and the objectness filter, RPN RoIAlign, RPN head, decoding + NMS, refinement
RoIAlign, refinement head + decoding + final NMS), to show where the time outside the
backbone goes. ``--precision`` runs the model in fp32 / bf16 instead of the checkpoint's
(or preset's) ``train.precision``.

With --checkpoint the trained model is timed (its objectness map decides how many
anchors reach the RPN); without it a freshly initialised model of the preset is timed,
where max_anchors caps the anchor count (a worst case for the RoI stages).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tlnet import provenance
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.inference import load_model
from tlnet.model.detector import TLNet, make_input
from tlnet.timing import PartTimer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--checkpoint")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--mode", default="stereo", choices=("mono", "stereo"))
    ap.add_argument("--precision", default=None, help="fp32 | bf16 | fp16 (default: the checkpoint's or preset's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--breakdown", action="store_true", help="time each step of predict separately")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    if args.checkpoint:
        model, cfg = load_model(args.checkpoint, "cpu",
                                [f"train.precision={args.precision}"] if args.precision else ())
    else:
        cfg = make_config(args.preset, args.overrides, mode=args.mode)
        torch.manual_seed(0)
        model = TLNet(cfg.model).eval()
        model.set_precision(args.precision or cfg.train.precision, cfg.train.channels_last)
    ds = KittiDataset(args.data, args.split, stereo=cfg.model.mode == "stereo", with_labels=False)
    frames = [ds[i] for i in range(min(args.frames, len(ds)))]
    inputs = [make_input(f, cfg.model) for f in frames]
    total, backbone, outs = time_frames(model, inputs)
    anchors = [out["num_anchors"] for out in outs]
    tot, bb = float(np.mean(total)), float(np.mean(backbone))
    print(provenance.describe(model.precision))
    print(f"preset {cfg.preset}, mode {cfg.model.mode}, precision {model.precision}, input "
          f"{cfg.model.image_width}x{cfg.model.image_height}, {len(inputs)} frames, mean anchors into the RPN "
          f"{np.mean(anchors):.0f}")
    print(f"inference {tot * 1000:.1f} ms/frame, backbone forward {bb * 1000:.1f} ms, "
          f"outside the backbone {100 * (tot - bb) / tot:.1f}%")
    if args.breakdown:
        parts = breakdown(model, inputs)
        print("| step | ms / frame | share |\n|---|---|---|")
        whole = sum(parts.values())
        for name, sec in parts.items():
            print(f"| {name} | {1000 * sec:.1f} | {100 * sec / whole:.1f} % |")


def time_frames(model, inputs) -> tuple:
    """Per frame: seconds of ``model.predict``, seconds of the backbone (``model.features``:
    the CNN, the objectness conv and the copy to the device, in the model's precision) timed
    just before on the same input, and predict's output.
    One warm-up call first."""
    total, backbone, outs = [], [], []
    with torch.inference_mode():
        model.predict(inputs[0])
        for inp in inputs:
            t0 = time.perf_counter()
            model.features(inp)
            t1 = time.perf_counter()
            outs.append(model.predict(inp))
            t2 = time.perf_counter()
            backbone.append(t1 - t0)
            total.append(t2 - t1)
    return total, backbone, outs


def breakdown(model, inputs) -> dict:
    """Mean seconds per frame of each named part of ``model.predict`` (tlnet.timing)."""
    timer = PartTimer(model.device)
    with torch.inference_mode():
        model.predict(inputs[0])
        model.timer = timer
        try:
            for inp in inputs:
                model.predict(inp)
        finally:
            model.timer = None
    return {name: sec / len(inputs) for name, sec in timer.seconds.items()}


if __name__ == "__main__":
    main()
