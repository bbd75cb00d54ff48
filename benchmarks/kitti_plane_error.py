"""How far are KITTI's ground planes from its boxes? The error ``tlnet synth`` imitates.

Usage:
    python benchmarks/kitti_plane_error.py [--root ../shared/data/kitti_samples/training]
        [--fit-break 8,35]

For every frame with a ``planes/`` file, each labelled object's bottom centre (the
label's x, y, z) is measured against the plane: its signed height above it (positive:
the box stands above the plane). KITTI's planes are fitted to the road near the car,
and its boxes stand on the real road, so these heights are the error of a plane file
as a monocular model meets it. Prints the heights per depth bin and fits the two
numbers ``tlnet synth`` draws from (``--plane-error``, ``--road-grade``): a height error
of the plane (the spread within 30 m) and the std of a grade change beyond a break
uniform in ``--fit-break`` metres (the growth of the spread beyond it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tlnet.data.kitti import read_labels, read_plane
from tlnet.geometry.plane import height_above_plane

BINS = ((0, 10), (10, 20), (20, 30), (30, 50), (50, 80))


def heights(root: Path) -> tuple:
    """(depths (N,), heights above the plane (N,), per-frame rows) of every labelled object."""
    z, h, frames = [], [], []
    for path in sorted((root / "planes").glob("*.txt")):
        fid = path.stem
        labels = read_labels(root / "label_2" / f"{fid}.txt")
        boxes = labels.boxes[np.array([t != "DontCare" for t in labels.types], dtype=bool)]
        if not len(boxes):
            continue
        plane = read_plane(path)
        hh = height_above_plane(plane, boxes[:, :3])
        z.append(boxes[:, 2])
        h.append(hh)
        frames.append((fid, len(boxes), float(plane[3]), float(np.median(hh))))
    if not z:
        raise SystemExit(f"no labelled frame with a planes file under {root}")
    return np.concatenate(z), np.concatenate(h), frames


def beyond_break_sq(z: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """E[max(z - b, 0)^2] for a break b uniform in [lo, hi]."""
    b = np.linspace(lo, hi, 2001)
    return (np.maximum(z[:, None] - b[None], 0.0) ** 2).mean(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="../shared/data/kitti_samples/training")
    ap.add_argument("--fit-break", default="8,35", help="range of the break depth (synth's ROAD_BREAK_RANGE)")
    args = ap.parse_args()
    root = Path(args.root)
    if not (root / "planes").is_dir():
        raise SystemExit(f"{root}/planes: no such folder (point --root at a KITTI training folder)")
    z, h, frames = heights(root)
    print(f"{len(frames)} frames, {len(h)} labelled objects")
    print("| frame | objects | plane d (m) | median height (m) |\n|---|---|---|---|")
    for fid, n, d, med in frames:
        print(f"| {fid} | {n} | {d:.3f} | {med:+.3f} |")
    print(f"\nall: mean {h.mean():+.3f} m, std {h.std():.3f} m, median |h| {np.median(np.abs(h)):.3f} m")
    print("| depth (m) | objects | mean (m) | std (m) |\n|---|---|---|---|")
    for lo, hi in BINS:
        m = (z >= lo) & (z < hi)
        if m.sum() >= 2:
            print(f"| {lo}-{hi} | {m.sum()} | {h[m].mean():+.3f} | {h[m].std():.3f} |")
    # variance model: var(z) = sigma_h^2 + g^2 E[(z - b)+^2]; sigma_h from the near objects,
    # g from the rest by least squares on the squared deviations
    lo, hi = (float(v) for v in args.fit_break.split(","))
    dev2 = (h - h.mean()) ** 2
    near = z < 30
    sigma_h = float(np.sqrt(dev2[near].mean()))
    e = beyond_break_sq(z[~near], lo, hi)
    g2 = max(float(((dev2[~near] - sigma_h ** 2) * e).sum() / (e * e).sum()), 0.0)
    print(f"\nfit: plane height error {sigma_h:.3f} m (std, objects within 30 m); "
          f"grade change beyond a break in {lo:g}-{hi:g} m: std {np.sqrt(g2):.4f} (rise per metre)")


if __name__ == "__main__":
    main()
