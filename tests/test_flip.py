"""Horizontal-flip augmentation: mirrored scene, flipped images, swapped stereo pair."""

import numpy as np
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.geometry import (
    box3d_corners, disparity, mirror_boxes, mirror_plane, mirror_projection, plane_y, project_box3d_to_2d,
    project_points,
)
from tlnet.model.detector import make_input

from conftest import P2_KITTI, P3_KITTI
from test_model import scene  # noqa: F401  (module fixture: a 2-frame stereo scene)

W, H = 1242, 375
BOXES = np.array([[-2.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.3], [4.0, 1.7, 25.0, 1.5, 1.7, 4.1, -1.2],
                  [1.0, 1.6, 8.0, 1.4, 1.6, 3.5, 3.0]])


def _sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


def test_mirrored_box_has_the_mirrored_corners():
    corners = box3d_corners(BOXES)
    mirrored = box3d_corners(mirror_boxes(BOXES))
    for c, m in zip(corners, mirrored):
        expect = c * [-1.0, 1.0, 1.0]
        np.testing.assert_allclose(_sorted_rows(m), _sorted_rows(expect), atol=1e-12)
    # hand-computed: ry 0.3 -> pi - 0.3, x -> -x
    np.testing.assert_allclose(mirror_boxes(BOXES)[0], [2.0, 1.65, 15.0, 1.5, 1.6, 3.9, np.pi - 0.3])
    np.testing.assert_allclose(mirror_boxes(mirror_boxes(BOXES)), BOXES, atol=1e-12)


def test_mirrored_projection_lands_on_the_flipped_column():
    pts = box3d_corners(BOXES).reshape(-1, 3)
    for P in (P2_KITTI, P3_KITTI):
        uv = project_points(pts, P)
        uv_m = project_points(pts * [-1.0, 1.0, 1.0], mirror_projection(P, W))
        np.testing.assert_allclose(uv_m[:, 0], (W - 1) - uv[:, 0], atol=1e-9)
        np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], atol=1e-9)


def test_mirrored_plane_holds_the_mirrored_points():
    plane = np.array([0.02, -0.999, 0.03, 1.6])
    plane /= np.linalg.norm(plane[:3])
    x, z = 3.0, 20.0
    assert np.isclose(plane_y(mirror_plane(plane), -x, z), plane_y(plane, x, z))


def test_stereo_flip_swaps_the_views_and_keeps_the_disparity_positive():
    # the new left view is the flipped right image: its boxes are the mirrored right boxes
    P2n, P3n = mirror_projection(P3_KITTI, W), mirror_projection(P2_KITTI, W)
    right, _ = project_box3d_to_2d(BOXES, P3_KITTI, (W, H))
    new_left, _ = project_box3d_to_2d(mirror_boxes(BOXES), P2n, (W, H))
    np.testing.assert_allclose(new_left, np.stack([(W - 1) - right[:, 2], right[:, 1], (W - 1) - right[:, 0],
                                                   right[:, 3]], 1), atol=1e-6)
    centre = np.array([[2.0, 1.0, 20.0]])
    d = project_points(centre, P2n)[0, 0] - project_points(centre, P3n)[0, 0]
    assert d > 0
    np.testing.assert_allclose(d, disparity(20.0, P2_KITTI, P3_KITTI), rtol=1e-3)


def test_frame_input_flip(scene):  # noqa: F811
    for mode in ("mono", "stereo"):
        cfg = make_config("tiny", mode=mode)
        inp = make_input(KittiDataset(scene, "train", stereo=mode == "stereo")[0], cfg.model)
        f = inp.flip()
        assert f.flipped and not inp.flipped
        expect = inp.images.flip(-1) if mode == "mono" else inp.images.flip(-1)[[1, 0]]
        torch.testing.assert_close(f.images, expect)
        np.testing.assert_allclose(f.gt_boxes, mirror_boxes(inp.gt_boxes))
        # the mirrored boxes project, with the new P2, onto the flipped image's 2D boxes
        proj, _ = project_box3d_to_2d(f.gt_boxes, f.P2, f.image_size)
        np.testing.assert_allclose(proj, f.gt_box2d, atol=0.02)
        back = f.flip()
        torch.testing.assert_close(back.images, inp.images)
        np.testing.assert_allclose(back.gt_boxes, inp.gt_boxes, atol=1e-12)
        np.testing.assert_allclose(back.P2, inp.P2, atol=1e-9)
        np.testing.assert_allclose(back.plane, inp.plane)
        np.testing.assert_allclose(back.gt_box2d, inp.gt_box2d, atol=0.01)  # labels hold 2 decimals
        if mode == "stereo":
            np.testing.assert_allclose(back.P3, inp.P3, atol=1e-9)

