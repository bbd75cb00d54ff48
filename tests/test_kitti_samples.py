"""Geometry and parsing on real KITTI frames (skipped when ../shared/data/kitti_samples is absent)."""

import numpy as np
import pytest

from tlnet.data.kitti import load_image, read_calib, read_labels, read_plane
from tlnet.geometry import project_box3d_to_2d, stereo_baseline


def test_every_calib_parses(kitti_samples):
    files = sorted((kitti_samples / "training" / "calib").glob("*.txt"))
    assert len(files) >= 10
    for f in files:
        c = read_calib(f)
        assert c.P2.shape == (3, 4) and c.P3.shape == (3, 4) and c.Tr_velo_to_cam.shape == (3, 4)
        assert 700 < c.P2[0, 0] < 730


def test_000107_baseline(kitti_samples):
    c = read_calib(kitti_samples / "training" / "calib" / "000107.txt")
    assert stereo_baseline(c.P2, c.P3) == pytest.approx(0.533, abs=0.001)
    left = load_image(kitti_samples / "training" / "image_2" / "000107.png")
    right = load_image(kitti_samples / "training" / "image_3" / "000107.png")
    assert left.shape == right.shape == (375, 1242, 3)


def test_projected_3d_boxes_match_2d_labels(kitti_samples):
    """Fully visible, untruncated Cars: projected 3D box bounds == label 2D box (<= 2.5 px)."""
    checked = 0
    worst = 0.0
    for lab in sorted((kitti_samples / "training" / "label_2").glob("*.txt")):
        fid = lab.stem
        obj = read_labels(lab)
        keep = np.array([t == "Car" for t in obj.types], dtype=bool) & (obj.occluded == 0) & (obj.truncated == 0)
        if not keep.any():
            continue
        calib = read_calib(kitti_samples / "training" / "calib" / f"{fid}.txt")
        h, w = load_image(kitti_samples / "training" / "image_2" / f"{fid}.png").shape[:2]
        b2d, _ = project_box3d_to_2d(obj.boxes[keep], calib.P2, image_size=(w, h))
        err = np.abs(b2d - obj.box2d[keep]).max()
        worst = max(worst, err)
        checked += int(keep.sum())
    assert checked >= 5
    assert worst <= 2.5, worst


def test_planes_are_about_camera_height_below(kitti_samples):
    for f in sorted((kitti_samples / "training" / "planes").glob("*.txt")):
        p = read_plane(f)
        assert p[1] < -0.99 and 1.4 < p[3] < 1.9
