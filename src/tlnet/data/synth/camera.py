"""KITTI-like stereo calibration for synthetic frames.

The rectified cameras follow KITTI's object-benchmark calibration (frame 000000 and
most others): focal length 721.5377 px, principal point (609.5593, 172.854) for a
1242x375 image, camera 2 (left colour) 0.06 m and camera 3 (right colour) 0.47 m
from camera 0 along x (KITTI's P2[0,3] = 44.857, P3[0,3] = -339.524), so the
rectified stereo baseline is (44.857 + 339.524) / 721.538 = 0.5327 m (KITTI's
nominal rig baseline is 0.54 m; rectification leaves ~0.533)::

    P2 = [[f, 0, cx,  f*0.06217], [0, f, cy, 0], [0, 0, 1, 0]]   P2[0,3] =  44.86
    P3 = [[f, 0, cx, -f*0.47055], [0, f, cy, 0], [0, 0, 1, 0]]   P3[0,3] = -339.5

Camera 2 therefore sits at x = -P2[0,3]/f = -0.062 m and camera 3 at
x = -P3[0,3]/f = +0.471 m; each image is rendered from its own centre.

KITTI's P2/P3 also carry millimetre offsets in y and z (P[1,3], P[2,3]); they are
left at 0 here so that the two synthetic cameras are exactly rectified (same y and
z), which is what the rectified KITTI images approximate.

For other image sizes f and the principal point scale with width/1242 (cx, f) and
height/375 (cy), which keeps KITTI's field of view (the sensor is scaled, not cropped).
"""

from __future__ import annotations

import numpy as np

from ...geometry.camera import camera_center  # noqa: F401  (re-exported: the renderer's cameras)

KITTI_WIDTH, KITTI_HEIGHT = 1242, 375
KITTI_F = 721.5377
KITTI_CX, KITTI_CY = 609.5593, 172.854
# x offsets (metres) of the colour cameras from camera 0: P[0,3] = -f * x_cam
CAM2_X = -44.85728 / KITTI_F   # -0.06217 m
CAM3_X = 339.5242 / KITTI_F    #  0.47055 m
KITTI_BASELINE = CAM3_X - CAM2_X  # 0.53272 m, camera 2 to camera 3
# KITTI's velodyne -> camera rotation (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo)
# with the typical lever arm of the recording car (LiDAR 0.27 m behind and 0.08 m
# above camera 0).
_TR_VELO_TO_CAM = np.array([
    [0.0, -1.0, 0.0, -0.004],
    [0.0, 0.0, -1.0, -0.076],
    [1.0, 0.0, 0.0, -0.272],
])
# KITTI's IMU sits 0.81 m behind and 0.80 m below the LiDAR.
_TR_IMU_TO_VELO = np.array([
    [1.0, 0.0, 0.0, -0.811],
    [0.0, 1.0, 0.0, 0.320],
    [0.0, 0.0, 1.0, -0.800],
])


def make_calib(width: int = KITTI_WIDTH, height: int = KITTI_HEIGHT, baseline: float = KITTI_BASELINE) -> dict:
    """Calibration of a synthetic frame of ``width`` x ``height`` pixels.

    ``baseline`` (metres) is the distance from camera 2 to camera 3; camera 2 stays
    where KITTI has it, so changing the baseline changes P3 (and the right image)
    only. A wider baseline scales every disparity by ``baseline / 0.5327``: the
    disparity a KITTI-width image would show, at a smaller input.

    Returns:
        dict with ``P0``..``P3`` (3, 4) rectified projection matrices (camera 0 frame
        = the reference frame of every box), ``R0_rect`` (3, 3) identity,
        ``Tr_velo_to_cam`` (3, 4) and ``Tr_imu_to_velo`` (3, 4) -- the arguments of
        :func:`tlnet.data.kitti.format_calib`.
    """
    sx = width / KITTI_WIDTH
    sy = height / KITTI_HEIGHT
    f = KITTI_F * sx
    # fy = fx (square pixels) even when the aspect ratio changes; cy follows the height
    K = np.array([[f, 0.0, KITTI_CX * sx], [0.0, f, KITTI_CY * sy], [0.0, 0.0, 1.0]])

    def P(x_cam):
        return np.concatenate([K, np.array([[0.0 - f * x_cam], [0.0], [0.0]])], axis=1)  # no -0.0

    return {
        "P0": P(0.0),
        "P1": P(0.53715),  # the grey right camera, as in KITTI
        "P2": P(CAM2_X),
        "P3": P(CAM2_X + float(baseline)),
        "R0_rect": np.eye(3),
        "Tr_velo_to_cam": _TR_VELO_TO_CAM.copy(),
        "Tr_imu_to_velo": _TR_IMU_TO_VELO.copy(),
    }


def pixel_rays(P, width: int, height: int) -> np.ndarray:
    """Ray directions through every pixel centre.

    Pixel (row i, column j) has its centre at (u, v) = (j, i), KITTI's convention
    (2D boxes are clipped to [0, W-1] x [0, H-1]).

    Returns:
        (H, W, 3) float64 directions ``M^-1 (u, v, 1)`` in the reference frame. For
        KITTI-like P (third row (0, 0, 1, 0)) the z component is 1, so the ray
        parameter t of a hit is its depth z.
    """
    P = np.asarray(P, dtype=np.float64)
    Minv = np.linalg.inv(P[:, :3])
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    # explicit sums rather than a BLAS matmul: bit-identical whatever the threading
    return uu[..., None] * Minv[:, 0] + vv[..., None] * Minv[:, 1] + Minv[:, 2]
