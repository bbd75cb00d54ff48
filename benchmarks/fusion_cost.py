"""Cost of coherence reweighting vs plain addition on the same stereo model and frames.

Usage: python benchmarks/fusion_cost.py --checkpoint RUN/final.pt --data ROOT [--frames 20] [--threads N]

Reweighting has no parameters, so the fusion of a trained stereo checkpoint can be swapped
for timing: every other computation (anchors, RoIs, heads) is identical.
"""

import argparse
import time

import numpy as np
import torch

from tlnet import provenance
from tlnet.data.dataset import KittiDataset
from tlnet.inference import load_model
from tlnet.model.detector import make_input


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's default, all cores)")
    args = ap.parse_args()
    provenance.use_threads(args.threads)
    model, cfg = load_model(args.checkpoint, "cpu")
    ds = KittiDataset(args.data, args.split, stereo=True, with_labels=False)
    inputs = [make_input(ds[i], cfg.model) for i in range(min(args.frames, len(ds)))]
    times = {"reweight": [], "add": []}
    with torch.inference_mode():
        model.predict(inputs[0])
        for _ in range(args.repeat):  # interleaved, so drifts of the machine hit both alike
            for fusion in times:
                model.cfg.fusion_rpn = model.cfg.fusion_refine = fusion
                t = time.perf_counter()
                for inp in inputs:
                    model.predict(inp)
                times[fusion].append((time.perf_counter() - t) / len(inputs))
    print(provenance.describe(model.precision))
    rw, add = np.median(times["reweight"]), np.median(times["add"])
    print(f"{len(inputs)} frames x {args.repeat}: reweight {rw * 1000:.1f} ms/frame, add {add * 1000:.1f} ms/frame, "
          f"reweight/add = {rw / add:.3f}")


if __name__ == "__main__":
    main()
