"""Stereo RoIs: each 3D box is cropped from the left map where P2 projects it and from the
right map where P3 projects it (also after the horizontal flip, which swaps the views).

The expected RoIs are computed here by hand (corners through P, min/max, scaled to the
input size) and the crops are checked on marker maps whose bright squares exist only
where the correct view's projection lands, so a P2/P3 mix-up, a swapped batch index or
swapped outputs leave a crop dark or with the wrong marker.
"""

import dataclasses

import numpy as np
import pytest
import torch
from torchvision.ops import roi_align

from tlnet.config import make_config
from tlnet.geometry import (
    camera_center, disparity, mirror_boxes, project_box3d_to_2d, stereo_baseline,
)
from tlnet.model.detector import FrameInput, TLNet

from conftest import P2_KITTI, P3_KITTI

W, H = 1242, 375
# thin boxes near the camera (0.2 m wide, baseline 0.53 m): the left and right RoIs of a
# box are several pixels apart, so a crop at the other view's place reads nothing
BOXES = np.array([[-1.0, 0.9, 4.0, 1.0, 0.2, 0.2, 0.0],   # x, y, z, h, w, l, ry
                  [1.2, 1.2, 5.0, 1.0, 0.2, 0.2, 0.4]])
LEFT_MARK, RIGHT_MARK = 1.0, 2.0  # marker values of the left and right maps (channel = box index)


@pytest.fixture(scope="module")
def model():
    cfg = make_config("tiny", mode="stereo")
    torch.manual_seed(0)
    return TLNet(cfg.model).eval()


def hand_corners(box):
    """The 8 corners of one (x, y, z, h, w, l, ry) box, written out: l along the heading,
    w across it, y pointing down from the bottom face (KITTI camera frame)."""
    x, y, z, h, w, l, ry = box
    out = []
    for a in (-l / 2, l / 2):
        for c in (-w / 2, w / 2):
            for dy in (0.0, -h):
                out.append([x + a * np.cos(ry) + c * np.sin(ry), y + dy, z - a * np.sin(ry) + c * np.cos(ry)])
    return np.array(out)


def hand_box2d(box, P):
    """2D box of the projected corners, in original-image pixels (the boxes here are in view)."""
    uvw = np.c_[hand_corners(box), np.ones(8)] @ np.asarray(P).T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    assert u.min() > 0 and u.max() < W - 1 and v.min() > 0 and v.max() < H - 1  # no clipping involved
    return np.array([u.min(), v.min(), u.max(), v.max()])


def scale(model):
    sx, sy = model.input_size[0] / W, model.input_size[1] / H
    return np.array([sx, sy, sx, sy])


def to_input(b, model):
    """(N, 4) original-image boxes (pixel centres at integers) in the model's input
    coordinates (pixel j over [j, j + 1)): (u + 0.5) * s."""
    return (b + 0.5) * scale(model)


def frame(model, P2=P2_KITTI, P3=P3_KITTI, images=None):
    w_in, h_in = model.input_size
    if images is None:
        images = torch.randn(2, 3, h_in, w_in, generator=torch.Generator().manual_seed(1))
    return FrameInput(images, np.array(P2, dtype=np.float64), np.array(P3, dtype=np.float64), (W, H),
                      np.array([0.0, -1.0, 0.0, 1.65]), BOXES.copy(), np.zeros((len(BOXES), 4)), "synthetic")


def marker_images(model, rois_left, rois_right):
    """(2, 3, H_in, W_in) map, zero except: in the left map (batch 0) channel k = LEFT_MARK
    on the pixels under box k's left RoI, in the right map (batch 1) channel k = RIGHT_MARK
    under its right RoI (one pixel of margin, so every bilinear sample inside reads it)."""
    w_in, h_in = model.input_size
    m = torch.zeros(2, 3, h_in, w_in)
    for view, rois, value in ((0, rois_left, LEFT_MARK), (1, rois_right, RIGHT_MARK)):
        for k, (x1, y1, x2, y2) in enumerate(rois):
            m[view, k, int(np.floor(y1)) - 1: int(np.ceil(y2)) + 2, int(np.floor(x1)) - 1: int(np.ceil(x2)) + 2] = value
    return m


def assert_marked(crops, value):
    """Crop k holds `value` everywhere in channel k and nothing elsewhere."""
    for k in range(len(crops)):
        np.testing.assert_allclose(crops[k, k].numpy(), value, atol=1e-5, err_msg=f"box {k}")
        others = [c for c in range(crops.shape[1]) if c != k]
        assert crops[k, others].abs().max() < 1e-6, f"box {k} reads another box's marker"


def expected_rois(model, boxes, P2, P3):
    left = to_input(np.stack([hand_box2d(b, P2) for b in boxes]), model)
    right = to_input(np.stack([hand_box2d(b, P3) for b in boxes]), model)
    return left, right


def test_hand_corners_are_the_library_corners():
    # guards the hand computation itself (it must agree with the library's box convention)
    for box in BOXES:
        for P in (P2_KITTI, P3_KITTI):
            ref, _ = project_box3d_to_2d(box[None], P, (W, H))
            np.testing.assert_allclose(hand_box2d(box, P), ref[0], atol=1e-9)


def test_right_roi_is_the_p3_projection(model):
    rois = model.project_rois(BOXES, frame(model)).double().numpy()
    assert rois.shape == (2, len(BOXES), 5)
    np.testing.assert_array_equal(rois[0, :, 0], 0)  # left view reads batch 0 (left map)
    np.testing.assert_array_equal(rois[1, :, 0], 1)  # right view reads batch 1 (right map)
    left, right = expected_rois(model, BOXES, P2_KITTI, P3_KITTI)
    np.testing.assert_allclose(rois[0, :, 1:], left, atol=1e-4)
    np.testing.assert_allclose(rois[1, :, 1:], right, atol=1e-4)
    # the right RoI is the left one shifted left by the disparity f*b/z of the corners that
    # bound it (between the box's near and far faces), times the input scale; rows agree
    sx = scale(model)[0]
    z = BOXES[:, 2]
    half = np.hypot(BOXES[:, 4], BOXES[:, 5]) / 2
    shift = rois[0, :, [1, 3]] - rois[1, :, [1, 3]]  # (2 edges, N)
    assert (shift > 0).all()
    assert (shift <= disparity(z - half, P2_KITTI, P3_KITTI) * sx + 0.01).all()
    assert (shift >= disparity(z + half, P2_KITTI, P3_KITTI) * sx - 0.01).all()
    np.testing.assert_allclose(shift.mean(0), disparity(z, P2_KITTI, P3_KITTI) * sx, rtol=0.05)
    np.testing.assert_allclose(rois[0, :, [2, 4]], rois[1, :, [2, 4]], atol=0.1)


def test_car_rois_are_the_clipped_projections_in_both_views(model):
    # ordinary cars, one cut by the left image border (clipped to the original image, then scaled)
    cars = np.array([[-2.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.3], [4.0, 1.7, 25.0, 1.5, 1.7, 4.1, -1.2],
                     [-6.5, 1.6, 7.0, 1.5, 1.6, 3.9, 1.4]])
    inp = dataclasses.replace(frame(model), gt_boxes=cars)
    rois = model.project_rois(cars, inp).double().numpy()
    left, _ = project_box3d_to_2d(cars, P2_KITTI, (W, H))
    right, _ = project_box3d_to_2d(cars, P3_KITTI, (W, H))
    assert left[2, 0] == 0 and right[2, 0] == 0  # the third car is truncated in both views
    np.testing.assert_allclose(rois[0, :, 1:], to_input(left, model), atol=1e-4)
    np.testing.assert_allclose(rois[1, :, 1:], to_input(right, model), atol=1e-4)
    assert (rois[1, :2, [1, 3]] < rois[0, :2, [1, 3]]).all()  # the uncut cars: right RoI left of the left one


def test_left_and_right_rois_do_not_overlap(model):
    # the precondition of the crop tests below: a crop taken at the wrong view's place is empty
    left, right = expected_rois(model, BOXES, P2_KITTI, P3_KITTI)
    assert (right[:, 2] + 3 < left[:, 0]).all()
    assert left[0, 2] + 3 < right[1, 0]  # and the boxes are apart


@pytest.mark.parametrize("stage", ["rpn", "refine"])
def test_right_crop_reads_the_p3_place_of_the_right_map(model, stage):
    left, right = expected_rois(model, BOXES, P2_KITTI, P3_KITTI)
    inp = frame(model, images=marker_images(model, left, right))
    fmap = inp.images  # the marker map stands for the feature map (an identity backbone)
    size = (model.cfg.rpn_roi_size if stage == "rpn" else model.cfg.refine_roi_size) * \
        model.cfg.coherence_pool[0 if stage == "rpn" else 1]
    crop_l, crop_r = model.roi_crops(fmap, BOXES, inp, stage)
    assert crop_l.shape == crop_r.shape == (len(BOXES), 3, size, size)
    assert_marked(crop_l, LEFT_MARK)
    assert_marked(crop_r, RIGHT_MARK)
    # the same crops from precomputed RoIs
    crop_l2, crop_r2 = model.roi_crops(fmap, None, inp, stage, rois=model.project_rois(BOXES, inp))
    torch.testing.assert_close(crop_l2, crop_l)
    torch.testing.assert_close(crop_r2, crop_r)
    # the check has teeth: with P3 replaced by P2 the right crop lands off the right marker
    wrong = dataclasses.replace(inp, P3=inp.P2.copy())
    crop_l3, crop_r3 = model.roi_crops(fmap, BOXES, wrong, stage)
    assert_marked(crop_l3, LEFT_MARK)
    assert crop_r3.abs().max() < 1e-6


def test_flip_swaps_the_cameras_geometrically(model):
    f = frame(model).flip()
    # the mirrored right camera is the new left one: it sits to the left, the baseline is kept
    assert camera_center(f.P2)[0] < camera_center(f.P3)[0]
    gap = np.linalg.norm(camera_center(f.P2) - camera_center(f.P3))
    np.testing.assert_allclose(gap, np.linalg.norm(camera_center(P2_KITTI) - camera_center(P3_KITTI)), rtol=1e-9)
    # (stereo_baseline reads P[0, 3] only: the mirrored tz column moves it by 5e-5 relative)
    np.testing.assert_allclose(stereo_baseline(f.P2, f.P3), stereo_baseline(P2_KITTI, P3_KITTI), rtol=1e-3)
    np.testing.assert_allclose(f.gt_boxes, mirror_boxes(BOXES))
    rois = model.project_rois(f.gt_boxes, f).double().numpy()
    np.testing.assert_array_equal(rois[:, :, 0], [[0, 0], [1, 1]])
    # hand-computed: in the mirrored pair the new right view is the mirrored old left view
    # (column u -> W - 1 - u) and the new left view the mirrored old right view
    left, right = (np.stack([hand_box2d(b, P) for b in BOXES]) for P in (P2_KITTI, P3_KITTI))

    def mirrored(b):
        return to_input(np.stack([(W - 1) - b[:, 2], b[:, 1], (W - 1) - b[:, 0], b[:, 3]], 1), model)

    np.testing.assert_allclose(rois[1, :, 1:], mirrored(left), atol=1e-4)
    np.testing.assert_allclose(rois[0, :, 1:], mirrored(right), atol=1e-4)
    # and it is again a left view right of the right view: positive disparity
    assert (rois[0, :, 1] > rois[1, :, 1]).all() and (rois[0, :, 3] > rois[1, :, 3]).all()


@pytest.mark.parametrize("stage", ["rpn", "refine"])
def test_flipped_right_crop_reads_the_mirrored_projection(model, stage):
    left, right = expected_rois(model, BOXES, P2_KITTI, P3_KITTI)
    f = frame(model, images=marker_images(model, left, right)).flip()
    # flip() mirrors and swaps the images: the new right map is the mirrored old left map,
    # so the new right crop must find the old left marker, and the new left crop the old right one
    crop_l, crop_r = model.roi_crops(f.images, f.gt_boxes, f, stage)
    assert_marked(crop_l, RIGHT_MARK)
    assert_marked(crop_r, LEFT_MARK)
    wrong = dataclasses.replace(f, P3=f.P2.copy())
    assert model.roi_crops(f.images, f.gt_boxes, wrong, stage)[1].abs().max() < 1e-6
    # mirroring back gives the original crops
    back = f.flip()
    crop_l2, crop_r2 = model.roi_crops(back.images, back.gt_boxes, back, stage)
    assert_marked(crop_l2, LEFT_MARK)
    assert_marked(crop_r2, RIGHT_MARK)


# ------------------------------------------------------------------ projected pixels into the input

def test_pixel_coordinates_map_into_the_input_with_their_centres_kept():
    from tlnet.model.alignment import input_projection
    from tlnet.model.inputs import to_input_coords

    # by hand, an image 100 px wide shown at 50 (s = 0.5): original pixel 0 (u in [-0.5, 0.5))
    # is the left half of input pixel 0 ([0, 1)), its centre at 0.25; u = 0.5, where pixels 0
    # and 1 meet, is input pixel 0's centre 0.5; the last pixel's centre u = 99 is 49.75
    np.testing.assert_allclose(to_input_coords(np.array([0.0, 0.5, 99.0]), 0.5), [0.25, 0.5, 49.75])
    # the mapping of format-1 checkpoints: half an original pixel (0.25 input pixels) low
    np.testing.assert_allclose(to_input_coords(np.array([0.0, 0.5, 99.0]), 0.5, False), [0.0, 0.25, 49.5])
    # RoIAlign (aligned=True) on a ramp whose input pixel j holds j: a tiny RoI centred on a
    # mapped coordinate reads the input pixel index the resize puts u at, (u + 0.5) s - 0.5:
    # the alignment's own mapping (input_projection)
    s, u = 0.5, np.array([10.0, 37.3, 60.5])
    ramp = torch.arange(64, dtype=torch.float32).view(1, 1, 1, 64).expand(1, 1, 4, 64).contiguous()
    c = torch.as_tensor(to_input_coords(u, s), dtype=torch.float32)
    rois = torch.stack([torch.zeros(3), c - 0.01, torch.full((3,), 1.0), c + 0.01, torch.full((3,), 3.0)], 1)
    read = roi_align(ramp, rois, output_size=1, spatial_scale=1.0, sampling_ratio=1, aligned=True).flatten()
    P = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]])  # u = x / z
    expect = input_projection(P, (128, 8), (64, 4)) @ np.stack([u, np.zeros(3), np.ones(3), np.ones(3)])
    np.testing.assert_allclose(read.numpy(), (u + 0.5) * s - 0.5, atol=1e-5)
    np.testing.assert_allclose(read.numpy(), expect[0], atol=1e-5)


def test_the_pool5_cells_and_objectness_targets_keep_pixel_centres():
    from tlnet.model.anchors import centre_cells

    # a 320 x 64 image at 160 x 32 (s = 0.5, 5 cells of 32 input px, i.e. 64 original px):
    # u = 63.2 lies in original pixel 63, the last of cell 0 ([0, 64) in continuous
    # coordinates is u in [-0.5, 63.5)); the old mapping put u = 63.8 (pixel 64) in cell 0 too
    uv = np.array([[63.2, 10.0], [63.8, 10.0], [64.0, 10.0]])
    cells = centre_cells(None, None, (320, 64), (160, 32), 32, uv=uv)
    assert cells[:, 1].tolist() == [0, 1, 1]
    assert centre_cells(None, None, (320, 64), (160, 32), 32, uv=uv, pixel_centres=False)[:, 1].tolist() == [0, 0, 1]
