"""Time pairwise rotated iou_3d for 1,000 x 1,000 boxes.

Usage: python benchmarks/iou_speed.py

Two cases: boxes spread over a KITTI-like scene (most pairs cannot overlap and are
skipped by the bounding-circle test) and boxes crowded into 2 x 2 m (every pair is
clipped), the worst case.
"""

import time

import numpy as np

from tlnet.geometry import iou_3d


def boxes(rng, n, spread_x, spread_z):
    return np.c_[rng.uniform(-spread_x, spread_x, n), rng.uniform(1.5, 1.8, n), rng.uniform(0, spread_z, n) + 5,
                 rng.uniform(1.4, 1.7, n), rng.uniform(1.5, 1.8, n), rng.uniform(3.5, 4.5, n), rng.uniform(-3.2, 3.2, n)]


def main():
    rng = np.random.default_rng(0)
    for name, sx, sz in (("KITTI-like scene (x +-30 m, z 5-75 m)", 30, 70), ("crowded (all pairs overlap)", 1, 2)):
        a, b = boxes(rng, 1000, sx, sz), boxes(rng, 1000, sx, sz)
        iou_3d(a[:10], b[:10])
        t = time.perf_counter()
        iou = iou_3d(a, b)
        dt = time.perf_counter() - t
        print(f"{name}: iou_3d 1000 x 1000 in {dt:.3f} s, {(iou > 0).mean() * 100:.1f}% of pairs overlap")


if __name__ == "__main__":
    main()
