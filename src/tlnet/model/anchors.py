"""3D anchors on the ground plane, front-view objectness targets, and box encodings.

Anchors are 3D boxes in the one tlnet layout ``(x, y, z, h, w, l, ry)`` with
``ry in {0, pi/2}`` (axis-aligned in bird's-eye view) and the class-mean size. Their
bottom centres lie on the frame's ground plane on a regular (x, z) grid
(0.25 m stride, depth 0..70 m).

Two box encodings, each converted in one place here:

* **RPN** (``encode_rpn``/``decode_rpn``): anchors and ground truth in axis-aligned form
  ``(x, y, z, dx, h, dz)`` (BEV extents along x and z; ground truth "ortho-rotated": ry
  rounded to a multiple of pi/2); targets ``(dx_c/dx, dy_c/h, dz_c/dz, log ratios)``.
* **Refinement** (``encode_refine``/``decode_refine``): relative to an axis-aligned
  proposal, centre offsets normalised by its extents, log ratios of (h, w, l) with the
  proposal's (l, w) = (longer, shorter) BEV side, and an orientation vector
  ``(cos t, sin t)`` of t = alpha (``local``, the paper) or t = ry (``global``, the
  official code). The vector fixes the heading without the pi ambiguity of a box.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import alpha_from_ry, gravity_center, project_points, wrap_angle
from ..geometry.plane import plane_y

# --------------------------------------------------------------------------- anchor pool


def anchor_grid(stride: float, depth: tuple, lateral: tuple) -> np.ndarray:
    """(G, 2) grid of (x, z) cell centres, stride apart, inside the given ranges."""
    xs = np.arange(lateral[0] + stride / 2, lateral[1], stride)
    zs = np.arange(depth[0] + stride / 2, depth[1], stride)
    gx, gz = np.meshgrid(xs, zs, indexing="xy")
    return np.stack([gx.ravel(), gz.ravel()], axis=1)


def frame_anchors(grid: np.ndarray, size: tuple, plane, P2, image_size, min_depth: float, return_uv: bool = False):
    """Anchor pool of one frame: the grid on the ground plane, both yaws, inside the view.

    Args:
        grid: (G, 2) (x, z) positions from :func:`anchor_grid`.
        size: class-mean (h, w, l).
        plane: ground plane (a, b, c, d).
        P2: (3, 4) left projection; image_size (width, height) of the left image.
        min_depth: anchors whose centre is nearer than this are dropped (behind or
            touching the camera, where projections are meaningless).

    Returns:
        (A, 7) anchors (x, y, z, h, w, l, ry), ry in {0, pi/2}, whose projected 3D centre
        falls inside the image (the view frustum) and is at least ``min_depth`` ahead;
        with ``return_uv`` also (A, 2) those projected centres (pixels).
    """
    h, w, l = size
    x, z = grid[:, 0], grid[:, 1]
    y = plane_y(plane, x, z)
    centre = np.stack([x, y - h / 2.0, z], axis=1)
    uv, depth = project_points(centre, P2, return_depth=True)
    width, height = image_size
    with np.errstate(invalid="ignore"):
        inside = (depth >= min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    x, y, z = x[inside], y[inside], z[inside]
    n = len(x)
    base = np.stack([x, y, z, np.full(n, h), np.full(n, w), np.full(n, l)], axis=1)
    yaw0 = np.concatenate([base, np.zeros((n, 1))], axis=1)
    yaw90 = np.concatenate([base, np.full((n, 1), math.pi / 2)], axis=1)
    anchors = np.concatenate([yaw0, yaw90], axis=0)
    if return_uv:
        return anchors, np.concatenate([uv[inside], uv[inside]], axis=0)
    return anchors


def centre_cells(boxes: np.ndarray, P2, image_size, input_size, cell: int = 32, uv=None,
                 pixel_centres: bool = True) -> np.ndarray:
    """(N, 2) integer (row, col) pool5 cells under the projected 3D centres of boxes.

    Centres are projected with P2 (or given as ``uv`` pixels), mapped to the network
    input (input_size = (W_in, H_in); :func:`tlnet.model.inputs.to_input_coords`) and
    clipped into the grid, so truncated objects map to border cells.
    """
    from .inputs import to_input_coords

    if uv is None:
        uv = project_points(gravity_center(boxes), P2)
    sx, sy = input_size[0] / image_size[0], input_size[1] / image_size[1]
    u, v = np.nan_to_num(uv[:, 0]), np.nan_to_num(uv[:, 1])
    cols = np.clip(np.floor(to_input_coords(u, sx, pixel_centres) / cell), 0, input_size[0] // cell - 1)
    rows = np.clip(np.floor(to_input_coords(v, sy, pixel_centres) / cell), 0, input_size[1] // cell - 1)
    return np.stack([rows, cols], axis=1).astype(np.int64)


def objectness_targets(boxes, box2d, P2, image_size, input_size, rule="paper", radius=1.8,
                       box_fraction=0.25, cell: int = 32, pixel_centres: bool = True) -> np.ndarray:
    """Front-view objectness ground truth on the pool5 grid.

    Args:
        boxes: (N, 7) ground-truth 3D boxes; box2d: (N, 4) their 2D label boxes.
        P2, image_size: camera and (width, height) of the original image.
        input_size: (W_in, H_in) of the network input; the grid is (H_in/cell, W_in/cell).
        rule: "paper": a cell is foreground when its centre is within ``radius`` cell
            widths of a projected 3D box centre; "official": when its centre lies in the
            central ``+-box_fraction`` (w, h) region of a 2D box (the cell holding the
            box centre always counts).
        pixel_centres: the model's mapping of pixel coordinates into its input
            (:func:`tlnet.model.inputs.to_input_coords`).

    Returns:
        (H_in/cell, W_in/cell) float32 map of 0 (background) / 1 (foreground).
    """
    gw, gh = input_size[0] // cell, input_size[1] // cell
    target = np.zeros((gh, gw), np.float32)
    if len(boxes) == 0:
        return target
    from .inputs import to_input_coords

    sx, sy = input_size[0] / image_size[0], input_size[1] / image_size[1]
    cu = (np.arange(gw) + 0.5) * cell
    cv = (np.arange(gh) + 0.5) * cell
    if rule == "paper":
        uv = project_points(gravity_center(boxes), P2)
        ok = np.isfinite(uv).all(axis=1)
        uv = to_input_coords(uv[ok], np.array([sx, sy]), pixel_centres)
        d2 = (cv[:, None, None] - uv[None, None, :, 1]) ** 2 + (cu[None, :, None] - uv[None, None, :, 0]) ** 2
        if uv.shape[0]:
            target[(d2 < (radius * cell) ** 2).any(axis=2)] = 1.0
    elif rule == "official":
        b = to_input_coords(np.asarray(box2d, dtype=np.float64), np.array([sx, sy, sx, sy]), pixel_centres)
        mu, mv = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
        hw, hh = (b[:, 2] - b[:, 0]) * box_fraction, (b[:, 3] - b[:, 1]) * box_fraction
        inside = (np.abs(cu[None, :, None] - mu) <= hw) & (np.abs(cv[:, None, None] - mv) <= hh)
        target[inside.any(axis=2)] = 1.0
        rows = np.clip((mv // cell).astype(int), 0, gh - 1)
        cols = np.clip((mu // cell).astype(int), 0, gw - 1)
        target[rows, cols] = 1.0
    else:
        raise ValueError(f"unknown objectness rule {rule!r}")
    return target


# --------------------------------------------------------------------------- encodings


def to_axis_aligned(boxes: np.ndarray) -> np.ndarray:
    """(N, 6) axis-aligned form (x, y, z, dx, h, dz) of boxes, yaw rounded to k*pi/2."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    quarter = np.round(b[:, 6] / (math.pi / 2)).astype(np.int64)
    odd = (quarter % 2) != 0
    dx = np.where(odd, b[:, 4], b[:, 5])
    dz = np.where(odd, b[:, 5], b[:, 4])
    return np.stack([b[:, 0], b[:, 1], b[:, 2], dx, b[:, 3], dz], axis=1)


def from_axis_aligned(aa: np.ndarray) -> np.ndarray:
    """(N, 7) boxes from axis-aligned (x, y, z, dx, h, dz): l = longer side, ry in {0, pi/2}."""
    aa = np.asarray(aa, dtype=np.float64).reshape(-1, 6)
    along_x = aa[:, 3] >= aa[:, 5]
    l = np.maximum(aa[:, 3], aa[:, 5])
    w = np.minimum(aa[:, 3], aa[:, 5])
    ry = np.where(along_x, 0.0, math.pi / 2)
    return np.stack([aa[:, 0], aa[:, 1], aa[:, 2], aa[:, 4], w, l, ry], axis=1)


def bev_extents(aa: np.ndarray) -> np.ndarray:
    """(N, 4) BEV rectangles (x1, z1, x2, z2) of axis-aligned boxes."""
    return np.stack([aa[:, 0] - aa[:, 3] / 2, aa[:, 2] - aa[:, 5] / 2,
                     aa[:, 0] + aa[:, 3] / 2, aa[:, 2] + aa[:, 5] / 2], axis=1)


def encode_rpn(anchors_aa: np.ndarray, gt_aa: np.ndarray) -> np.ndarray:
    """(N, 6) RPN regression targets of axis-aligned ground truth w.r.t. anchors."""
    a, g = anchors_aa, gt_aa
    return np.stack([
        (g[:, 0] - a[:, 0]) / a[:, 3], (g[:, 1] - a[:, 1]) / a[:, 4], (g[:, 2] - a[:, 2]) / a[:, 5],
        np.log(g[:, 3] / a[:, 3]), np.log(g[:, 4] / a[:, 4]), np.log(g[:, 5] / a[:, 5]),
    ], axis=1)


def decode_rpn(anchors_aa: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_rpn`: (N, 6) axis-aligned boxes."""
    a, t = anchors_aa, np.clip(deltas, -10, 10)
    t = np.concatenate([t[:, :3], np.clip(t[:, 3:], -2.0, 2.0)], axis=1)  # sizes within e^+-2
    return np.stack([
        a[:, 0] + t[:, 0] * a[:, 3], a[:, 1] + t[:, 1] * a[:, 4], a[:, 2] + t[:, 2] * a[:, 5],
        a[:, 3] * np.exp(t[:, 3]), a[:, 4] * np.exp(t[:, 4]), a[:, 5] * np.exp(t[:, 5]),
    ], axis=1)


def orientation_angle(boxes: np.ndarray, orientation: str) -> np.ndarray:
    """The angle the orientation vector encodes: alpha ("local") or ry ("global")."""
    if orientation == "local":
        return alpha_from_ry(boxes[:, 6], boxes[:, 0], boxes[:, 2])
    return wrap_angle(boxes[:, 6])


def encode_refine(proposals: np.ndarray, gt: np.ndarray, orientation: str = "local") -> np.ndarray:
    """(N, 8) refinement targets of boxes ``gt`` (N, 7) w.r.t. ``proposals`` (N, 7).

    Layout: (dx/ex, dy/h, dz/ez, log h ratio, log w ratio, log l ratio, cos t, sin t),
    with (ex, ez) the proposal's BEV extents along x and z.
    """
    p_aa = to_axis_aligned(proposals)
    t = orientation_angle(gt, orientation)
    return np.stack([
        (gt[:, 0] - proposals[:, 0]) / p_aa[:, 3], (gt[:, 1] - proposals[:, 1]) / proposals[:, 3],
        (gt[:, 2] - proposals[:, 2]) / p_aa[:, 5],
        np.log(gt[:, 3] / proposals[:, 3]), np.log(gt[:, 4] / proposals[:, 4]), np.log(gt[:, 5] / proposals[:, 5]),
        np.cos(t), np.sin(t),
    ], axis=1)


def decode_refine(proposals: np.ndarray, deltas: np.ndarray, orientation: str = "local") -> np.ndarray:
    """Inverse of :func:`encode_refine`: (N, 7) boxes; the heading comes from the vector."""
    p_aa = to_axis_aligned(proposals)
    d = np.asarray(deltas, dtype=np.float64)
    x = proposals[:, 0] + d[:, 0] * p_aa[:, 3]
    y = proposals[:, 1] + d[:, 1] * proposals[:, 3]
    z = proposals[:, 2] + d[:, 2] * p_aa[:, 5]
    sizes = proposals[:, 3:6] * np.exp(np.clip(d[:, 3:6], -2.0, 2.0))
    t = np.arctan2(d[:, 7], d[:, 6])
    ry = t + np.arctan2(x, z) if orientation == "local" else t
    return np.concatenate([np.stack([x, y, z], axis=1), sizes, wrap_angle(ry)[:, None]], axis=1)


def iou_bev_axis_aligned(a_aa: np.ndarray, b_aa: np.ndarray) -> np.ndarray:
    """(N, M) IoU of axis-aligned BEV rectangles (target assignment and NMS, as the official code)."""
    from ..geometry import iou_2d

    return iou_2d(bev_extents(a_aa), bev_extents(b_aa))
