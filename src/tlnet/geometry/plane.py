"""Ground-plane helpers.

A ground plane is ``(a, b, c, d)`` with ``a*x + b*y + c*z + d = 0`` in the rectified
camera frame, normalised so that ``||(a, b, c)|| = 1`` and ``b < 0`` (the normal points
up, i.e. towards -y), as in AVOD/TLNet plane files. ``d`` is then the camera height
above the ground: the default plane ``(0, -1, 0, 1.65)`` puts the road 1.65 m below
the camera (KITTI's mounting height).
"""

from __future__ import annotations

import numpy as np

DEFAULT_PLANE = np.array([0.0, -1.0, 0.0, 1.65])


def normalize_plane(plane) -> np.ndarray:
    """Return the plane scaled to a unit normal with b < 0. Raises ValueError if degenerate."""
    p = np.asarray(plane, dtype=np.float64).reshape(4)
    norm = np.linalg.norm(p[:3])
    if not np.isfinite(p).all() or norm == 0:
        raise ValueError(f"degenerate ground plane {p.tolist()}")
    if p[1] > 0:
        p = -p
    return p / norm


def plane_y(plane, x, z):
    """y of the ground plane below (x, z): y = -(a x + c z + d) / b."""
    a, b, c, d = normalize_plane(plane)
    return -(a * np.asarray(x, dtype=np.float64) + c * np.asarray(z, dtype=np.float64) + d) / b


def height_above_plane(plane, points):
    """Signed height (metres, positive above the road) of (..., 3) points."""
    p = normalize_plane(plane)
    pts = np.asarray(points, dtype=np.float64)
    # with b < 0 the normal points up, so the signed distance is already "height"
    return pts @ p[:3] + p[3]


def mirror_plane(plane) -> np.ndarray:
    """The ground plane of the scene mirrored in x = 0: (a, b, c, d) -> (-a, b, c, d)."""
    p = np.asarray(plane, dtype=np.float64).copy()
    p[0] = -p[0]
    return p
