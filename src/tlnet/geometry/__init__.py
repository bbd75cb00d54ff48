"""Geometry: one 3D box convention, projection, overlaps, ground plane.

Everything here is a pure function on numpy arrays (float64), except
``project_box3d_to_2d_torch``, the torch twin of ``project_box3d_to_2d`` that projects a
frame's anchors on the model's device. See
:mod:`tlnet.geometry.boxes` for the box layout ``(x, y, z, h, w, l, ry)`` and the
corner order, and ``docs/conventions.md`` for the whole convention.
"""

from .boxes import (
    BOX_FIELDS,
    alpha_from_ry,
    as_boxes,
    bev_axis_aligned,
    bev_corners,
    box3d_corners,
    boxes_from_corners,
    gravity_center,
    mirror_boxes,
    ry_from_alpha,
    wrap_angle,
)
from .camera import (
    NEAR_Z, camera_center, disparity, mirror_projection, project_box3d_to_2d, project_box3d_to_2d_torch, project_points, slide_along_ray,
    stereo_baseline,
)
from .iou import iou_2d, iou_3d, iou_bev
from .plane import DEFAULT_PLANE, height_above_plane, mirror_plane, normalize_plane, plane_y

__all__ = [
    "BOX_FIELDS", "DEFAULT_PLANE", "NEAR_Z", "alpha_from_ry", "as_boxes", "bev_axis_aligned",
    "bev_corners", "box3d_corners", "boxes_from_corners", "camera_center", "disparity", "gravity_center",
    "height_above_plane", "iou_2d", "iou_3d", "iou_bev", "mirror_boxes", "mirror_plane", "mirror_projection",
    "normalize_plane", "plane_y",
    "project_box3d_to_2d", "project_box3d_to_2d_torch", "project_points", "ry_from_alpha", "slide_along_ray", "stereo_baseline", "wrap_angle",
]
