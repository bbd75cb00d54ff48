"""Where a detector loses AP: the same detections with one box attribute replaced by the truth.

Usage:
    python benchmarks/error_breakdown.py --data ROOT --results DIR [--split val] [--metric 3d --iou 0.5]
        [--class Pedestrian] [--radius 1.0]

Each detection of the class (Car by default) is matched to the nearest ground truth of that
class in its frame in bird's-eye view (centre distance < 2 m for cars, 1 m for pedestrians and
cyclists, whose boxes are a quarter as long); detections of other classes are left as they are.
For matched detections the yaw, the size, the depth, the lateral
position, the height, some of them together or all of the box is replaced by the ground
truth's, and the AP is recomputed (moderate, R11). The gain of each row tells which error
costs most. The row "true box" is the ceiling that the scores and the recall leave. Also
prints median errors of the matched detections per depth range, how many headings are more
than 30 degrees off, and what the best-scored detections lie on (an object of the class, one
already taken by a better detection, another labelled object within 2 m, or nothing).
"""

from __future__ import annotations

import copy

import numpy as np

from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import read_labels
from tlnet.evaluation import evaluate

import common  # benchmarks/ is on sys.path when run as a script

VARIANTS = {"as predicted": (), "true yaw": ("yaw",), "true size": ("size",), "true depth": ("z",),
            "true lateral (x)": ("x",), "true height (y)": ("y",), "true yaw + size": ("yaw", "size"),
            "true yaw + depth": ("yaw", "z"), "true yaw + depth + size": ("yaw", "z", "size"),
            "true box (score and recall only)": ("yaw", "size", "z", "x", "y")}
FIELDS = {"x": [0], "y": [1], "z": [2], "size": [3, 4, 5], "yaw": [6]}  # columns of a (N, 7) box


def _bev_distance(det, gt) -> np.ndarray:
    """(D, G) bird's-eye-view distances between detection and ground-truth centres."""
    return np.hypot(det.boxes[:, None, 0] - gt.boxes[None, :, 0], det.boxes[:, None, 2] - gt.boxes[None, :, 2])


def default_radius(cls: str) -> float:
    """Matching radius (m): 2 m for a car; 1 m for the classes whose boxes are under 2 m long."""
    return 2.0 if cls in ("Car", "Van", "Truck", "Tram") else 1.0


def with_truth(gts: list, dets: list, fields, cls: str = "Car", radius: float = 2.0) -> list:
    """Copies of the detections of each frame whose ``cls`` ones matched to a ground truth of
    ``cls`` (the nearest within ``radius`` m in BEV) take its ``fields`` ("yaw", "size", "z",
    "x", "y"). Detections of other classes are copied unchanged."""
    fixed = []
    for gt, det in zip(gts, dets):
        det, same = copy.deepcopy(det), gt.of_type(cls)
        mine = np.flatnonzero(np.array([t == cls for t in det.types], dtype=bool))
        if len(mine) and len(same.boxes) and fields:
            d = _bev_distance(det.select(mine), same)
            j = d.argmin(axis=1)
            ok = d[np.arange(len(mine)), j] < radius
            rows, src = mine[ok], same.boxes[j[ok]]
            for name, cols in FIELDS.items():
                if name in fields:
                    det.boxes[np.ix_(rows, cols)] = src[:, cols]
        fixed.append(det)
    return fixed


def breakdown(gts: list, dets: list, metric: str = "3d", iou: str = "0.5", cls: str = "Car",
              radius: float | None = None) -> dict:
    """{variant: ``cls`` AP (moderate, R11)} of the detections with each VARIANTS' fields made
    true (``radius`` defaults to :func:`default_radius`)."""
    r = default_radius(cls) if radius is None else radius
    return {name: evaluate(gts, with_truth(gts, dets, fields, cls, r), (cls,))[cls][metric][iou]["R11"]["moderate"]
            for name, fields in VARIANTS.items()}


def top_detections(gts: list, dets: list, cls: str, radius: float, tops=(50, 100, 200)) -> dict:
    """What the best-scored ``cls`` detections of all frames lie on: {N: {kind: count}} for the
    top N of ``tops`` and for all of them (key ``len``). Kinds, in the order they are tried:
    "object" (a ``cls`` ground truth within ``radius`` m in BEV, not taken by a better
    detection), "duplicate" (taken), "near <Type>" (another labelled object, DontCare aside,
    within 2 m), "nothing"."""
    kinds = []  # (score, kind)
    for gt, det in zip(gts, dets):
        det, same = det.of_type(cls), gt.of_type(cls)
        other = gt.select(np.array([t not in (cls, "DontCare") for t in gt.types], dtype=bool))
        taken = set()
        for i in (np.argsort(-det.score, kind="stable") if len(det) else []):
            one, kind = det.select([i]), "nothing"
            if len(same):
                d = _bev_distance(one, same)[0]
                j = int(d.argmin())
                if d[j] < radius:
                    kind = "duplicate" if j in taken else "object"
                    taken.add(j)
            if kind == "nothing" and len(other):
                d = _bev_distance(one, other)[0]
                if d.min() < 2.0:
                    kind = f"near {other.types[int(d.argmin())]}"
            kinds.append((det.score[i], kind))
    kinds.sort(key=lambda r: -r[0])
    out = {}
    for n in [t for t in tops if t < len(kinds)] + [len(kinds)]:
        counts = {}
        for _, k in kinds[:n]:
            counts[k] = counts.get(k, 0) + 1
        out[n] = counts
    return out


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    common.add_data(ap)
    ap.add_argument("--results", required=True, help="a folder of KITTI result files (tlnet infer --out)")
    common.add_split(ap, "val")
    ap.add_argument("--metric", default="3d", choices=("3d", "bev"))
    ap.add_argument("--iou", default="0.5", help="a threshold the evaluator has for the class "
                    "(Car: 0.3/0.5/0.7; Pedestrian, Cyclist: 0.25/0.5)")
    ap.add_argument("--class", dest="cls", default="Car")
    ap.add_argument("--radius", type=float, default=None, help="matching radius in m "
                    "(default 2 for cars, 1 for the small classes)")
    args = ap.parse_args(argv)
    radius = default_radius(args.cls) if args.radius is None else args.radius
    ds = KittiDataset(args.data, args.split)
    gts = [ds.labels(fid) for fid in ds.ids]
    dets = [read_labels(f"{args.results}/{fid}.txt", require_score=True) for fid in ds.ids]
    print(f"{args.cls} AP_{args.metric.upper()}@{args.iou} moderate R11, {len(ds)} frames, "
          f"matched within {radius:g} m")
    for name, ap_value in breakdown(gts, dets, args.metric, args.iou, args.cls, radius).items():
        print(f"  {name:34s} {ap_value:6.2f}")
    rows = []
    for gt, det in zip(gts, dets):
        cars, det = gt.of_type(args.cls), det.of_type(args.cls)
        if not len(det.boxes) or not len(cars.boxes):
            continue
        d = _bev_distance(det, cars)
        i = d.argmin(axis=0)
        ok = d[i, np.arange(len(cars.boxes))] < radius
        for g, k in zip(np.flatnonzero(ok), i[ok]):
            p, t = det.boxes[k], cars.boxes[g]
            yaw = abs((p[6] - t[6] + np.pi / 2) % np.pi - np.pi / 2)  # axis error, heading flips ignored
            rows.append((t[2], abs(p[2] - t[2]), abs(p[0] - t[0]), np.degrees(yaw), abs(p[5] - t[5])))
    r = np.array(rows).reshape(-1, 5)
    print(f"matched {args.cls} (nearest detection within {radius:g} m): median |dz| m, |dx| m, "
          "yaw-axis error deg, |dl| m")
    for lo in range(0, 70, 10):
        m = (r[:, 0] >= lo) & (r[:, 0] < lo + 10)
        if m.any():
            med = np.median(r[m, 1:], axis=0)
            print(f"  z {lo:2d}-{lo + 10:2d} m: n {m.sum():4d}  |dz| {med[0]:.2f}  |dx| {med[1]:.2f}  "
                  f"yaw {med[2]:5.1f}  |dl| {med[3]:.2f}")
    if len(r):
        # a heading drawn at random is off by more than 30 degrees (axis) two times in three
        near = r[:, 0] < 30
        share = [np.mean(r[m, 3] > 30) if m.any() else float("nan") for m in (near, ~near)]
        print(f"  all: n {len(r)}  median yaw {np.median(r[:, 3]):.1f} deg; yaw-axis error > 30 deg: "
              f"{share[0]:.2f} within 30 m, {share[1]:.2f} beyond (random headings: 0.67)")
    n_gt = sum(len(gt.of_type(args.cls)) for gt in gts)
    print(f"best-scored {args.cls} detections ({n_gt} {args.cls} ground truths of any difficulty): what they lie on")
    for n, counts in top_detections(gts, dets, args.cls, radius).items():
        print(f"  top {n:5d}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])))


if __name__ == "__main__":
    main()
