"""Training augmentations: the horizontal flip (mirrored scene, flipped images, swapped stereo
pair) and the zoom (a cropped and resized input, projections moved with it)."""

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.geometry import (
    box3d_corners, disparity, mirror_boxes, mirror_plane, mirror_projection, plane_y, project_box3d_to_2d,
    project_points,
)
from tlnet.model.detector import make_input
from tlnet.model.inputs import FrameInput, random_zoom, to_input_coords, zoom_affine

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



def test_zoom_affine_hand_computed():
    # a 96 x 48 image at a 48 x 24 input (r = 0.5); a 24 x 12 window at input (4, 6): x2.
    # Original pixel 8 sits at input (8 + 0.5) * 0.5 = 4.25, 0.25 into the window, which the
    # resize puts at 0.5 in the zoomed input = zoomed pixel 0.5 / 0.5 - 0.5 = 0.5
    A = zoom_affine((96, 48), (48, 24), (4, 6, 24, 12))
    np.testing.assert_allclose(A, [[2.0, 0.0, 0.5 - 16.0], [0.0, 2.0, 0.5 - 24.0], [0.0, 0.0, 1.0]])
    assert np.isclose(A[0, 0] * 8 + A[0, 2], 0.5)
    # no zoom, no shift: the identity
    np.testing.assert_allclose(zoom_affine((96, 48), (48, 24), (0, 0, 48, 24)), np.eye(3))


def _blob_input(P2, P3, centre, size=(192, 96), input_size=(96, 48)):
    """A FrameInput whose images hold one smooth blob at the projection of ``centre``."""
    (w, h), (w_in, h_in) = size, input_size
    views = []
    for P in (P2, P3):
        u, v = project_points(np.asarray([centre]), P)[0]
        x_in, y_in = to_input_coords(u, w_in / w), to_input_coords(v, h_in / h)
        yy, xx = np.mgrid[0:h_in, 0:w_in] + 0.5  # input pixel centres
        views.append(np.exp(-((xx - x_in) ** 2 + (yy - y_in) ** 2) / (2 * 3.0 ** 2)))
    images = torch.tensor(np.stack(views), dtype=torch.float32)[:, None].expand(2, 3, h_in, w_in).contiguous()
    box = np.array([[40.0, 30.0, 80.0, 60.0], [150.0, 10.0, 191.0, 40.0]])  # the second runs off a zoom
    return FrameInput(images, P2, P3, size, np.array([0.0, -1.0, 0.0, 1.65]), np.zeros((2, 7)), box,
                      gt_labels=np.array([0, 0]))


def _centroid(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]] + 0.5
    wgt = np.clip(img, 0, None)
    return (wgt * xx).sum() / wgt.sum(), (wgt * yy).sum() / wgt.sum()


def test_zoomed_images_and_projections_agree_in_both_views():
    f = 100.0
    P2 = np.array([[f, 0.0, 95.5, 0.0], [0.0, f, 47.5, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P3 = P2.copy()
    P3[0, 3] = -f * 0.5
    centre = [0.4, 0.2, 12.0]
    inp = _blob_input(P2, P3, centre)
    z = inp.zoom(1.5, 10, 6)  # a 64 x 32 window of the 96 x 48 input
    assert z.images.shape == inp.images.shape
    for view, P in zip(z.images, (z.P2, z.P3)):
        u, v = project_points(np.asarray([centre]), P)[0]
        cx, cy = _centroid(view[0].numpy())
        assert abs(cx - to_input_coords(u, 0.5)) < 0.05 and abs(cy - to_input_coords(v, 0.5)) < 0.05
    # still rectified (one row for a point in both views), the disparity scaled by the zoom
    pt = np.array([centre])
    assert np.isclose(project_points(pt, z.P2)[0, 1], project_points(pt, z.P3)[0, 1])
    assert np.isclose(disparity(12.0, z.P2, z.P3), 1.5 * disparity(12.0, P2, P3))
    # the first 2D box moves by the affine; the second leaves the frame by over half and goes
    A = zoom_affine((192, 96), (96, 48), (10, 6, 64, 32))
    assert len(z.gt_box2d) == 1 and list(z.gt_labels) == [0]
    np.testing.assert_allclose(z.gt_box2d[0], [1.5 * 40 + A[0, 2], 1.5 * 30 + A[1, 2], 1.5 * 80 + A[0, 2],
                                               1.5 * 60 + A[1, 2]])
    with pytest.raises(ValueError, match="leaves"):
        inp.zoom(1.5, 40, 0)


def test_random_zoom_leaves_half_the_frames_and_draws_only_when_asked(scene):  # noqa: F811
    cfg = make_config("tiny", mode="stereo")
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
    zoomed = 0
    for k in range(40):
        out = random_zoom(inp, 1.4, np.random.default_rng(k))
        if out is inp:
            continue
        zoomed += 1
        scale = out.P2[0, 0] / inp.P2[0, 0]
        assert 1.0 <= scale <= 1.4 * 1.05  # the window is a whole number of input pixels
        np.testing.assert_allclose(out.P3[:, :3], out.P2[:, :3])  # the pair stays rectified
    assert 10 <= zoomed <= 30
