"""One's own stereo rig: OpenCV calibration -> KITTI calib (``tlnet calib``), raw KITTI calib files."""

import json

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from tlnet.cli import main  # noqa: E402
from tlnet.data.kitti import read_calib, read_plane  # noqa: E402
from tlnet.data.rig import ground_plane, maps_path, read_opencv_stereo, rectify, remap_pair  # noqa: E402
from tlnet.errors import TLNetError  # noqa: E402

SIZE = (1280, 400)
NOISE_PX = 0.05  # std of the corner detections' noise
# the true rig: two slightly different cameras, the right one 0.3 m to the right, turned a little
K1 = np.array([[700.0, 0, 642.0], [0, 702.0, 198.0], [0, 0, 1]])
K2 = np.array([[705.0, 0, 636.0], [0, 704.0, 203.0], [0, 0, 1]])
D1 = np.array([-0.28, 0.09, 0.0005, -0.0003, 0.0])
D2 = np.array([-0.26, 0.08, -0.0004, 0.0002, 0.0])
R_TRUE = cv2.Rodrigues(np.array([0.004, -0.012, 0.002]))[0]
T_TRUE = np.array([-0.30, 0.004, 0.002])


def _board_views(rng, n=24):
    """Checkerboard corners (9 x 6, 8 cm squares) in n poses seen by both cameras, with noise."""
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 0.08
    board = np.concatenate([grid - grid.mean(0), np.zeros((len(grid), 1))], 1).astype(np.float32)
    objs, left, right = [], [], []
    while len(objs) < n:
        rvec = rng.normal(0, 0.35, 3)
        tvec = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.3, 0.3), rng.uniform(1.5, 4.0)])
        pts = []
        for K, D, R, T in ((K1, D1, np.eye(3), np.zeros(3)), (K2, D2, R_TRUE, T_TRUE)):
            Rb = R @ cv2.Rodrigues(rvec)[0]
            p, _ = cv2.projectPoints(board.astype(np.float64), cv2.Rodrigues(Rb)[0], R @ tvec + T, K, D)
            pts.append(p.reshape(-1, 2) + rng.normal(0, NOISE_PX, (len(board), 2)))
        if all(((p > 20) & (p < np.array(SIZE) - 20)).all() for p in pts):
            objs.append(board)
            left.append(pts[0].astype(np.float32))
            right.append(pts[1].astype(np.float32))
    return objs, left, right


@pytest.fixture(scope="module")
def opencv_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    objs, left, right = _board_views(rng)
    _, k1, d1, _, _ = cv2.calibrateCamera(objs, left, SIZE, None, None)
    _, k2, d2, _, _ = cv2.calibrateCamera(objs, right, SIZE, None, None)
    err, k1, d1, k2, d2, R, T, _, _ = cv2.stereoCalibrate(objs, left, right, k1, d1, k2, d2, SIZE,
                                                          flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    assert err < 0.2  # the calibration itself converged (RMS reprojection error, px)
    path = tmp_path_factory.mktemp("rig") / "stereo.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, m in (("K1", k1), ("D1", d1), ("K2", k2), ("D2", d2), ("R", R), ("T", T)):
        fs.write(name, m)
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.release()
    return path


def test_converted_calib_projects_where_cv2_rectifies_the_raw_points(opencv_file, tmp_path):
    out = tmp_path / "calib.txt"
    assert main(["calib", "--opencv", str(opencv_file), "--out", str(out), "--camera-height", "1.4",
                 "--pitch", "2"]) == 0
    calib = read_calib(out)
    np.testing.assert_allclose(calib.R0_rect, np.eye(3))
    assert calib.P2[0, 3] == 0 and calib.P3[0, 3] < 0
    assert abs(-calib.P3[0, 3] / calib.P3[0, 0] - 0.3) < 0.005  # the true rig's baseline, as calibrated
    with np.load(maps_path(out)) as z:
        R1, R2, size = z["R1"], z["R2"], tuple(z["size"])
        maps = {k: z[k] for k in ("left_x", "left_y", "right_x", "right_y")}
    assert size == SIZE and maps["left_x"].shape == (SIZE[1], SIZE[0])
    # 3D points in the raw left camera's frame, seen by the calibrated raw cameras (with distortion)
    rng = np.random.default_rng(1)
    X = np.stack([rng.uniform(-6, 6, 400), rng.uniform(-1, 2, 400), rng.uniform(5, 40, 400)], 1)
    rig = read_opencv_stereo(opencv_file)
    inside = np.ones(len(X), bool)  # points both raw images see (cv2 inverts the distortion there)
    for K, D, R, T in ((rig.K1, rig.D1, np.eye(3), np.zeros(3)), (rig.K2, rig.D2, rig.R, rig.T)):
        raw = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, D)[0].reshape(-1, 2)
        inside &= ((raw >= 0) & (raw <= np.array(SIZE) - 1)).all(1)
    X = X[inside]
    assert len(X) > 150
    for K, D, R, T, Rr, P in ((rig.K1, rig.D1, np.eye(3), np.zeros(3), R1, calib.P2),
                              (rig.K2, rig.D2, rig.R, rig.T, R2, calib.P3)):
        raw, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, D)
        # where cv2 puts those raw pixels once rectified (its distortion inverted to convergence:
        # the default 5 iterations leave 0.1 px near the corners)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        rect = cv2.undistortPoints(raw, K, D, R=Rr, P=P[:, :3], criteria=criteria).reshape(-1, 2)
        # where the converted calib file projects the same points, in the rectified left frame
        Xr = (R1 @ X.T).T
        uvw = np.concatenate([Xr, np.ones((len(X), 1))], 1) @ P.T
        uv = uvw[:, :2] / uvw[:, 2:]
        assert np.abs(uv - rect).max() < 1e-4  # the goal is 0.1 px; measured 2e-12
    plane = read_plane(out.with_name("calib_plane.txt"))
    np.testing.assert_allclose(plane, [0, -np.cos(np.radians(2)), -np.sin(np.radians(2)), 1.4], atol=1e-6)
    # the maps rectify a raw pair: a bright dot lands on the same rectified row in both views
    dot = X[0]
    imgs = []
    for K, D, R, T in ((rig.K1, rig.D1, np.eye(3), np.zeros(3)), (rig.K2, rig.D2, rig.R, rig.T)):
        img = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        u, v = cv2.projectPoints(dot[None], cv2.Rodrigues(R)[0], T, K, D)[0].ravel()
        cv2.circle(img, (int(round(u)), int(round(v))), 3, (255, 255, 255), -1)
        imgs.append(img)
    rows = [np.argwhere(r[..., 0] > 128)[:, 0].mean() for r in remap_pair(*imgs, maps)]
    assert abs(rows[0] - rows[1]) < 1.0


def test_calib_refuses_bad_input_in_one_line_and_writes_nothing(opencv_file, tmp_path, capsys):
    text = opencv_file.read_text()
    no_t = tmp_path / "no_t.yml"
    no_t.write_text(text[: text.index("T: !!opencv-matrix")] + text[text.index("image_width"):])
    out = tmp_path / "calib.txt"
    assert main(["calib", "--opencv", str(no_t), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no T in the calibration" in err and str(no_t) in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == [no_t]
    garbage = tmp_path / "garbage.yml"
    garbage.write_text("%YAML:1.0\nK1: [unclosed\n")
    assert main(["calib", "--opencv", str(garbage), "--out", str(out)]) == 2
    assert "garbage.yml" in capsys.readouterr().err and not out.exists()
    out.write_text("mine")
    assert main(["calib", "--opencv", str(opencv_file), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and out.read_text() == "mine"
    assert main(["calib", "--opencv", str(opencv_file), "--out", str(tmp_path / "c2.txt"),
                 "--camera-height", "-1"]) == 2
    assert "--camera-height" in capsys.readouterr().err
    # a calibration in millimetres, and an image size of another shape: one line each
    mm = tmp_path / "mm.yml"
    mm.write_text(text.replace("-3.0", "-300.").replace("-2.9", "-299."))
    rig = read_opencv_stereo(opencv_file)
    fs = cv2.FileStorage(str(mm), cv2.FILE_STORAGE_WRITE)
    for name, m in (("K1", rig.K1), ("D1", rig.D1), ("K2", rig.K2), ("D2", rig.D2), ("R", rig.R), ("T", rig.T * 1000)):
        fs.write(name, m)
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.release()
    assert main(["calib", "--opencv", str(mm), "--out", str(tmp_path / "c3.txt")]) == 2
    assert "millimetres" in capsys.readouterr().err
    odd = tmp_path / "odd.yml"
    odd.write_text(text.replace("image_width", "image_size: {width: 1280, height: 400}\nimage_w"))
    assert main(["calib", "--opencv", str(odd), "--out", str(tmp_path / "c4.txt")]) in (0, 2)
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") <= 1


def test_json_calibration_and_a_swapped_pair(opencv_file, tmp_path):
    rig = read_opencv_stereo(opencv_file)
    plain = {"K1": rig.K1.tolist(), "D1": rig.D1.tolist(), "K2": rig.K2.tolist(), "D2": rig.D2.tolist(),
             "R": rig.R.tolist(), "T": rig.T.tolist(), "image_size": list(SIZE)}
    (tmp_path / "rig.json").write_text(json.dumps(plain))
    again = read_opencv_stereo(tmp_path / "rig.json")
    np.testing.assert_allclose(again.T, rig.T)
    assert again.size == SIZE
    np.testing.assert_allclose(rectify(again).P3, rectify(rig).P3)
    swapped = dict(plain, T=(-rig.T).tolist())
    (tmp_path / "swapped.json").write_text(json.dumps(swapped))
    with pytest.raises(TLNetError, match="left of camera 1"):
        rectify(read_opencv_stereo(tmp_path / "swapped.json"))


def test_ground_plane_by_hand():
    np.testing.assert_allclose(ground_plane(1.65), [0, -1, 0, 1.65])
    a, b, c, d = ground_plane(1.2, 30.0)
    assert (a, d) == (0.0, 1.2) and b == pytest.approx(-np.sqrt(3) / 2) and c == pytest.approx(-0.5)
    # a point on the road straight below the camera, seen from a camera pitched 30 degrees down
    t = np.radians(30)
    below = np.array([0, 1.2 * np.cos(t), 1.2 * np.sin(t)])  # world (0, 1.2, 0) in the pitched frame
    assert np.dot([a, b, c], below) + d == pytest.approx(0.0, abs=1e-12)


def test_kitti_raw_cam_to_cam_reads_as_a_calib_file(tmp_path):
    P2 = [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884]
    P3 = [721.5377, 0, 609.5593, -339.5242, 0, 721.5377, 172.854, 2.199936, 0, 0, 1, 0.002729905]
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02",
             "S_00: 1.392000e+03 5.120000e+02", "R_rect_00: " + " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"]),
             "P_rect_02: " + " ".join(map(str, P2)), "P_rect_03: " + " ".join(map(str, P3))]
    (tmp_path / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    calib = read_calib(tmp_path / "calib_cam_to_cam.txt")
    np.testing.assert_allclose(calib.P2.ravel(), P2)
    np.testing.assert_allclose(calib.P3.ravel(), P3)


def test_synth_renders_through_the_converted_rig(opencv_file, tmp_path, capsys):
    out = tmp_path / "calib.txt"
    assert main(["calib", "--opencv", str(opencv_file), "--out", str(out)]) == 0
    assert main(["synth", "--out", str(tmp_path / "ds"), "--frames", "2", "--calib", str(out), "--camera-height",
                 "1.4", "--workers", "1", "--no-progress"]) == 0
    capsys.readouterr()
    written = read_calib(tmp_path / "ds" / "training" / "calib" / "000000.txt")
    np.testing.assert_allclose(written.P3, read_calib(out).P3)
    from PIL import Image

    with Image.open(tmp_path / "ds" / "training" / "image_3" / "000001.png") as im:
        assert im.size == SIZE  # the size tlnet calib recorded beside calib.txt
