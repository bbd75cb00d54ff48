"""onnxruntime against torch: the networks' ms/frame, end to end, and how far detections agree.

Usage:
    python benchmarks/onnx_speed.py --checkpoint RUN/final.pt --data ROOT [--split val]
        [--frames 100] [--timed 20] [--threads N] [--out DIR] [--json PATH]

Exports the checkpoint (``tlnet export``, into --out, default a temporary folder), then on
the first --frames frames of the split runs the detector with torch in fp32 and with the
ONNX graphs (alignment off, as the checkpoint's inference settings otherwise) and prints:

* agreement, onnxruntime against torch fp32 in NCHW and in channels_last (the default), and
  the two torch layouts against each other: frames with the same number of detections, each
  torch box against the nearest other box (headings modulo 2 pi), how many have none within
  1e-3 m/rad, and the largest box and score difference of the others;
* per frame, on the first --timed frames: the networks alone (backbone + objectness +
  bottleneck, RPN head with its fusion on every anchor's crops, refinement head on the top
  K proposals' crops, fed the same inputs the pipeline gave them) in torch fp32, torch bf16
  (where this CPU has no bf16 path it runs fp32, and the line says so) and onnxruntime; and
  ``predict`` end to end for each. Each figure is the median of --repeat passes, the three
  runtimes interleaved so that drifts of the machine hit all alike.

onnxruntime runs with as many intra-op threads as torch (--threads, default torch's).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import common

ap = common.parser(__doc__)
common.add_checkpoint(ap, required=True)
common.add_data(ap)
common.add_split(ap, "val")
common.add_frames(ap, 100)
ap.add_argument("--timed", type=int, default=20, help="frames timed (default 20)")
ap.add_argument("--repeat", type=int, default=3)
common.add_threads(ap)
ap.add_argument("--out", default=None, help="export folder (default: a temporary one)")
common.add_json(ap)
args = ap.parse_args()
if args.threads:
    torch.set_num_threads(args.threads)

from tlnet.data.dataset import KittiDataset  # noqa: E402
from tlnet.export import _Backbone, _Head, export_onnx, load_onnx_model  # noqa: E402
from tlnet.inference import load_model  # noqa: E402
from tlnet.model import precision as amp  # noqa: E402
from tlnet.model.detector import make_input  # noqa: E402

off = ["model.stereo_align=false"]
out = Path(args.out or tempfile.mkdtemp(prefix="tlnet_onnx_"))
export_onnx(args.checkpoint, out, force=True)
fp32, cfg = load_model(args.checkpoint, "cpu", off + ["train.precision=fp32"])
bf16, _ = load_model(args.checkpoint, "cpu", off + ["train.precision=bf16"])
onnx, _ = load_onnx_model(out, off)
stereo = cfg.model.mode == "stereo"
ds = KittiDataset(args.data, args.split, stereo=stereo, with_labels=False)
n = min(args.frames, len(ds))
inputs = [make_input(ds[i], cfg.model) for i in range(n)]

# ---- agreement: each torch box against the nearest ONNX box (an order swap of near-equal
# scores is no disagreement); against torch in both memory layouts, since channels_last
# (the default) moves fp32 sums as much as another runtime does
nchw, _ = load_model(args.checkpoint, "cpu", off + ["train.precision=fp32", "train.channels_last=false"])


def agreement(a_model, b_model, tol=1e-3):
    same = boxes = beyond = 0
    worst = score = 0.0
    for inp in inputs:
        a, b = a_model.predict(inp), b_model.predict(inp)
        same += len(a["boxes"]) == len(b["boxes"])
        for box, s in zip(a["boxes"], a["scores"]):
            boxes += 1
            if not len(b["boxes"]):
                beyond += 1
                continue
            d = np.abs(b["boxes"] - box)
            d[:, 6] = np.abs(np.angle(np.exp(1j * (b["boxes"][:, 6] - box[6]))))
            k = int(d.max(1).argmin())
            err = float(d[k].max())
            beyond += err > tol
            if err <= tol:
                worst, score = max(worst, err), max(score, abs(float(b["scores"][k]) - float(s)))
    return {"same_count": same, "boxes": boxes, "beyond_1e-3": beyond, "box_err": worst, "score_err": score}


agree = {"onnxruntime vs torch fp32 NCHW": agreement(nchw, onnx),
         "onnxruntime vs torch fp32 channels_last": agreement(fp32, onnx),
         "torch NCHW vs torch channels_last": agreement(nchw, fp32)}
print(f"{cfg.model.mode} {args.checkpoint}, {n} frames:")
for k, v in agree.items():
    print(f"  {k:<42} same count {v['same_count']}/{n}; {v['boxes']} boxes, {v['beyond_1e-3']} without a box "
          f"within 1e-3 m/rad; the others within {v['box_err']:.1e}, scores within {v['score_err']:.1e}")

# ---- the networks' inputs, as the pipeline gives them
recorded = []
for inp in inputs[: args.timed]:
    seen = {}
    crops_of = fp32.head_crops
    geo_of = fp32.geometry_inputs

    def head_crops(fmap, boxes, inp_, stage, rois=None, first=0, _seen=seen):
        c = crops_of(fmap, boxes, inp_, stage, rois, first)
        _seen[stage] = c
        return c

    def geometry_inputs(boxes, inp_, rois=None, _seen=seen):
        g = geo_of(boxes, inp_, rois)
        _seen["geometry"] = g
        return g

    fp32.head_crops, fp32.geometry_inputs = head_crops, geometry_inputs
    fp32.predict(inp)
    del fp32.head_crops, fp32.geometry_inputs
    recorded.append((inp, seen))
backbone, rpn, refine = _Backbone(fp32).eval(), _Head(fp32, "rpn", False).eval(), \
    _Head(fp32, "refine", bool(cfg.model.refine_geometry)).eval()


def torch_networks(model, precision):
    with torch.no_grad(), amp.autocast(precision, torch.device("cpu")):
        for inp, seen in recorded:
            images = inp.images.contiguous(memory_format=torch.channels_last)
            backbone(images)
            if "rpn" in seen:
                rpn(*seen["rpn"])
            if "refine" in seen:
                refine(*seen["refine"], *([seen["geometry"]] if seen.get("geometry") is not None else []))


def onnx_networks():
    for inp, seen in recorded:
        onnx._run("backbone", [inp.images])
        if "rpn" in seen:
            onnx._run("rpn", seen["rpn"])
        if "refine" in seen:
            onnx._run("refine", list(seen["refine"]) + ([seen["geometry"]] if seen.get("geometry") is not None else []))


def end_to_end(model):
    for inp, _ in recorded:
        model.predict(inp)


bf16_prec = bf16.precision  # what bf16 resolved to on this CPU
bf16_name = "bf16" if bf16_prec == "bf16" else "bf16 (no bf16 on this CPU: fp32)"
runs = {"networks torch fp32": lambda: torch_networks(fp32, "fp32"),
        f"networks torch {bf16_name}": lambda: torch_networks(bf16, bf16_prec),
        "networks onnxruntime": onnx_networks,
        "end to end torch fp32": lambda: end_to_end(fp32),
        f"end to end torch {bf16_name}": lambda: end_to_end(bf16),
        "end to end onnxruntime": lambda: end_to_end(onnx)}
for f in runs.values():  # warm-up: first calls allocate and pick kernels
    f()
times = {k: [] for k in runs}
for _ in range(args.repeat):
    for k, f in runs.items():
        t = time.perf_counter()
        f()
        times[k].append((time.perf_counter() - t) * 1000 / len(recorded))
figures = {k: statistics.median(v) for k, v in times.items()}
print(f"{len(recorded)} frames x {args.repeat}, {torch.get_num_threads()} threads, ms/frame (median):")
for k, v in figures.items():
    print(f"  {k:<50} {v:8.1f}")
if args.json:
    Path(args.json).write_text(json.dumps({"mode": cfg.model.mode, "frames": n, "agreement": agree, "ms": figures},
                                          indent=2))
sys.exit(0)
