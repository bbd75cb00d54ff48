"""How well the stereo depth alignment alone finds depth: true boxes slid along their ray, then
aligned; with ``--results``, the NMS and box voting after the alignment, scanned offline on
stored detections.

Usage:
    python benchmarks/stereo_align.py --data ROOT [--split val] [--frames 100] [--max-depth 30]
        [--input 832x256] [--noise 0] [--random-yaw] [--yaws 8] [--shifts=-2,-1,-0.5,0,0.5,1,2]
        [--class Car] [--whole-box] [--plot align.png]

    tlnet infer --checkpoint RUN/final.pt --data ROOT --split val300 --out KEEP \\
        --set model.stereo_align=true --set model.align.nms_iou=1 --set model.align.vote_iou=0
    python benchmarks/stereo_align.py --results KEEP --data ROOT --split val300 \\
        [--nms 0.5,0.01] [--vote 0,0.3,0.5] [--classes Car,Pedestrian]

The scan of true boxes (the default). No model: every labelled object of ``--class``
(default Car) in the frames (moderate or easier, nearer than ``--max-depth`` m) is moved
along the left camera's ray by each shift, optionally disturbed as a detector's box would be
(``--noise k``: lateral x error N(0, 0.3k m), yaw error N(0, 0.2k rad), sizes times
exp(N(0, 0.1k)); ``--random-yaw``: a heading drawn uniformly, as an undertrained
detector's), and :func:`tlnet.model.alignment.align_depth` moves it back using the stereo
pair resized to ``--input`` (the network's input; the ``cpu`` preset's ``model.align.*``
settings, ``--yaws`` headings, 0 to keep the given one; the class's surface of
:data:`tlnet.model.alignment.SURFACE`, or with ``--whole-box`` the whole box). Prints the
median and 80th percentile of the depth error after the alignment, the median heading-axis
error before and after, the share of boxes it moved, and the time per box; ``--plot`` draws
the cost curves of a few objects.

``--results DIR``: with ``model.align.nms_iou=1`` the detector writes every aligned box with
its aligned score, before the second NMS. This then applies, per frame and per class, what
``model.align.nms_iou=N`` and ``model.align.vote_iou=V`` do in the detector (the same
function, ``tlnet.model.postprocess.after_alignment``) for every pair (N, V) of ``--nms``
and ``--vote``, projects the voted boxes into the left image again, and prints, per class of
``--classes``, AP_3D and AP_BEV, moderate, R40 (R11), one row per pair. Without voting the
rows are exactly those of a full inference run at that NMS. The result files hold two
decimals, so a voted box's 2D box (which decides its difficulty) can differ from a full
run's by a rounding; confirm the chosen pair with ``tlnet infer --set``.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from tlnet.atomic import atomic_path
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import Objects, read_labels
from tlnet.errors import TLNetError
from tlnet.evaluation import evaluate
from tlnet.evaluation.kitti import CLASSES, probe_frames
from tlnet.geometry import slide_along_ray
from tlnet.inference import to_objects
from tlnet.model.alignment import align_depth, surface_fractions
from tlnet.model.inputs import make_input
from tlnet.model.postprocess import after_alignment

import common  # benchmarks/ is on sys.path when run as a script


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


def post_align(det: Objects, P2: np.ndarray, image_size, nms_iou: float, vote_iou: float) -> Objects:
    """One frame's detections (every aligned box) after the NMS at ``nms_iou`` (1: none) and
    box voting at ``vote_iou`` (0: none), per class, best score first, as the detector does."""
    if not len(det):
        return det
    names = sorted(set(det.types))
    labels = np.array([names.index(t) for t in det.types])
    scores = np.asarray(det.score, np.float64)
    order, kept = after_alignment(det.boxes, scores, labels, nms_iou, vote_iou)
    if vote_iou <= 0:
        return det.select(order)  # the boxes as written, 2D boxes included
    # a voted box's 2D box is its projection, as the detector writes it
    return to_objects(kept, scores[order], P2, image_size, [names[k] for k in labels[order]])


def scan(gts: list, dets: list, calibs: list, sizes: list, nms: list, votes: list, classes: tuple) -> dict:
    """{(nms, vote): evaluate(...)} of every pair."""
    out = {}
    for n in nms:
        for v in votes:
            fixed = [post_align(d, P2, size, n, v) for d, P2, size in zip(dets, calibs, sizes)]
            out[(n, v)] = evaluate(gts, fixed, classes)
    return out


def scan_results(args) -> None:
    """--results: the table of every (NMS, vote) pair (module docstring)."""
    from PIL import Image

    classes = tuple(args.classes)
    try:
        ds = KittiDataset(args.data, args.split)
        gts = [ds.labels(fid) for fid in ds.ids]
        dets = [read_labels(f"{args.results}/{fid}.txt", require_score=True) for fid in ds.ids]
        calibs = [ds.calib(fid).P["P2"] for fid in ds.ids]
    except TLNetError as exc:  # a missing or malformed file: one line that names it
        sys.exit(f"stereo_align.py: {exc}")
    sizes = [Image.open(ds.path("image_2", fid, ".png")).size for fid in ds.ids]
    res = scan(gts, dets, calibs, sizes, args.nms, args.vote, classes)
    print(f"{len(ds)} frames of {args.split}, moderate, R40 (R11)")
    for cls in classes:
        ious = ("0.3", "0.5") if cls == "Car" else ("0.25", "0.5")
        cols = [f"AP_3D@{i}" for i in ious] + [f"AP_BEV@{i}" for i in ious]
        print(f"{cls}: align.nms_iou / align.vote_iou | " + " | ".join(cols))
        for (n, v), r in res.items():
            vals = [r[cls][m][i] for m in ("3d", "bev") for i in ious]
            print(f"  {n:g} / {v:g} | " + " | ".join(f"{x['R40']['moderate']:.2f} ({x['R11']['moderate']:.2f})"
                                                      for x in vals))


def parse_args(argv=None):
    ap = common.parser(__doc__)
    common.add_data(ap)
    common.add_split(ap, "val")
    common.add_frames(ap, 100)
    ap.add_argument("--max-depth", type=float, default=30.0)
    ap.add_argument("--input", default="832x256", help="network input WxH (default: the cpu preset's)")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--random-yaw", action="store_true")
    ap.add_argument("--yaws", type=int, default=None, help="headings searched (default: model.align.yaws)")
    ap.add_argument("--shifts", type=common.comma_list(float), default=[-2, -1, -0.5, 0, 0.5, 1, 2])
    ap.add_argument("--class", dest="cls", default="Car", choices=CLASSES, help="the class aligned (default Car)")
    ap.add_argument("--whole-box", action="store_true", help="rays meet the whole box, not the class's surface")
    ap.add_argument("--plot", default=None)
    ap.add_argument("--results", default=None, help="scan the NMS and vote on the results of an aligned "
                    "inference with model.align.nms_iou=1 instead")
    ap.add_argument("--nms", type=common.comma_list(float), default=[0.5, 0.01],
                    help="--results: align.nms_iou values (1: none; default 0.5,0.01)")
    ap.add_argument("--vote", type=common.comma_list(float), default=[0.0, 0.3, 0.5],
                    help="--results: align.vote_iou values (0: none; default 0,0.3,0.5)")
    common.add_classes(ap, "Car", "--results: comma-separated classes (default Car)")
    return ap.parse_args(argv)


def align_settings(cfg, yaws=None) -> dict:
    """The keyword arguments of :func:`align_depth` from a ModelConfig's ``align`` section
    (``yaws``: its ``align.yaws`` unless given), as :meth:`TLNet.align` passes them."""
    a = cfg.align
    return {"range_m": a.range, "range_frac": a.range_frac, "steps": a.steps,
            "yaws": a.yaws if yaws is None else yaws, "yaw_gain": a.yaw_gain}


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.results:
        scan_results(args)
        return
    w, h = (int(v) for v in args.input.lower().split("x"))
    cfg = make_config("cpu", [f"model.image_width={w}", f"model.image_height={h}", "model.mode=stereo"]).model
    shifts = args.shifts
    ds = KittiDataset(args.data, args.split, stereo=True)
    settings = align_settings(cfg, args.yaws)
    yaws = settings["yaws"]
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
                              **settings,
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
