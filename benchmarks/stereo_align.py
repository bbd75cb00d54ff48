"""How well the stereo depth alignment alone finds depth: true boxes slid along their ray, then aligned.

Usage:
    python benchmarks/stereo_align.py --data ROOT [--split val] [--frames 100] [--max-depth 30]
        [--input 832x256] [--noise 0] [--random-yaw] [--yaws 8] [--shifts=-2,-1,-0.5,0,0.5,1,2]
        [--class Car] [--whole-box] [--plot align.png]

No model: every labelled object of ``--class`` (default Car) in the frames (moderate or
easier, nearer than ``--max-depth`` m) is moved along the left camera's ray by each shift,
optionally disturbed as a detector's box would be (``--noise k``: lateral x error N(0, 0.3k
m), yaw error N(0, 0.2k rad), sizes times exp(N(0, 0.1k)); ``--random-yaw``: a heading drawn
uniformly, as an undertrained detector's), and :func:`tlnet.model.alignment.align_depth`
moves it back using the stereo pair resized to ``--input`` (the network's input;
``model.align_*`` defaults, ``--yaws`` headings, 0 to keep the given one; the class's surface
of :data:`tlnet.model.alignment.SURFACE`, or with ``--whole-box`` the whole box). Prints the
median and 80th percentile of the depth error after the alignment, the median heading-axis
error before and after, the share of boxes it moved, and the time per box; ``--plot`` draws
the cost curves of a few objects.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tlnet.atomic import atomic_path
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.evaluation.kitti import CLASSES, probe_frames
from tlnet.geometry import slide_along_ray
from tlnet.model.alignment import align_depth, surface_fractions
from tlnet.model.inputs import make_input


def disturb(boxes: np.ndarray, k: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 7) boxes with a detector-like error of scale ``k`` (module docstring)."""
    b = boxes.copy()
    b[:, 0] += rng.normal(0, 0.3 * k, len(b))
    b[:, 6] += rng.normal(0, 0.2 * k, len(b))
    b[:, 3:6] *= np.exp(rng.normal(0, 0.1 * k, (len(b), 3)))
    return b


def axis_error(a, b) -> np.ndarray:
    """Degrees between two headings' axes (a box turned by 180 degrees looks the same)."""
    return np.degrees(np.abs((np.asarray(a) - b + np.pi / 2) % np.pi - np.pi / 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--max-depth", type=float, default=30.0)
    ap.add_argument("--input", default="832x256", help="network input WxH (default: the cpu preset's)")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--random-yaw", action="store_true")
    ap.add_argument("--yaws", type=int, default=None, help="headings searched (default: model.align_yaws)")
    ap.add_argument("--shifts", default="-2,-1,-0.5,0,0.5,1,2")
    ap.add_argument("--class", dest="cls", default="Car", choices=CLASSES, help="the class aligned (default Car)")
    ap.add_argument("--whole-box", action="store_true", help="rays meet the whole box, not the class's surface")
    ap.add_argument("--plot", default=None)
    args = ap.parse_args()
    w, h = (int(v) for v in args.input.lower().split("x"))
    cfg = make_config("cpu", [f"model.image_width={w}", f"model.image_height={h}", "model.mode=stereo"]).model
    shifts = [float(s) for s in args.shifts.split(",")]
    ds = KittiDataset(args.data, args.split, stereo=True)
    yaws = cfg.align_yaws if args.yaws is None else args.yaws
    err = {s: [] for s in shifts}
    yaw_before, yaw_after = [], []
    moved = {s: [] for s in shifts}
    curves = []
    seconds, boxes_done = 0.0, 0
    for i, frame, gt in probe_frames(ds, args.frames, args.max_depth, type_=args.cls):
        inp = make_input(frame, cfg)
        rng = np.random.default_rng(i)
        for s in shifts:
            boxes = slide_along_ray(gt, frame.P2, s)
            if args.noise:
                boxes = disturb(boxes, args.noise, rng)
            if args.random_yaw:
                boxes[:, 6] = rng.uniform(-np.pi, np.pi, len(boxes))
            t = time.perf_counter()
            res = align_depth(boxes, inp.images[0], inp.images[1], frame.P2, frame.P3, frame.image_size,
                              cfg.align_range, cfg.align_range_frac, cfg.align_steps, yaws=yaws,
                              yaw_gain=cfg.align_yaw_gain,
                              surface=None if args.whole_box else surface_fractions([args.cls] * len(boxes)))
            seconds += time.perf_counter() - t
            boxes_done += len(boxes)
            err[s].append(np.abs(res.boxes[:, 2] - gt[:, 2]))
            moved[s].append(res.moved)
            yaw_before.append(axis_error(boxes[:, 6], gt[:, 6]))
            yaw_after.append(axis_error(res.boxes[:, 6], gt[:, 6]))
            if s == 1.0 and len(curves) < 6:
                curves += [(frame.frame_id, gt[j, 2], res.shifts[j] + boxes[j, 2], res.cost[j])
                           for j in range(min(len(gt), 6 - len(curves)))]
    n = len(np.concatenate(err[shifts[0]])) if err[shifts[0]] else 0
    print(f"{n} {args.cls} objects{' (whole box)' if args.whole_box else ''} (moderate, z < {args.max_depth:g} m) of {min(args.frames, len(ds))} {args.split} frames, "
          f"input {w}x{h}, noise {args.noise:g}{', random yaw' if args.random_yaw else ''}, {yaws} headings; "
          f"{1000 * seconds / max(boxes_done, 1):.1f} ms per box")
    if yaw_before:
        print(f"median heading-axis error: {np.median(np.concatenate(yaw_before)):.1f} deg given, "
              f"{np.median(np.concatenate(yaw_after)):.1f} deg after")
    print("| shift (m) | median depth error after (m) | 80th percentile (m) | moved |")
    print("|---|---|---|---|")
    for s in shifts:
        e = np.concatenate(err[s]) if err[s] else np.array([np.nan])
        m = np.concatenate(moved[s]) if moved[s] else np.array([False])
        print(f"| {s:+.1f} | {np.median(e):.3f} | {np.percentile(e, 80):.3f} | {m.mean():.2f} |")
    if args.plot and curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.4))
        for fid, z, depths, cost in curves:
            line, = ax.plot(depths, cost, lw=1.2, label=f"{fid}, {args.cls} at {z:.1f} m")
            ax.axvline(z, color=line.get_color(), lw=0.8, ls="--")
        ax.set_xlabel("candidate depth of the box (m); dashed: the true depth")
        ax.set_ylabel("photometric cost")
        ax.set_title("stereo depth alignment: boxes slid +1 m, cost of each candidate depth", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
