import numpy as np
from PIL import Image

from tlnet.viz import box_edges_2d, save_detection_figure

from conftest import P2_KITTI, P3_KITTI


def test_box_edges_project_and_clip():
    box = np.array([[0.0, 1.6, 10.0, 1.5, 1.6, 3.9, 0.0]])
    segs = box_edges_2d(box, P2_KITTI)
    assert len(segs) == 12 and np.isfinite(np.array(segs)).all()
    behind = np.array([[0.0, 1.6, -10.0, 1.5, 1.6, 3.9, 0.0]])
    assert box_edges_2d(behind, P2_KITTI) == []
    straddling = np.array([[0.0, 1.6, 0.5, 1.5, 1.6, 3.9, np.pi / 2]])  # z from -1.45 to 2.45
    segs = box_edges_2d(straddling, P2_KITTI)
    assert 0 < len(segs) <= 12 and np.isfinite(np.array(segs)).all()


def test_detection_figure_is_a_png(tmp_path):
    img = np.full((375, 1242, 3), 90, np.uint8)
    gt = np.array([[0.0, 1.6, 15.0, 1.5, 1.6, 3.9, 0.3]])
    path = save_detection_figure(tmp_path / "f.png", img, P2_KITTI, img, P3_KITTI, gt=gt, pred=gt + 0.2, scores=[0.9])
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 800


def test_detect_without_model_says_how_to_get_one(tmp_path, monkeypatch, capsys):
    from tlnet.cli import main

    monkeypatch.chdir(tmp_path)
    img = tmp_path / "l.png"
    Image.fromarray(np.zeros((20, 40, 3), np.uint8)).save(img)
    calib = tmp_path / "c.txt"
    calib.write_text("P2: " + " ".join(map(str, P2_KITTI.ravel())) + "\n")
    assert main(["detect", "--left", str(img), "--calib", str(calib)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tlnet detect: error: no --checkpoint given") and "tlnet demo" in err and "\n" not in err


def test_video_frame_draws_boxes_in_the_image_and_the_birds_eye_view_only():
    from tlnet.viz import PRED_COLOUR, detection_frame

    h, w = 375, 1242
    left = np.zeros((h, w, 3), np.uint8)
    car = np.array([[2.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.3]])
    aside = np.array([[-60.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.0]])  # far outside the view and the BEV
    frame = detection_frame(left, P2_KITTI, np.concatenate([car, aside]), [0.9, 0.8])
    side = h - 1  # even
    assert frame.shape == (side, w + side + (w + side) % 2, 3)
    orange = np.all(frame == np.array(Image.new("RGB", (1, 1), PRED_COLOUR).getpixel((0, 0))), axis=2)
    cols = np.flatnonzero(orange.any(axis=0))
    (u1, u2), (v1, v2) = [(np.nanmin(c), np.nanmax(c)) for c in zip(*[p for seg in box_edges_2d(car, P2_KITTI)
                                                                      for p in seg])]
    in_image = cols[cols < w]
    assert u1 - 3 <= in_image.min() and in_image.max() <= u2 + 3  # only the car's projection
    # in the bird's-eye view (60 m tall, the camera at the bottom centre) the car sits 20 m up, 2 m right
    bev = orange[:, w:]
    rows, bcols = np.nonzero(bev)
    scale = side / 60.0
    assert abs(np.median(rows) - (side - 1 - 20 * scale)) < 3 * scale
    assert abs(np.median(bcols) - (side / 2 + 2 * scale)) < 3 * scale
