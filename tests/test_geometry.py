"""Geometry: hand-computed cases, invariants and round trips."""

import math

import numpy as np
import pytest

from tlnet.geometry import (
    alpha_from_ry, box3d_corners, boxes_from_corners, disparity, gravity_center, iou_2d,
    iou_3d, iou_bev, plane_y, project_box3d_to_2d, project_points, ry_from_alpha, stereo_baseline, wrap_angle,
)
from tlnet.geometry.plane import height_above_plane, normalize_plane



def box(x=0.0, y=0.0, z=10.0, h=1.0, w=1.0, l=1.0, ry=0.0):
    return np.array([[x, y, z, h, w, l, ry]])


# ---------------------------------------------------------------- corners

def test_corners_of_axis_aligned_box_by_hand():
    # l=4 along x, w=2 along z, h=1 upwards (-y), bottom centre at the origin
    c = box3d_corners(box(z=0.0, h=1.0, w=2.0, l=4.0))[0]
    expected = np.array([
        [2, 0, 1], [2, 0, -1], [-2, 0, -1], [-2, 0, 1],
        [2, -1, 1], [2, -1, -1], [-2, -1, -1], [-2, -1, 1],
    ], dtype=float)
    np.testing.assert_allclose(c, expected, atol=1e-12)


def test_corners_rotation_heading_plus_z():
    # ry = -pi/2: the length axis (front, local +x) points along camera +z
    c = box3d_corners(box(z=0.0, h=1.0, w=2.0, l=4.0, ry=-math.pi / 2))[0]
    front = c[[0, 1]].mean(axis=0)
    np.testing.assert_allclose(front, [0, 0, 2], atol=1e-12)


def test_corners_to_box_round_trip():
    rng = np.random.default_rng(1)
    b = np.c_[rng.uniform(-20, 20, 50), rng.uniform(1, 2, 50), rng.uniform(3, 60, 50),
              rng.uniform(1, 2, 50), rng.uniform(1, 2, 50), rng.uniform(3, 5, 50), rng.uniform(-math.pi, math.pi, 50)]
    back = boxes_from_corners(box3d_corners(b))
    np.testing.assert_allclose(back[:, :6], b[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - b[:, 6]), 0, atol=1e-9)


def test_gravity_center_is_half_height_above_bottom():
    np.testing.assert_allclose(gravity_center(box(y=1.6, h=1.5)), [[0, 0.85, 10]])


# ---------------------------------------------------------------- angles

def test_alpha_ry_round_trip_and_hand_case():
    # object straight ahead: alpha == ry; object at 45 degrees to the right: alpha = ry - pi/4
    assert alpha_from_ry(0.3, 0.0, 10.0) == pytest.approx(0.3)
    assert alpha_from_ry(0.0, 10.0, 10.0) == pytest.approx(-math.pi / 4)
    rng = np.random.default_rng(2)
    ry = rng.uniform(-math.pi, math.pi, 100)
    x, z = rng.uniform(-30, 30, 100), rng.uniform(1, 70, 100)
    np.testing.assert_allclose(wrap_angle(ry_from_alpha(alpha_from_ry(ry, x, z), x, z) - ry), 0, atol=1e-12)
    a = alpha_from_ry(ry + 3 * math.pi, x, z)
    assert np.all((a >= -math.pi) & (a < math.pi))


# ---------------------------------------------------------------- projection

def test_project_point_by_hand():
    P = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    uv = project_points(np.array([[1.0, -0.5, 10.0]]), P)
    np.testing.assert_allclose(uv, [[600 + 70, 180 - 35]])


def test_point_behind_camera_has_no_pixel():
    P = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    uv = project_points(np.array([[1.0, 0, -5.0], [1.0, 0, 0.0]]), P)
    assert np.isnan(uv).all()


def test_stereo_baseline_and_disparity():
    P2 = np.array([[700.0, 0, 600, 0.06 * 700], [0, 700, 180, 0], [0, 0, 1, 0]])
    P3 = np.array([[700.0, 0, 600, -0.48 * 700], [0, 700, 180, 0], [0, 0, 1, 0]])
    assert stereo_baseline(P2, P3) == pytest.approx(0.54)
    pt = np.array([[2.0, 1.0, 20.0]])
    shift = project_points(pt, P2)[0, 0] - project_points(pt, P3)[0, 0]
    assert shift == pytest.approx(700 * 0.54 / 20)
    assert disparity(20.0, P2, P3) == pytest.approx(shift)


def test_box2d_is_projection_hull_and_truncation():
    P = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    b = box(x=0, y=1, z=10, h=2, w=2, l=2)  # spans x -1..1, y -1..1, z 9..11
    b2d, trunc = project_box3d_to_2d(b, P, image_size=(1200, 360))
    # nearest face at z = 9 bounds the projection: u = 600 +- 700/9, v = 180 +- 700/9
    np.testing.assert_allclose(b2d[0], [600 - 700 / 9, 180 - 700 / 9, 600 + 700 / 9, 180 + 700 / 9])
    assert trunc[0] == 0.0
    # shift the box so that its projection's right half leaves the image at u = 1199
    b2 = b.copy()
    b2[0, 0] = (1199 - 600) * 9 / 700  # projected centre column of the near face at the border
    full, _ = project_box3d_to_2d(b2, P)
    clipped, trunc = project_box3d_to_2d(b2, P, image_size=(1200, 360))
    assert clipped[0, 2] == 1199
    width_in = 1199 - full[0, 0]
    assert trunc[0] == pytest.approx(1 - width_in / (full[0, 2] - full[0, 0]))
    # the far face (z = 11) reaches less far left than the near one, so under half is cut
    assert full[0, 0] == pytest.approx(600 + 700 * (b2[0, 0] - 1) / 11)
    assert 0.25 < trunc[0] < 0.5


def test_box_partly_behind_camera_is_clipped_at_near_plane():
    P = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    b = box(x=0, y=1, z=0.5, h=2, w=2, l=2)  # x, y in -1..1, z from -0.5 to 1.5
    full, _ = project_box3d_to_2d(b, P)
    # the near plane z = 0.1 cuts the box: the cut face spans u = 600 -+ 700 * 1 / 0.1
    np.testing.assert_allclose(full[0], [600 - 7000, 180 - 7000, 600 + 7000, 180 + 7000])
    b2d, trunc = project_box3d_to_2d(b, P, image_size=(1200, 360))
    np.testing.assert_allclose(b2d[0], [0, 0, 1199, 359])
    assert trunc[0] == pytest.approx(1 - 1199 * 359 / 14000 ** 2)
    behind = box(z=-5)
    b2d, trunc = project_box3d_to_2d(behind, P, image_size=(1200, 360))
    assert np.isnan(b2d).all() and trunc[0] == 1.0


# ---------------------------------------------------------------- IoU

def test_iou_identical_is_exactly_one():
    rng = np.random.default_rng(3)
    b = np.c_[rng.uniform(-30, 30, 200), rng.uniform(0, 3, 200), rng.uniform(0, 70, 200),
              rng.uniform(1, 2, 200), rng.uniform(1, 2, 200), rng.uniform(3, 5, 200), rng.uniform(-4, 4, 200)]
    assert np.all(np.diag(iou_bev(b, b)) == 1.0)
    assert np.all(np.diag(iou_3d(b, b)) == 1.0)
    assert np.all(iou_bev(b, b, aligned=True) == 1.0)


def test_iou_half_length_offset_is_one_third():
    # unit boxes offset by 0.5 m along x: intersection 0.5, union 1.5
    a, b = box(), box(x=0.5)
    assert iou_bev(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert iou_3d(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_iou_45_degrees_analytic():
    # unit square vs itself rotated 45 degrees: the intersection is a regular octagon
    # of area 2 (sqrt 2 - 1) (side sqrt2 - 1 ... derived: square minus 4 corner triangles
    # of legs (1 - 1/sqrt2)), union 2 - that
    inter = 2 * (math.sqrt(2) - 1)
    expected = inter / (2 - inter)
    assert iou_bev(box(), box(ry=math.pi / 4))[0, 0] == pytest.approx(expected, abs=1e-12)


def test_iou_90_degree_rotation_and_pi_flip():
    # 4x2 box vs the same box rotated by 90 degrees: intersection is 2x2 = 4, union 8 + 8 - 4
    a = box(l=4, w=2)
    assert iou_bev(a, box(l=4, w=2, ry=math.pi / 2))[0, 0] == pytest.approx(4 / 12, abs=1e-12)
    # swapping l/w and rotating by 90 degrees is the same footprint
    assert iou_bev(a, box(l=2, w=4, ry=math.pi / 2))[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_bev(a, box(l=4, w=2, ry=math.pi))[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_iou_disjoint_touching_nested():
    a = box(l=2, w=2)
    assert iou_bev(a, box(x=5, l=2, w=2))[0, 0] == 0.0
    assert iou_bev(a, box(x=2, l=2, w=2))[0, 0] == 0.0  # shares the edge x = 1
    assert iou_bev(a, box(x=2, z=12, l=2, w=2))[0, 0] == 0.0  # shares one corner
    inner = box(l=1, w=1, ry=0.3)
    assert iou_bev(a, inner)[0, 0] == pytest.approx(1 / 4, abs=1e-12)
    assert iou_3d(box(l=2, w=2, h=2), box(l=1, w=1, h=1, y=-0.5))[0, 0] == pytest.approx(1 / 8, abs=1e-12)


def test_iou_3d_height_overlap():
    # same footprint, heights [y-h, y] = [-1, 0] and [-1.5, -0.5]: overlap 0.5 of 1 -> 1/3
    assert iou_3d(box(), box(y=-0.5))[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert iou_bev(box(), box(y=-0.5))[0, 0] == 1.0
    assert iou_3d(box(), box(y=-1.0))[0, 0] == 0.0  # touching vertically


def test_iou_symmetric_and_invariant():
    rng = np.random.default_rng(4)
    a = np.c_[rng.uniform(-3, 3, 40), rng.uniform(0, 1, 40), rng.uniform(8, 12, 40),
              rng.uniform(1, 2, 40), rng.uniform(1, 2, 40), rng.uniform(3, 5, 40), rng.uniform(-4, 4, 40)]
    b = a + rng.normal(0, 0.5, a.shape) * [1, 0.2, 1, 0.1, 0.1, 0.1, 0.5]
    i = iou_3d(a, b)
    np.testing.assert_allclose(i, iou_3d(b, a).T, atol=1e-12)
    shift = np.array([7.0, 0.0, -3.0, 0, 0, 0, 2 * math.pi])
    np.testing.assert_allclose(iou_3d(a + shift, b + shift), i, atol=1e-10)
    assert (i >= 0).all() and (i <= 1).all()


def test_vectorised_equals_loop_of_single_pairs():
    rng = np.random.default_rng(5)
    a = np.c_[rng.uniform(-3, 3, 25), np.zeros(25), rng.uniform(8, 12, 25),
              rng.uniform(1, 2, 25), rng.uniform(1, 2, 25), rng.uniform(2, 5, 25), rng.uniform(-4, 4, 25)]
    b = a[::-1] + rng.normal(0, 0.3, a.shape)
    full = iou_3d(a, b)
    loop = np.array([[iou_3d(a[i], b[j])[0, 0] for j in range(len(b))] for i in range(len(a))])
    np.testing.assert_array_equal(full, loop)
    np.testing.assert_array_equal(iou_bev(a, b[: len(a)], aligned=True), np.diag(iou_bev(a, b)))


def test_monte_carlo_area_agrees():
    rng = np.random.default_rng(6)
    for _ in range(10):
        a = np.array([[rng.uniform(-1, 1), 0, rng.uniform(-1, 1), 1, rng.uniform(1, 3), rng.uniform(1, 4), rng.uniform(-3, 3)]])
        b = np.array([[rng.uniform(-1, 1), 0, rng.uniform(-1, 1), 1, rng.uniform(1, 3), rng.uniform(1, 4), rng.uniform(-3, 3)]])
        pts = rng.uniform(-4, 4, size=(200_000, 2))

        def inside(bx):
            x, z, w, l, ry = bx[0, 0], bx[0, 2], bx[0, 4], bx[0, 5], bx[0, 6]
            dx, dz = pts[:, 0] - x, pts[:, 1] - z
            along = dx * math.cos(ry) - dz * math.sin(ry)  # inverse of the corner mapping
            across = dx * math.sin(ry) + dz * math.cos(ry)
            return (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)

        ia, ib = inside(a), inside(b)
        mc = (ia & ib).sum() / max((ia | ib).sum(), 1)
        assert iou_bev(a, b)[0, 0] == pytest.approx(mc, abs=0.01)


def test_iou_2d_by_hand():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [10, 0, 20, 10]])
    np.testing.assert_allclose(iou_2d(a, b), [[50 / 150, 0.0]])


def test_empty_inputs():
    assert iou_bev(np.zeros((0, 7)), box()).shape == (0, 1)
    assert iou_3d(box(), np.zeros((0, 7))).shape == (1, 0)


# ---------------------------------------------------------------- plane

def test_plane_helpers():
    plane = normalize_plane([0, 2, 0, -3.3])  # flipped so that b < 0; height 1.65 m
    np.testing.assert_allclose(plane, [0, -1, 0, 1.65])
    assert plane_y(plane, 3.0, 20.0) == pytest.approx(1.65)
    tilted = normalize_plane([0, -1, 0.02, 1.65])
    # plane rises/falls with z: y = (0.02 z + 1.65) / 1 ... divided by the norm consistently
    assert plane_y(tilted, 0.0, 10.0) == pytest.approx(1.65 + 0.2)
    assert height_above_plane(plane, np.array([0, 1.65 - 0.5, 5.0])) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        normalize_plane([0, 0, 0, 1])


def test_slide_along_ray_by_hand():
    from tlnet.geometry import camera_center, project_points, slide_along_ray

    P = np.array([[700.0, 0, 600, 0], [0, 700.0, 180, 0], [0, 0, 1, 0]])  # camera at the origin
    box = np.array([[2.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.4]])
    out = slide_along_ray(box, P, 10.0)
    np.testing.assert_allclose(out[0], [3.0, 2.475, 30.0, 1.5, 1.6, 3.9, 0.4])
    # a camera off the origin (KITTI's camera 2 sits at x = -0.062): the bottom centre keeps its pixel
    P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
    c = camera_center(P2)
    np.testing.assert_allclose(P2 @ np.append(c, 1.0), 0, atol=1e-9)
    moved = slide_along_ray(np.repeat(box, 2, 0), P2, np.array([-1.0, 4.0]))
    np.testing.assert_allclose(moved[:, 2], [19.0, 24.0])
    np.testing.assert_allclose(project_points(moved[:, :3], P2), project_points(np.repeat(box[:, :3], 2, 0), P2),
                               atol=1e-9)
