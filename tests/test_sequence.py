"""``tlnet detect`` on sequences: folders of pairs, a KITTI raw drive, two videos -> results and an MP4."""

import shutil

import numpy as np
import pytest

iio = pytest.importorskip("imageio_ffmpeg")

from tlnet.cli import main  # noqa: E402
from tlnet.data.kitti import load_image, read_calib, read_labels  # noqa: E402
from tlnet.sequence import VideoWriter  # noqa: E402

from test_detect import checkpoints  # noqa: E402,F401  (module fixture: tiny mono and stereo checkpoints)
from test_model import scene  # noqa: E402,F401


def _frames(path):
    return iio.count_frames_and_secs(str(path))[0]


def _folders(scene, tmp_path, copies=3):  # noqa: F811
    """Left and right folders of ``copies`` x the scene's 2 pairs, named 000000.png, ..."""
    t = scene / "training"
    left, right = tmp_path / "L", tmp_path / "R"
    left.mkdir()
    right.mkdir()
    k = 0
    for _ in range(copies):
        for fid in ("000000", "000001"):
            shutil.copy(t / "image_2" / f"{fid}.png", left / f"{k:06d}.png")
            shutil.copy(t / "image_3" / f"{fid}.png", right / f"{k:06d}.png")
            k += 1
    return left, right, k


def test_folders_give_a_result_per_pair_and_an_mp4(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    left, right, n = _folders(scene, tmp_path)
    out = tmp_path / "out"
    calib = scene / "training" / "calib" / "000000.txt"
    assert main(["detect", "--left-dir", str(left), "--right-dir", str(right), "--calib", str(calib),
                 "--checkpoint", str(checkpoints["stereo"]), "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert f"{n} pairs" in printed.out and "pairs/s" in printed.out
    assert "detect" in printed.err  # the progress bar
    results = sorted(out.glob("*.txt"))
    assert [p.stem for p in results] == [f"{k:06d}" for k in range(n)]
    # the same pair gives the same detections wherever it sits in the sequence
    assert read_labels(results[0]).boxes.tolist() == read_labels(results[2]).boxes.tolist()
    assert _frames(out / "detections.mp4") == n
    reader = iio.read_frames(str(out / "detections.mp4"))
    meta = reader.__next__()
    reader.close()
    h, w = load_image(left / "000000.png").shape[:2]
    side = h - h % 2  # the image beside a square bird's-eye view, both sides even
    assert tuple(meta["size"]) == (w + side + (w + side) % 2, side)
    # run again: refused without --force, nothing changed
    before = (out / "000000.txt").read_text()
    assert main(["detect", "--left-dir", str(left), "--right-dir", str(right), "--calib", str(calib),
                 "--checkpoint", str(checkpoints["stereo"]), "--out", str(out)]) == 2
    assert "already holds 000000.txt and" in capsys.readouterr().err
    assert (out / "000000.txt").read_text() == before


def test_unmatched_names_and_unequal_sizes_are_refused_before_any_work(scene, checkpoints, tmp_path,  # noqa: F811
                                                                       capsys):
    from PIL import Image

    left, right, _ = _folders(scene, tmp_path, copies=1)
    (right / "000001.png").rename(right / "000009.png")
    calib = scene / "training" / "calib" / "000000.txt"
    run = ["detect", "--left-dir", str(left), "--right-dir", str(right), "--calib", str(calib),
           "--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path / "out")]
    assert main(run) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "without a partner of the same name" in err and "000001" in err
    (right / "000009.png").unlink()
    Image.new("RGB", (300, 100)).save(right / "000001.png")
    assert main(run) == 2
    assert "300x100" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    # every frame of a sequence has one size (the video's)
    Image.new("RGB", (300, 100)).save(left / "000001.png")
    assert main(run) == 2
    assert "the sequence's first image" in capsys.readouterr().err
    (left / "000001.png").unlink()
    (right / "000001.png").unlink()
    # a stereo model needs the right folder
    assert main(run[:3] + run[5:]) == 2
    assert "--right-dir" in capsys.readouterr().err


def test_two_videos_and_a_kitti_raw_drive(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    t = scene / "training"
    imgs = {side: [load_image(t / side / f"{fid}.png") for fid in ("000000", "000001", "000000")]
            for side in ("image_2", "image_3")}
    for side, name in (("image_2", "left.mp4"), ("image_3", "right.mp4")):
        w = VideoWriter(tmp_path / name)
        for im in imgs[side]:
            w.write(im[: im.shape[0] - im.shape[0] % 2, : im.shape[1] - im.shape[1] % 2])
        w.close()
    calib = t / "calib" / "000000.txt"
    assert main(["detect", "--left-video", str(tmp_path / "left.mp4"), "--right-video", str(tmp_path / "right.mp4"),
                 "--calib", str(calib), "--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path / "v"),
                 "--no-progress"]) == 0
    assert sorted(p.stem for p in (tmp_path / "v").glob("*.txt")) == ["000000", "000001", "000002"]
    assert _frames(tmp_path / "v" / "detections.mp4") == 3
    # KITTI raw: DATE/calib_cam_to_cam.txt beside DATE/DATE_drive_0001_sync/image_0{2,3}/data
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    for side, cam in (("image_2", "image_02"), ("image_3", "image_03")):
        (drive / cam / "data").mkdir(parents=True)
        for k, fid in enumerate(("000000", "000001")):
            shutil.copy(t / side / f"{fid}.png", drive / cam / "data" / f"{k:010d}.png")
    c = read_calib(calib)
    rows = ["calib_time: 09-Jan-2012 13:57:47", "P_rect_02: " + " ".join(map(str, c.P2.ravel())),
            "P_rect_03: " + " ".join(map(str, c.P3.ravel()))]
    (drive.parent / "calib_cam_to_cam.txt").write_text("\n".join(rows) + "\n")
    assert main(["detect", "--drive", str(drive), "--checkpoint", str(checkpoints["stereo"]),
                 "--out", str(tmp_path / "d"), "--no-video", "--no-progress"]) == 0
    got = sorted((tmp_path / "d").glob("*.txt"))
    assert [p.stem for p in got] == ["0000000000", "0000000001"] and not (tmp_path / "d" / "detections.mp4").exists()
    # the drive's files give what the object-format calib gives for the same pairs
    assert main(["detect", "--left", str(t / "image_2" / "000000.png"), "--right", str(t / "image_3" / "000000.png"),
                 "--calib", str(calib), "--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path / "p")]) == 0
    assert read_labels(got[0]).boxes.tolist() == read_labels(tmp_path / "p" / "000000.txt").boxes.tolist()


def test_rectify_raw_pairs_with_an_opencv_calibration(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    cv2 = pytest.importorskip("cv2")
    t = scene / "training"
    c = read_calib(t / "calib" / "000000.txt")
    K = c.P2[:, :3]
    baseline = (c.P2[0, 3] - c.P3[0, 3]) / K[0, 0]
    h, w = load_image(t / "image_2" / "000000.png").shape[:2]
    path = tmp_path / "rig.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, m in (("K1", K), ("D1", np.zeros(5)), ("K2", K), ("D2", np.zeros(5)), ("R", np.eye(3)),
                    ("T", np.array([-baseline, 0.0, 0.0]))):
        fs.write(name, m)
    fs.write("image_size", np.array([w, h], dtype=np.float64))
    fs.release()
    pair = ["--left", str(t / "image_2" / "000000.png"), "--right", str(t / "image_3" / "000000.png")]
    assert main(["detect", *pair, "--rectify", str(path), "--checkpoint", str(checkpoints["stereo"]),
                 "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "000000.txt").exists() and (tmp_path / "r" / "000000.png").exists()
    assert main(["detect", *pair, "--rectify", str(path), "--calib", str(t / "calib" / "000000.txt"),
                 "--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path / "r2")]) == 2
    assert "leave out --calib" in capsys.readouterr().err
