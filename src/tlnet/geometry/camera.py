"""Pinhole projection with KITTI's 3x4 rectified projection matrices.

``P2`` (left colour camera) and ``P3`` (right colour camera) map points of the
rectified reference frame (see :mod:`tlnet.geometry.boxes`) to pixels::

    [u*s, v*s, s]^T = P @ [x, y, z, 1]^T

Both share the focal length ``f = P[0, 0]`` and principal point; they differ in
``P[0, 3] = -f * t_x`` where ``t_x`` is the camera's x offset from camera 0. Hence the
stereo baseline ``b = (P2[0, 3] - P3[0, 3]) / f`` (0.533 m on KITTI frame 000107) and a
point at depth z appears ``d = f * b / z`` pixels further right in the left image than
in the right image.
"""

from __future__ import annotations

import numpy as np

from .boxes import box3d_corners

# Depth below which a point counts as behind (or on) the camera plane. Projections of
# such points are meaningless, so box projection clips 3D edges at this plane first.
NEAR_Z = 0.1

# The 12 edges of a box in the corner order of box3d_corners.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def project_points(points, P, return_depth: bool = False):
    """Project 3D points with a 3x4 projection matrix.

    Args:
        points: (..., 3) points in the rectified camera frame (metres).
        P: (3, 4) projection matrix (e.g. P2 or P3).
        return_depth: also return the depth ``s`` (z for KITTI's P matrices).

    Returns:
        (..., 2) pixel coordinates (u, v); ``(uv, depth)`` with ``return_depth``.
        Points with depth <= 0 get NaN pixels: they have no image. Callers that need
        boxes partly behind the camera use :func:`project_box3d_to_2d`, which clips
        first.
    """
    pts = np.asarray(points, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    hom = pts @ P[:, :3].T + P[:, 3]
    depth = hom[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[..., :2] / depth[..., None]
    uv = np.where((depth > 0)[..., None], uv, np.nan)
    return (uv, depth) if return_depth else uv


def camera_center(P) -> np.ndarray:
    """(3,) optical centre of a 3x4 camera in the reference frame: C = -M^-1 p4."""
    P = np.asarray(P, dtype=np.float64)
    return -np.linalg.solve(P[:, :3], P[:, 3])


def slide_along_ray(boxes, P, dz) -> np.ndarray:
    """(N, 7) boxes moved along the ray from camera ``P``'s centre through their bottom
    centre so that their depth changes by ``dz`` metres (scalar or (N,)): the box that
    image shows the same way at another depth. Sizes and ry are kept.

    Example: a camera at the origin and a box at (2, 1.65, 20) slid by +10 m goes to
    (3, 2.475, 30).
    """
    b = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    c = camera_center(P)
    scale = (b[:, 2] + np.asarray(dz, dtype=np.float64) - c[2]) / (b[:, 2] - c[2])
    b[:, :3] = c + (b[:, :3] - c) * scale[:, None]
    return b


def stereo_baseline(P2, P3) -> float:
    """Baseline in metres between the cameras of P2 and P3: (P2[0,3] - P3[0,3]) / P2[0,0]."""
    P2 = np.asarray(P2, dtype=np.float64)
    P3 = np.asarray(P3, dtype=np.float64)
    return float((P2[0, 3] - P3[0, 3]) / P2[0, 0])


def disparity(z, P2, P3):
    """Horizontal disparity d = f * b / z (pixels) of points at depth z."""
    return np.asarray(P2)[0, 0] * stereo_baseline(P2, P3) / np.asarray(z, dtype=np.float64)


def project_box3d_to_2d(boxes, P, image_size=None):
    """2D boxes of projected 3D boxes, optionally clipped to the image.

    The box is first intersected with the half-space ``z >= NEAR_Z`` (corners in
    front, plus the points where box edges cross that plane), so boxes partly behind
    the camera get their true visible extent; boxes entirely behind get NaN.

    Args:
        boxes: (N, 7) 3D boxes.
        P: (3, 4) projection matrix.
        image_size: ``(width, height)`` in pixels, or None for no clipping.

    Returns:
        ``(box2d, truncation)``: (N, 4) ``(x1, y1, x2, y2)`` pixel boxes (clipped to
        ``[0, width-1] x [0, height-1]`` when ``image_size`` is given) and (N,) the
        truncated fraction ``1 - area(clipped) / area(unclipped)`` (0 without
        ``image_size``; 1 for boxes entirely outside the image).
    """
    corners = box3d_corners(boxes)  # (N, 8, 3)
    n = corners.shape[0]
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0)
    box = np.full((n, 4), np.nan)
    in_front = (corners[..., 2] >= NEAR_Z).all(axis=1)
    any_valid = in_front.copy()
    if in_front.any():  # the common case: the 8 corners bound the projection
        uv = project_points(corners[in_front], P)
        box[in_front, 0:2] = uv.min(axis=1)
        box[in_front, 2:4] = uv.max(axis=1)
    cut_boxes = ~in_front
    if cut_boxes.any():  # boxes crossing the near plane: add the points where edges cross it
        c = corners[cut_boxes]
        p0, p1 = c[:, BOX_EDGES[:, 0]], c[:, BOX_EDGES[:, 1]]  # (M, 12, 3)
        z0, z1 = p0[..., 2], p1[..., 2]
        crosses = (z0 - NEAR_Z) * (z1 - NEAR_Z) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(crosses, (NEAR_Z - z0) / (z1 - z0), 0.0)
        cand = np.concatenate([c, p0 + t[..., None] * (p1 - p0)], axis=1)  # (M, 20, 3)
        valid = np.concatenate([c[..., 2] >= NEAR_Z, crosses], axis=1)
        uv = project_points(cand, P)
        lo = np.where(valid[..., None], uv, np.inf).min(axis=1)
        hi = np.where(valid[..., None], uv, -np.inf).max(axis=1)
        ok = valid.any(axis=1)
        idx = np.flatnonzero(cut_boxes)
        box[idx[ok], 0:2] = lo[ok]
        box[idx[ok], 2:4] = hi[ok]
        any_valid[idx[ok]] = True
    trunc = np.zeros(n)
    if image_size is None:
        return box, trunc
    width, height = image_size
    clipped = box.copy()
    clipped[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, width - 1)
    clipped[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, height - 1)
    full_area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    clip_area = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    outside = (box[:, 2] < 0) | (box[:, 0] > width - 1) | (box[:, 3] < 0) | (box[:, 1] > height - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        trunc = np.where(full_area > 0, 1.0 - clip_area / full_area, 1.0)
    trunc = np.where(outside | ~any_valid, 1.0, np.clip(trunc, 0.0, 1.0))
    return clipped, trunc


def project_box3d_to_2d_torch(boxes, cams, image_size):
    """:func:`project_box3d_to_2d` (clipped boxes only) of a torch tensor of boxes into one or
    more cameras, on the tensor's device.

    The detector projects every anchor of a frame into both views at each step (tens of
    thousands of boxes), which numpy does in tens of milliseconds and torch in a few. The
    result equals the numpy function's: boxes whose 8 corners lie in front of the near
    plane (all anchors but the nearest) are projected here; the few that cross it are
    handed to the numpy function, which clips them against the plane.

    Args:
        boxes: (N, 7) float64 tensor.
        cams: a (3, 4) projection, or a sequence of V of them.
        image_size: (width, height) to clip to.

    Returns:
        (N, 4) float64 tensor (x1, y1, x2, y2) for one projection, (V, N, 4) for a
        sequence; NaN for boxes entirely behind the camera.
    """
    import torch

    from .boxes import _CORNER_A, _CORNER_B, _CORNER_Y

    single = not (isinstance(cams, (list, tuple)) and np.ndim(np.asarray(cams[0], dtype=np.float64)) == 2)
    cams = [cams] if single else list(cams)
    b = boxes.to(torch.float64)
    n, dev = b.shape[0], b.device
    if n == 0:
        out = b.new_zeros((len(cams), 0, 4))
        return out[0] if single else out
    ca, cb, cy_ = (torch.as_tensor(c, dtype=torch.float64, device=dev) for c in (_CORNER_A, _CORNER_B, _CORNER_Y))
    x, y, z, h, w, l, ry = b.unbind(1)
    cos, sin = torch.cos(ry)[:, None], torch.sin(ry)[:, None]
    a, c = ca * l[:, None], cb * w[:, None]
    corners = torch.stack([x[:, None] + a * cos + c * sin, y[:, None] + cy_ * h[:, None],
                           z[:, None] - a * sin + c * cos], dim=-1)  # (N, 8, 3), box3d_corners' order
    P = torch.as_tensor(np.stack([np.asarray(p, dtype=np.float64) for p in cams]), device=dev)  # (V, 3, 4)
    hom = torch.einsum("nkj,vij->vnki", corners, P[:, :, :3]) + P[:, None, None, :, 3]  # (V, N, 8, 3)
    uv = hom[..., :2] / hom[..., 2:3]
    box = torch.cat([uv.amin(dim=2), uv.amax(dim=2)], dim=2)  # (V, N, 4)
    cut = ~(corners[..., 2] >= NEAR_Z).all(dim=1)
    if bool(cut.any()):
        idx = torch.nonzero(cut).flatten()
        near = b[idx].cpu().numpy()
        for v, p in enumerate(cams):
            box[v, idx] = torch.from_numpy(project_box3d_to_2d(near, p)[0]).to(dev)
    width, height = image_size
    lim = torch.tensor([width - 1, height - 1, width - 1, height - 1], dtype=torch.float64, device=dev)
    box = torch.minimum(box.clamp_min(0), lim)  # NaN stays NaN, as np.clip
    return box[0] if single else box


def mirror_projection(P, image_width: int) -> np.ndarray:
    """Projection of the mirrored world (x -> -x) into the horizontally flipped image.

    With pixel centres at integer columns, flipping an image of width W maps column u to
    W - 1 - u, so ``P' = F @ P @ M`` with F = [[-1, 0, W - 1], [0, 1, 0], [0, 0, 1]] and
    M = diag(-1, 1, 1, 1). In a stereo pair the flipped *right* image becomes the new
    left view (its camera is now on the left), so P2' = mirror(P3) and P3' = mirror(P2).
    (3, 4) -> (3, 4).
    """
    F = np.array([[-1.0, 0.0, image_width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    return F @ np.asarray(P, dtype=np.float64) @ M
