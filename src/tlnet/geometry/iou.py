"""Exact overlaps in float64: axis-aligned 2D IoU, rotated bird's-eye-view IoU, 3D IoU.

The rotated BEV intersection clips one footprint by the four edge half-planes of the
other (Sutherland-Hodgman), all pairs at once in numpy. Signed distances within
``EPS`` metres of an edge are snapped to exactly 0, so a vertex lying on an edge is
kept as it is and never produces a spurious intersection point. That is what makes
the degenerate cases exact, where the popular float32 numba port fails:

* identical boxes: every vertex lies on the clipping edges, the polygon passes
  through unchanged, the intersection area is computed by the same shoelace sum as
  each box's own area, so IoU is exactly 1.0;
* touching boxes: the clipped polygon collapses to the shared edge, area 0;
* nested and 90-degree-rotated boxes follow from the same clipping.

3D IoU multiplies the BEV intersection by the vertical overlap of ``[y - h, y]``
(y down, y = bottom), KITTI's definition.
"""

from __future__ import annotations

import numpy as np

from .boxes import as_boxes, bev_corners

EPS = 1e-9  # metres; see module docstring
_CHUNK = 200_000  # pairs per vectorised batch (bounds memory at ~100 MB)


def _cross(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _polygon_area(poly, n, ref):
    """Areas of polygons (K, V, 2) with n (K,) valid vertices each (shoelace).

    Coordinates are taken relative to ``ref`` (K, 2) for precision, and the sum runs
    vertex by vertex in a fixed order, so the same polygon gives bit-identical areas
    whatever padding V it is stored with (the identical-box case relies on this).
    """
    V = poly.shape[1]
    rel = poly - ref[:, None]
    s = np.zeros(poly.shape[0])
    for j in range(V):
        nxt = np.where(j + 1 < n, j + 1, 0)
        pn = rel[np.arange(len(rel)), nxt]
        s = s + np.where(j < n, _cross(rel[:, j], pn), 0.0)
    return np.where(n >= 3, 0.5 * np.abs(s), 0.0)


def _oriented(fp):
    """Footprints (K, 4, 2) reordered counter-clockwise in the (x, z) plane."""
    n = np.full(fp.shape[0], 4)
    idx = np.arange(4)
    s = _cross(fp, fp[:, (idx + 1) % 4]).sum(axis=1)
    return np.where((s < 0)[:, None, None], fp[:, ::-1], fp), n


def _clip(subj, n, clip):
    """Clip convex polygons ``subj`` (K, V, 2) by convex CCW quads ``clip`` (K, 4, 2)."""
    K = subj.shape[0]
    for e in range(4):
        a = clip[:, e][:, None]
        edge = clip[:, (e + 1) % 4][:, None] - a
        elen = np.sqrt((edge ** 2).sum(-1))
        d = _cross(edge, subj - a) / elen
        d = np.where(np.abs(d) <= EPS, 0.0, d)
        V = subj.shape[1]
        idx = np.arange(V)[None]
        valid = idx < n[:, None]
        nxt = np.where(idx + 1 < n[:, None], idx + 1, 0)
        pn = np.take_along_axis(subj, nxt[..., None], axis=1)
        dn = np.take_along_axis(d, nxt, axis=1)
        keep = valid & (d >= 0)
        cross = valid & (d * dn < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(cross, d / (d - dn), 0.0)
        ip = subj + t[..., None] * (pn - subj)
        out = np.stack([subj, ip], axis=2).reshape(K, 2 * V, 2)
        mask = np.stack([keep, cross], axis=2).reshape(K, 2 * V)
        order = np.argsort(~mask, axis=1, kind="stable")
        v_new = min(2 * V, V + 1)  # a convex polygon gains at most one vertex per cut
        subj = np.take_along_axis(out, order[:, :v_new, None], axis=1)
        n = np.minimum(mask.sum(axis=1), v_new)
    return subj, n


def _intersection_and_areas(fa, fb):
    """BEV intersection areas and own areas for K footprint pairs (K, 4, 2) each."""
    pa, na = _oriented(fa)
    pb, nb = _oriented(fb)
    area_a = _polygon_area(pa, na, pa[:, 0])
    area_b = _polygon_area(pb, nb, pb[:, 0])
    inter = np.zeros(len(fa))
    for s in range(0, len(fa), _CHUNK):
        sl = slice(s, s + _CHUNK)
        poly, n = _clip(pa[sl], na[sl], pb[sl])
        inter[sl] = _polygon_area(poly, n, pa[sl, 0])
    return np.minimum(inter, np.minimum(area_a, area_b)), area_a, area_b


def _pairs(a, b, aligned):
    """Index pairs whose footprints can overlap (bounding circles intersect)."""
    if aligned:
        if len(a) != len(b):
            raise ValueError(f"aligned IoU needs equal counts, got {len(a)} and {len(b)}")
        ia = ib = np.arange(len(a))
    else:
        ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
        ia, ib = ia.ravel(), ib.ravel()
    ra = 0.5 * np.hypot(a[:, 4], a[:, 5])
    rb = 0.5 * np.hypot(b[:, 4], b[:, 5])
    dist = np.hypot(a[ia, 0] - b[ib, 0], a[ia, 2] - b[ib, 2])
    near = dist < ra[ia] + rb[ib] + EPS
    return ia[near], ib[near]


def _overlaps(boxes_a, boxes_b, aligned, use_height):
    a, b = as_boxes(boxes_a), as_boxes(boxes_b)
    shape = (len(a),) if aligned else (len(a), len(b))
    iou = np.zeros(shape)
    if len(a) == 0 or len(b) == 0:
        return iou
    ia, ib = _pairs(a, b, aligned)
    if len(ia) == 0:
        return iou
    inter, area_a, area_b = _intersection_and_areas(bev_corners(a[ia]), bev_corners(b[ib]))
    if use_height:
        top = np.maximum(a[ia, 1] - a[ia, 3], b[ib, 1] - b[ib, 3])
        bottom = np.minimum(a[ia, 1], b[ib, 1])
        overlap_h = np.maximum(0.0, bottom - top)
        inter = inter * overlap_h
        # heights as bottom - top, computed exactly like overlap_h, so that a box
        # compared with itself gives bit-identical volumes (IoU exactly 1)
        area_a = area_a * (a[ia, 1] - (a[ia, 1] - a[ia, 3]))
        area_b = area_b * (b[ib, 1] - (b[ib, 1] - b[ib, 3]))
    union = area_a + area_b - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        val = np.where(union > 0, inter / union, 0.0)
    if aligned:
        iou[ia] = val
    else:
        iou[ia, ib] = val
    return iou


def iou_bev(boxes_a, boxes_b, aligned: bool = False) -> np.ndarray:
    """Rotated bird's-eye-view IoU of 3D boxes.

    Args:
        boxes_a: (N, 7) boxes ``(x, y, z, h, w, l, ry)``; only x, z, w, l, ry matter.
        boxes_b: (M, 7) boxes.
        aligned: compare row i with row i (N == M) instead of all pairs.

    Returns:
        (N, M) pairwise IoU in [0, 1] (float64), or (N,) with ``aligned``.
    """
    return _overlaps(boxes_a, boxes_b, aligned, use_height=False)


def iou_3d(boxes_a, boxes_b, aligned: bool = False) -> np.ndarray:
    """3D IoU of yawed boxes (BEV intersection times vertical overlap of [y-h, y]).

    Args and returns as :func:`iou_bev`.
    """
    return _overlaps(boxes_a, boxes_b, aligned, use_height=True)


def iou_2d(boxes_a, boxes_b) -> np.ndarray:
    """Pairwise IoU of axis-aligned pixel boxes (N, 4) x (M, 4) ``(x1, y1, x2, y2)``.

    KITTI's definition: no +1 pixel, IoU 0 when the boxes do not overlap.
    """
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)
