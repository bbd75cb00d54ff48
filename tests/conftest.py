import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = Path(os.environ.get("TLNET_KITTI_SAMPLES", REPO.parent / "shared" / "data" / "kitti_samples"))

# A KITTI-like camera pair used by hand-computed tests (values of KITTI frame 000107).
F = 721.5377
P2_KITTI = np.array([[F, 0.0, 609.5593, 44.85728], [0.0, F, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
P3_KITTI = np.array([[F, 0.0, 609.5593, -339.5242], [0.0, F, 172.854, 2.199936], [0.0, 0.0, 1.0, 0.002729905]])


@pytest.fixture
def kitti_samples():
    if not (KITTI_SAMPLES / "training").is_dir():
        pytest.skip(f"real KITTI sample frames not found at {KITTI_SAMPLES}")
    return KITTI_SAMPLES


# A two-frame stereo dataset with two painted cars (enough for a tiny model to learn one frame);
# tests/test_model.py and tests/test_checkpoint.py train on it.
SCENE_W, SCENE_H = 1242, 375
CARS = np.array([[-2.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.3], [4.0, 1.65, 25.0, 1.5, 1.7, 4.1, -1.2]])


def paint(P, rng):
    """An image with textured rectangles where the cars project (enough to learn one frame)."""
    from tlnet.geometry import project_box3d_to_2d

    img = rng.integers(60, 120, size=(SCENE_H, SCENE_W, 3), dtype=np.uint8)
    b2d, _ = project_box3d_to_2d(CARS, P, (SCENE_W, SCENE_H))
    for k, (x1, y1, x2, y2) in enumerate(b2d.astype(int)):
        patch = rng.integers(0, 255, size=(y2 - y1, x2 - x1, 3), dtype=np.uint8)
        patch[..., k] = 250
        img[y1:y2, x1:x2] = patch
    return img


def write_two_car_scene(root: Path) -> Path:
    """Write the two-frame dataset under ``root`` (KITTI layout, train split only)."""
    from PIL import Image

    from tlnet.data.kitti import Objects, format_calib, format_plane, write_labels
    from tlnet.geometry import alpha_from_ry, project_box3d_to_2d

    t = root / "training"
    for d in ("image_2", "image_3", "calib", "label_2", "planes"):
        (t / d).mkdir(parents=True)
    rng = np.random.default_rng(0)
    ids = ["000000", "000001"]
    for fid in ids:
        Image.fromarray(paint(P2_KITTI, rng)).save(t / "image_2" / f"{fid}.png")
        Image.fromarray(paint(P3_KITTI, rng)).save(t / "image_3" / f"{fid}.png")
        (t / "calib" / f"{fid}.txt").write_text(format_calib({"P0": P2_KITTI, "P1": P2_KITTI, "P2": P2_KITTI,
                                                             "P3": P3_KITTI}))
        (t / "planes" / f"{fid}.txt").write_text(format_plane([0, -1, 0, 1.65]))
        b2d, trunc = project_box3d_to_2d(CARS, P2_KITTI, (SCENE_W, SCENE_H))
        write_labels(t / "label_2" / f"{fid}.txt", Objects(
            types=["Car", "Car"], truncated=trunc, occluded=np.zeros(2, np.int64),
            alpha=alpha_from_ry(CARS[:, 6], CARS[:, 0], CARS[:, 2]), box2d=b2d, boxes=CARS))
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("".join(i + "\n" for i in ids))
    return root


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The two-car scene, written once per test module (a module may define its own `scene`)."""
    return write_two_car_scene(tmp_path_factory.mktemp("scene"))
