"""RoIAlign on the CPU: torchvision's kernel against two rebuilds from torch ops, forward and
forward + backward, at the crop sizes the `demo` and `cpu` presets train with.

Usage:
    python benchmarks/roi_align_speed.py [--threads 1] [--repeats 5]

The RPN crops every kept anchor (about 10,000, 4 channels, 5 x 5) and the refinement 1,024
proposals and their slid ground truths (16 channels, 7 x 7), in both views; both sample 2 x 2
points a bin (``model.roi_sampling``) with ``aligned=True``. The rebuilds:

- ``grid_sample``: the RoIs' sample points as one grid per image (``align_corners=True``,
  border padding, points more than a pixel outside zeroed as torchvision does), then a 2 x 2
  average pool;
- ``embedding_bag``: each output bin a bag of its 2 x 2 points' 4 corners, weighted, over
  the map's pixels as rows (a fused gather and sum whose backward is a row scatter).

Prints one line per case and rebuild: the largest difference to torchvision's output and
input gradient, and the ms of the forward and of forward + backward.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from torchvision.ops import roi_align

CASES = [  # (what, channels, height, width, RoIs, output size)
    ("demo RPN", 4, 128, 416, 10000, 5), ("demo refinement", 16, 128, 416, 1100, 7),
    ("cpu RPN", 4, 256, 832, 10000, 5), ("cpu refinement", 16, 256, 832, 1100, 7)]


def by_grid_sample(fmap, rois, size, sampling):
    _, C, H, W = fmap.shape
    g = size * sampling
    t = (torch.arange(g, dtype=fmap.dtype) + 0.5) / g
    out = fmap.new_empty((rois.shape[0], C, size, size))
    batch = rois[:, 0].long()
    for b in torch.unique(batch).tolist():
        sel = (batch == b).nonzero().squeeze(1)
        r = rois[sel]
        xs = (r[:, 1] - 0.5)[:, None] + t * (r[:, 3] - r[:, 1])[:, None]  # (n, g) pixel-centre coordinates
        ys = (r[:, 2] - 0.5)[:, None] + t * (r[:, 4] - r[:, 2])[:, None]
        n = len(sel)
        grid = torch.stack([(2 * xs / (W - 1) - 1)[:, None, :].expand(n, g, g),
                            (2 * ys / (H - 1) - 1)[:, :, None].expand(n, g, g)], -1).reshape(1, n * g, g, 2)
        s = F.grid_sample(fmap[b:b + 1], grid, mode="bilinear", padding_mode="border", align_corners=True)
        s = s.reshape(C, n, g, g).transpose(0, 1)
        inside = ((ys >= -1) & (ys <= H))[:, :, None] & ((xs >= -1) & (xs <= W))[:, None, :]
        out[sel] = F.avg_pool2d(s * inside[:, None].to(s.dtype), sampling)
    return out


def _axis(v, n):
    """Corner indices and weights of bilinear sampling along one axis, torchvision's clamping."""
    inside = (v >= -1) & (v <= n)
    v = v.clamp(min=0)
    lo = v.floor().long()
    edge = lo >= n - 1
    lo = torch.where(edge, torch.full_like(lo, n - 1), lo)
    hi = torch.where(edge, lo, lo + 1)
    frac = torch.where(edge, lo.to(v.dtype), v) - lo
    return lo, hi, (1 - frac) * inside, frac * inside


def by_embedding_bag(fmap, rois, size, sampling):
    B, C, H, W = fmap.shape
    N, s, g = rois.shape[0], sampling, size * sampling
    t = (torch.arange(g, dtype=rois.dtype) + 0.5) / g
    xs = (rois[:, 1] - 0.5)[:, None] + t * (rois[:, 3] - rois[:, 1])[:, None]
    ys = (rois[:, 2] - 0.5)[:, None] + t * (rois[:, 4] - rois[:, 2])[:, None]
    y0, y1, wy0, wy1 = _axis(ys, H)
    x0, x1, wx0, wx1 = _axis(xs, W)
    yi, yw = (torch.stack(p, -1).reshape(N, size, 2 * s) for p in ((y0, y1), (wy0, wy1)))
    xi, xw = (torch.stack(p, -1).reshape(N, size, 2 * s) for p in ((x0, x1), (wx0, wx1)))
    idx = (rois[:, 0].long() * H * W)[:, None, None, None, None] + yi[:, :, None, :, None] * W + xi[:, None, :, None, :]
    w = yw[:, :, None, :, None] * xw[:, None, :, None, :] / (s * s)
    rows = fmap.permute(0, 2, 3, 1).reshape(B * H * W, C)
    out = F.embedding_bag(idx.reshape(N * size * size, -1), rows, per_sample_weights=w.reshape(N * size * size, -1),
                          mode="sum")
    return out.reshape(N, size, size, C).permute(0, 3, 1, 2)


def _ms(fn, fmap, repeats):
    with torch.no_grad():
        fn(fmap)
        t = time.perf_counter()
        for _ in range(repeats):
            fn(fmap)
        forward = (time.perf_counter() - t) / repeats * 1e3
    f = fmap.clone().requires_grad_()
    grad = torch.randn_like(fn(fmap))
    t = time.perf_counter()
    for _ in range(repeats):
        f.grad = None
        fn(f).backward(grad)
    return forward, (time.perf_counter() - t) / repeats * 1e3, f.grad, grad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print("| crops | RoIs | kernel | max diff (out, grad) | forward ms | forward + backward ms |\n|---|---|---|---|---|---|")
    for what, C, H, W, N, size in CASES:
        fmap = torch.randn(2, C, H, W)
        x1, y1 = torch.rand(N) * W * 1.1 - 0.05 * W, torch.rand(N) * H - 5
        rois = torch.stack([torch.randint(0, 2, (N,)).float(), x1, y1, x1 + torch.rand(N) * 80 + 1,
                            y1 + torch.rand(N) * 40 + 1], 1)
        ref = lambda f: roi_align(f, rois, size, 1.0, 2, True)  # noqa: E731
        fw, fb, g_ref, grad = _ms(ref, fmap, args.repeats)
        print(f"| {what} | {N} | torchvision | - | {fw:.1f} | {fb:.1f} |")
        for name, fn in (("grid_sample", by_grid_sample), ("embedding_bag", by_embedding_bag)):
            mine = lambda f, fn=fn: fn(f, rois, size, 2)  # noqa: E731
            f = fmap.clone().requires_grad_()
            mine(f).backward(grad)
            diff = ((mine(fmap) - ref(fmap)).abs().max().item(), (f.grad - g_ref).abs().max().item())
            fw, fb, _, _ = _ms(mine, fmap, args.repeats)
            print(f"| {what} | {N} | {name} | {diff[0]:.1e}, {diff[1]:.1e} | {fw:.1f} | {fb:.1f} |")


if __name__ == "__main__":
    main()
