"""Inference cost per frame on this machine: total, backbone forward, and the share outside it.

Usage:
    python benchmarks/inference_cost.py --data ROOT [--split val] [--frames 20]
        [--checkpoint RUN/final.pt | --preset cpu --mode stereo]

``--breakdown`` also times each step of ``TLNet.predict`` separately (anchors and the
objectness filter, RPN RoIAlign, RPN head, decoding + NMS, refinement RoIAlign, refinement
head + decoding + final NMS), to show where the time outside the backbone goes.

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
from tlnet.model.anchors import bev_extents, decode_refine, to_axis_aligned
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
    ap.add_argument("--breakdown", action="store_true", help="time each step of predict separately")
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
    total, backbone, outs = time_frames(model, inputs)
    anchors = [out["num_anchors"] for out in outs]
    tot, bb = float(np.mean(total)), float(np.mean(backbone))
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}")
    print(f"preset {cfg.preset}, mode {cfg.model.mode}, input {cfg.model.image_width}x{cfg.model.image_height}, "
          f"{len(inputs)} frames, mean anchors into the RPN {np.mean(anchors):.0f}")
    print(f"inference {tot * 1000:.1f} ms/frame, backbone forward {bb * 1000:.1f} ms, "
          f"outside the backbone {100 * (tot - bb) / tot:.1f}%")
    if args.breakdown:
        with torch.inference_mode():
            parts = breakdown(model, inputs)
        print("| step | ms / frame | share |\n|---|---|---|")
        whole = sum(parts.values())
        for name, sec in parts.items():
            print(f"| {name} | {1000 * sec:.1f} | {100 * sec / whole:.1f} % |")


def time_frames(model, inputs) -> tuple:
    """Per frame: seconds of ``model.predict``, seconds of the backbone forward alone (timed
    just before on the same input), and predict's output. One warm-up call first."""
    total, backbone, outs = [], [], []
    with torch.inference_mode():
        model.predict(inputs[0])
        for inp in inputs:
            t0 = time.perf_counter()
            model.backbone(inp.images)
            t1 = time.perf_counter()
            outs.append(model.predict(inp))
            t2 = time.perf_counter()
            backbone.append(t1 - t0)
            total.append(t2 - t1)
    return total, backbone, outs


def breakdown(model, inputs) -> dict:
    """Mean seconds per frame of each step of ``model.predict`` (same order, same calls)."""
    from torchvision.ops import nms

    cfg = model.cfg
    names = ("backbone", "objectness + anchor filter", "RPN RoIAlign (+ fusion)", "RPN head",
             "RPN decoding + NMS + top K", "refinement RoIAlign (+ fusion)", "refinement head + decoding + NMS")
    acc = dict.fromkeys(names, 0.0)
    for inp in inputs:
        t = [time.perf_counter()]
        pool5, feat = model.backbone(inp.images)
        t.append(time.perf_counter())
        prob = torch.softmax(model.objectness(pool5[:1]), 1)[0, 1].numpy()
        anchors = model.select_anchors(prob, inp)
        t.append(time.perf_counter())
        crops = model.roi_features(model.bottleneck(feat), anchors, inp, "rpn")
        t.append(time.perf_counter())
        logits, deltas = model.rpn(crops)
        t.append(time.perf_counter())
        props, _ = model.proposals(anchors, logits, deltas)
        t.append(time.perf_counter())
        crops = model.roi_features(feat, props, inp, "refine")
        t.append(time.perf_counter())
        cls, box, ori = model.refine(crops)
        scores = torch.softmax(cls.float(), 1)[:, 1]
        boxes = decode_refine(props, torch.cat([box, ori], 1).double().numpy(), cfg.orientation)
        nms(torch.from_numpy(bev_extents(to_axis_aligned(boxes))).float(), scores, cfg.final_nms_iou)
        t.append(time.perf_counter())
        for name, a, b in zip(names, t[:-1], t[1:]):
            acc[name] += (b - a) / len(inputs)
    return acc


if __name__ == "__main__":
    main()
