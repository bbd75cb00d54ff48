"""Benchmark ``tlnet eval`` end to end on a KITTI-val-sized synthetic set; with ``--iou``, the
pairwise rotated ``iou_3d`` it rests on.

    python benchmarks/eval_speed.py [--frames 3769] [--repeat 3] [--seed 0] [--keep DIR] [--r40]
    python benchmarks/eval_speed.py --iou

Makes N frames (default 3,769, the size of KITTI val1) of KITTI-like Car labels
(about 6 per frame, plus Vans, Pedestrians and DontCare regions; 2D boxes, truncation
and occlusion derived from the 3D boxes with a KITTI-like P2) and a noisy prediction
set (position / size / yaw noise growing with depth, some pi-flipped headings,
misses, false positives, scores), writes both as KITTI files into a temporary
folder, then times ``tlnet eval`` as a subprocess from process start to JSON
written, and prints the data line, ``wall (process start -> JSON written): best T s, runs
...; evaluator's own wall_time_s T`` and the evaluator's table.

``--iou`` times ``iou_3d`` for 1,000 x 1,000 boxes in two cases: boxes spread over a
KITTI-like scene (most pairs cannot overlap and are skipped by the bounding-circle test) and
boxes crowded into 2 x 2 m (every pair is clipped), the worst case; one line each
(``...: iou_3d 1000 x 1000 in T s, P% of pairs overlap``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tlnet.atomic import atomic_write_text
from tlnet.data.kitti import format_label_line
from tlnet.geometry import alpha_from_ry, iou_3d, project_box3d_to_2d

import common  # benchmarks/ is on sys.path when run as a script

F = 721.5377
P2 = np.array([[F, 0.0, 609.5593, 44.85728], [0.0, F, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
IMAGE = (1242, 375)
SIZES = {"Car": (1.53, 1.63, 3.88), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.76, 0.66, 0.84)}


def _occlusion(box2d: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """KITTI-like occlusion level from the share of each 2D box covered by nearer boxes."""
    n = len(box2d)
    occ = np.zeros(n, dtype=np.int64)
    for i in range(n):
        x1, y1, x2, y2 = box2d[i]
        area = max((x2 - x1) * (y2 - y1), 1e-9)
        nearer = np.flatnonzero(depth < depth[i])
        covered = 0.0
        for j in nearer:  # upper bound of the union: enough for a level
            iw = min(x2, box2d[j, 2]) - max(x1, box2d[j, 0])
            ih = min(y2, box2d[j, 3]) - max(y1, box2d[j, 1])
            if iw > 0 and ih > 0:
                covered += iw * ih
        share = min(covered / area, 1.0)
        occ[i] = 0 if share < 0.1 else 1 if share < 0.4 else 2 if share < 0.8 else 3
    return occ


def make_frame(rng: np.random.Generator):
    """Ground-truth lines of one frame and the list of its Car boxes (for predictions)."""
    n_car = int(np.clip(rng.poisson(6), 1, 14))
    types = ["Car"] * n_car + ["Van"] * int(rng.random() < 0.3) + ["Pedestrian"] * int(rng.poisson(0.6))
    boxes = []
    for typ in types:
        h, w, l = (s * rng.normal(1.0, 0.06) for s in SIZES[typ])
        for _ in range(30):  # rejection sampling: no two objects within 4.5 m (cars do not overlap)
            x, z = rng.uniform(-16, 16), rng.uniform(4, 65)
            if all(np.hypot(x - b[0], z - b[2]) > 4.5 for b in boxes):
                break
        y = 1.65 + 0.02 * z * rng.normal(0, 0.3)
        boxes.append([x, y, z, h, w, l, rng.uniform(-np.pi, np.pi)])
    boxes = np.array(boxes)
    box2d, trunc = project_box3d_to_2d(boxes, P2, IMAGE)
    keep = (trunc < 0.8) & np.isfinite(box2d).all(axis=1) & (box2d[:, 3] - box2d[:, 1] > 8)
    boxes, box2d, trunc = boxes[keep], box2d[keep], trunc[keep]
    types = [t for t, k in zip(types, keep) if k]
    occ = _occlusion(box2d, boxes[:, 2])
    alpha = alpha_from_ry(boxes[:, 6], boxes[:, 0], boxes[:, 2])
    lines = [format_label_line(t, tr, o, a, b2, b) for t, tr, o, a, b2, b in zip(types, trunc, occ, alpha, box2d, boxes)]
    if rng.random() < 0.5:  # a DontCare region in the distance, as KITTI labels have
        x1, y1 = rng.uniform(0, 1100), rng.uniform(150, 190)
        lines.append(f"DontCare -1 -1 -10 {x1:.2f} {y1:.2f} {x1 + rng.uniform(20, 80):.2f} "
                     f"{y1 + rng.uniform(10, 30):.2f} -1 -1 -1 -1000 -1000 -1000 -10")
    cars = boxes[[t == "Car" for t in types]]
    return lines, cars


def make_predictions(rng: np.random.Generator, cars: np.ndarray):
    """Result lines (16 fields) for one frame: noisy copies of most cars plus false positives."""
    dets, scores = [], []
    for b in cars:
        if rng.random() < 0.1:  # missed
            continue
        z = b[2]
        sd = 0.05 + 0.012 * z  # metres, grows with depth like stereo error
        d = b.copy()
        d[0] += rng.normal(0, sd * 0.5)
        d[2] += rng.normal(0, sd)
        d[1] += rng.normal(0, 0.05)
        d[3:6] *= rng.normal(1.0, 0.05, 3)
        d[6] += rng.normal(0, 0.08) + (np.pi if rng.random() < 0.05 else 0.0)
        err = np.hypot(d[0] - b[0], d[2] - b[2])
        dets.append(d)
        # a confidence that is higher for better boxes, with noise (no ties at the top)
        scores.append(float(1.0 / (1.0 + np.exp(-(3.0 - 2.0 * err + rng.normal(0, 0.8))))))
    for _ in range(rng.poisson(1.0)):  # false positives
        dets.append([rng.uniform(-15, 15), 1.65, rng.uniform(5, 60), 1.5, 1.6, 3.9, rng.uniform(-np.pi, np.pi)])
        scores.append(float(rng.uniform(0.01, 0.8)))
    if not dets:
        return []
    dets = np.array(dets)
    box2d, trunc = project_box3d_to_2d(dets, P2, IMAGE)
    ok = (trunc < 0.95) & np.isfinite(box2d).all(axis=1)
    alpha = alpha_from_ry(dets[:, 6], dets[:, 0], dets[:, 2])
    return [format_label_line("Car", -1, -1, a, b2, b, s)
            for a, b2, b, s, k in zip(alpha, box2d, dets, scores, ok) if k]


def make_dataset(root: Path, n_frames: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    (root / "label_2").mkdir(parents=True)
    (root / "results").mkdir()
    ids = [f"{i:06d}" for i in range(n_frames)]
    n_gt = n_det = 0
    for fid in ids:
        gt_lines, cars = make_frame(rng)
        det_lines = make_predictions(rng, cars)
        atomic_write_text(root / "label_2" / f"{fid}.txt", "".join(s + "\n" for s in gt_lines))
        atomic_write_text(root / "results" / f"{fid}.txt", "".join(s + "\n" for s in det_lines))
        n_gt += sum(1 for s in gt_lines if s.startswith("Car"))
        n_det += len(det_lines)
    atomic_write_text(root / "val.txt", "".join(f + "\n" for f in ids))
    return {"frames": n_frames, "cars": n_gt, "detections": n_det}


def iou_boxes(rng, n: int, spread_x: float, spread_z: float) -> np.ndarray:
    """(n, 7) car-sized boxes, x within +-spread_x m, z in 5 .. 5 + spread_z m, any heading."""
    return np.c_[rng.uniform(-spread_x, spread_x, n), rng.uniform(1.5, 1.8, n), rng.uniform(0, spread_z, n) + 5,
                 rng.uniform(1.4, 1.7, n), rng.uniform(1.5, 1.8, n), rng.uniform(3.5, 4.5, n), rng.uniform(-3.2, 3.2, n)]


def iou_speed() -> None:
    """--iou: the two cases of the module docstring, one line each."""
    rng = np.random.default_rng(0)
    for name, sx, sz in (("KITTI-like scene (x +-30 m, z 5-75 m)", 30, 70), ("crowded (all pairs overlap)", 1, 2)):
        a, b = iou_boxes(rng, 1000, sx, sz), iou_boxes(rng, 1000, sx, sz)
        iou_3d(a[:10], b[:10])
        t = time.perf_counter()
        iou = iou_3d(a, b)
        dt = time.perf_counter() - t
        print(f"{name}: iou_3d 1000 x 1000 in {dt:.3f} s, {(iou > 0).mean() * 100:.1f}% of pairs overlap")


def main(argv=None) -> int:
    ap = common.parser(__doc__)
    common.add_frames(ap, 3769, "synthetic frames (default 3769, the size of KITTI val1)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs (the best and all are printed)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", help="write the data set here and keep it (default: a temporary folder)")
    ap.add_argument("--r40", action="store_true", help="print the R40 table")
    ap.add_argument("--iou", action="store_true", help="time pairwise iou_3d instead (no data set, no eval)")
    args = ap.parse_args(argv)
    if args.iou:
        iou_speed()
        return 0

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="tlnet_eval_bench_"))
    if args.keep and root.exists():
        shutil.rmtree(root)
    try:
        t = time.perf_counter()
        stats = make_dataset(root, args.frames, args.seed)
        print(f"data: {stats['frames']} frames, {stats['cars']} cars, {stats['detections']} detections "
              f"(made in {time.perf_counter() - t:.1f} s) in {root}")
        cmd = common.tlnet_command() + ["eval", "--label-dir", str(root / "label_2"), "--result-dir", str(root / "results"),
                                 "--split", str(root / "val.txt"), "--json", str(root / "eval.json")]
        if args.r40:
            cmd.append("--r40")
        print("command: " + " ".join(cmd))
        walls, out = [], None
        for _ in range(args.repeat):
            (root / "eval.json").unlink(missing_ok=True)
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
            walls.append(time.perf_counter() - t)
            if proc.returncode != 0:
                print(proc.stdout + proc.stderr, file=sys.stderr)
                return proc.returncode
            out = proc
        result = json.loads((root / "eval.json").read_text())
        print(f"wall (process start -> JSON written): best {min(walls):.2f} s, runs "
              + ", ".join(f"{w:.2f}" for w in walls) + f"; evaluator's own wall_time_s {result['meta']['wall_time_s']:.2f}")
        print(out.stdout.rstrip())
        if out.stderr.strip():
            print(out.stderr.rstrip())
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
