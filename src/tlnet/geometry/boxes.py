"""The one 3D box convention of tlnet, and every conversion between box layouts.

Frame: the KITTI *rectified left reference camera* frame (camera 0 after R0_rect),
in metres::

            z (forward)
           /
          /
         o------> x (right)
         |
         |
         v  y (down)

A 3D box is a row of 7 numbers, ``BOX_FIELDS``::

    (x, y, z, h, w, l, ry)

* ``(x, y, z)``: the **bottom centre** (centre of the bottom face), exactly KITTI's
  ``location``. The box spans ``y - h .. y`` vertically (y points down).
* ``(h, w, l)``: height (along y), width and length, in the order of the KITTI label
  file, so labels are read and written without shuffling columns.
* ``ry``: yaw about the camera y axis, KITTI's ``rotation_y``. ``ry = 0``: the length
  axis (the car's front) points along +x; ``ry = -pi/2``: heading +z (driving away).

Corners (``box3d_corners``), KITTI devkit order. In the object frame (before yaw) with
``a`` along the length, ``b`` along the width::

        index   a (length)   y        b (width)
        0       +l/2         0        +w/2        bottom face: 0..3
        1       +l/2         0        -w/2
        2       -l/2         0        -w/2
        3       -l/2         0        +w/2
        4..7    same as 0..3 with y = -h            top face: 4..7

and world = R_y(ry) @ local + (x, y, z) with
``R_y = [[cos, 0, sin], [0, 1, 0], [-sin, 0, cos]]``. In bird's-eye view (x, z) the
footprint corner (a, b) is therefore at ``(x + a cos ry + b sin ry, z - a sin ry + b cos ry)``.

Observation angle: ``alpha = wrap(ry - atan2(x, z))`` (``alpha_from_ry``).
"""

from __future__ import annotations

import numpy as np

BOX_FIELDS = ("x", "y", "z", "h", "w", "l", "ry")

# Corner signs in the object frame, KITTI devkit order (see module docstring).
_CORNER_A = np.array([0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5])
_CORNER_Y = np.array([0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0, -1.0])
_CORNER_B = np.array([0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5, 0.5])


def as_boxes(boxes) -> np.ndarray:
    """Return ``boxes`` as a float64 array of shape (N, 7); a single box becomes (1, 7)."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"boxes must have shape (N, 7) = {BOX_FIELDS}, got {arr.shape}")
    return arr


def wrap_angle(angle):
    """Wrap radians into [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def alpha_from_ry(ry, x, z):
    """Observation angle alpha = wrap(ry - atan2(x, z)) for objects at (x, ., z)."""
    return wrap_angle(np.asarray(ry) - np.arctan2(x, z))


def ry_from_alpha(alpha, x, z):
    """Inverse of :func:`alpha_from_ry`: ry = wrap(alpha + atan2(x, z))."""
    return wrap_angle(np.asarray(alpha) + np.arctan2(x, z))


def box3d_corners(boxes) -> np.ndarray:
    """Corners of 3D boxes.

    Args:
        boxes: (N, 7) ``(x, y, z, h, w, l, ry)`` in the camera frame (metres, radians).

    Returns:
        (N, 8, 3) corner coordinates (x, y, z), in the order of the module docstring
        (0..3 bottom face, 4..7 top face, corner k+4 above corner k).
    """
    b = as_boxes(boxes)
    x, y, z, h, w, l, ry = (b[:, i:i + 1] for i in range(7))
    a = _CORNER_A * l
    c = _CORNER_B * w
    cos, sin = np.cos(ry), np.sin(ry)
    cx = x + a * cos + c * sin
    cy = y + _CORNER_Y * h
    cz = z - a * sin + c * cos
    return np.stack([cx, cy, cz], axis=-1)


def bev_corners(boxes) -> np.ndarray:
    """Bird's-eye-view footprint of 3D boxes.

    Args:
        boxes: (N, 7) boxes.

    Returns:
        (N, 4, 2) footprint corners as (x, z), corners 0..3 of :func:`box3d_corners`.
    """
    return box3d_corners(boxes)[:, :4][:, :, [0, 2]]


def gravity_center(boxes) -> np.ndarray:
    """(N, 3) geometric centres (x, y - h/2, z) of the boxes (y down)."""
    b = as_boxes(boxes)
    return np.stack([b[:, 0], b[:, 1] - b[:, 3] / 2.0, b[:, 2]], axis=1)


def boxes_from_corners(corners) -> np.ndarray:
    """Inverse of :func:`box3d_corners` for corners of a yawed box.

    Args:
        corners: (N, 8, 3) corners in the order of :func:`box3d_corners`.

    Returns:
        (N, 7) boxes; ry is recovered in [-pi, pi).
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 8, 3)
    bottom = c[:, :4]
    centre = bottom.mean(axis=1)
    h = c[:, 0, 1] - c[:, 4, 1]
    length_vec = (bottom[:, 0] + bottom[:, 1] - bottom[:, 2] - bottom[:, 3]) / 2.0
    width_vec = (bottom[:, 0] + bottom[:, 3] - bottom[:, 1] - bottom[:, 2]) / 2.0
    l = np.linalg.norm(length_vec[:, [0, 2]], axis=1)
    w = np.linalg.norm(width_vec[:, [0, 2]], axis=1)
    # length axis in BEV is (cos ry, -sin ry) in (x, z)
    ry = wrap_angle(np.arctan2(-length_vec[:, 2], length_vec[:, 0]))
    return np.stack([centre[:, 0], centre[:, 1], centre[:, 2], h, w, l, ry], axis=1)


def bev_axis_aligned(boxes) -> np.ndarray:
    """(N, 4) axis-aligned BEV extents ``(x1, z1, x2, z2)`` enclosing each footprint."""
    fp = bev_corners(boxes)
    return np.concatenate([fp.min(axis=1), fp.max(axis=1)], axis=1)


def mirror_boxes(boxes) -> np.ndarray:
    """Boxes of the scene mirrored in the plane x = 0 (the camera's y-z plane).

    x -> -x, and the heading (cos ry, -sin ry) in (x, z) becomes (-cos ry, -sin ry),
    i.e. ry -> pi - ry (wrapped). Used by the horizontal-flip augmentation together with
    :func:`tlnet.geometry.camera.mirror_projection`. (N, 7) -> (N, 7).
    """
    b = as_boxes(boxes).copy()
    b[:, 0] = -b[:, 0]
    b[:, 6] = wrap_angle(np.pi - b[:, 6])
    return b
