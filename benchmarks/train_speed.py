"""Training speed per stage, and the projected wall time of a preset's whole schedule.

Usage:
    python benchmarks/train_speed.py --data ROOT [--preset cpu] [--mode stereo] [--iterations 60]
        [--set key=value ...]

Times ``--iterations`` optimiser steps of each stage (objectness; + RPN; + refinement;
SGD costs the same as refinement) on frames of the training split, after a few warm-up
steps, and multiplies by the preset's ``train.stage_iters``. Weights start from scratch,
so the anchor count (objectness filter, capped at ``model.max_anchors``) is the untrained
worst case. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.model.detector import TLNet, make_input
from tlnet.training import make_optimizer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--mode", default="stereo", choices=("mono", "stereo"))
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    cfg = make_config(args.preset, args.overrides, mode=args.mode)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    ds = KittiDataset(args.data, args.split, stereo=args.mode == "stereo")
    inputs = [make_input(ds[i], cfg.model) for i in range(min(len(ds), args.iterations))]
    torch.manual_seed(0)
    model = TLNet(cfg.model).train()
    rng = np.random.default_rng(0)
    per_stage = []
    for stage in (1, 2, 3, 4):
        opt = make_optimizer(model, cfg, stage)
        times = []
        for k in range(args.iterations + 3):
            inp = inputs[k % len(inputs)]
            if cfg.train.flip and k % 2:
                inp = inp.flip()
            t = time.perf_counter()
            loss = sum(model.forward_train(inp, min(stage, 3), rng).values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t)
        per_stage.append(float(np.mean(times[3:])))
    total = sum(n * s for n, s in zip(cfg.train.stage_iters, per_stage))
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}")
    print(f"preset {cfg.preset}, mode {args.mode}, schedule {cfg.train.stage_iters}")
    for name, n, s in zip(("objectness", "+rpn", "+refinement", "sgd"), cfg.train.stage_iters, per_stage):
        print(f"  {name:12s} {s * 1000:7.1f} ms/it x {n:6d} = {n * s / 60:6.1f} min")
    print(f"projected schedule: {total / 60:.1f} min ({sum(cfg.train.stage_iters) / total:.2f} it/s on average)")


if __name__ == "__main__":
    main()
