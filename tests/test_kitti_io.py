"""KITTI file I/O: round trips, the dataset object, and one clear error per bad input."""


import numpy as np
import pytest
from PIL import Image

from tlnet.cli import main
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import (
    Objects, format_calib, format_plane, load_image, read_calib, read_labels, read_plane, read_split, write_labels,
)
from tlnet.errors import TLNetError
from tlnet.geometry import DEFAULT_PLANE

from conftest import P2_KITTI, P3_KITTI

GT_LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def make_objects(n=3, score=True):
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(-10, 10, n), rng.uniform(1, 2, n), rng.uniform(5, 50, n),
                  rng.uniform(1, 2, n), rng.uniform(1, 2, n), rng.uniform(3, 5, n), rng.uniform(-3, 3, n)]
    return Objects(types=["Car"] * n, truncated=np.zeros(n), occluded=np.zeros(n, dtype=np.int64),
                   alpha=rng.uniform(-3, 3, n), box2d=np.c_[rng.uniform(0, 500, (n, 2)), rng.uniform(600, 900, (n, 2))],
                   boxes=boxes, score=rng.uniform(0, 1, n) if score else None)


def test_read_label_line_field_order(tmp_path):
    p = tmp_path / "000000.txt"
    p.write_text(GT_LINE + "\n")
    obj = read_labels(p)
    assert obj.types == ["Car"] and obj.score is None
    # file order h w l x y z ry -> box (x, y, z, h, w, l, ry)
    np.testing.assert_allclose(obj.boxes[0], [-0.65, 1.71, 46.70, 1.65, 1.67, 3.64, -1.59])
    np.testing.assert_allclose(obj.box2d[0], [587.01, 173.33, 614.12, 200.12])
    assert obj.alpha[0] == pytest.approx(-1.58) and obj.occluded[0] == 0


def test_label_write_read_round_trip(tmp_path):
    obj = make_objects()
    write_labels(tmp_path / "r.txt", obj)
    back = read_labels(tmp_path / "r.txt", require_score=True)
    np.testing.assert_allclose(back.boxes, obj.boxes, atol=0.005)
    np.testing.assert_allclose(back.box2d, obj.box2d, atol=0.005)
    np.testing.assert_allclose(back.score, obj.score, atol=5e-5)
    assert len(open(tmp_path / "r.txt").readline().split()) == 16
    write_labels(tmp_path / "g.txt", make_objects(score=False))
    assert len(open(tmp_path / "g.txt").readline().split()) == 15


def test_empty_label_file(tmp_path):
    (tmp_path / "e.txt").write_text("")
    assert len(read_labels(tmp_path / "e.txt")) == 0
    write_labels(tmp_path / "w.txt", Objects())
    assert (tmp_path / "w.txt").read_text() == ""


@pytest.mark.parametrize("line,problem", [
    ("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71", "expected 15 or 16 fields, found 13"),
    ("Car 0.00 0 -1.58 587.01 173.33 614.12 abc 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "'abc' is not a number"),
    ("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 nan -1.59", "NaN or infinite"),
    ("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 -1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "negative box size"),
])
def test_bad_label_lines_name_file_and_line(tmp_path, line, problem):
    p = tmp_path / "000007.txt"
    p.write_text(GT_LINE + "\n" + line + "\n")
    with pytest.raises(TLNetError) as err:
        read_labels(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}:2: ") and problem in msg and "\n" not in msg


def test_result_file_needs_scores(tmp_path):
    p = tmp_path / "r.txt"
    p.write_text(GT_LINE + "\n")
    with pytest.raises(TLNetError, match=r"r.txt:1: expected 16 fields, found 15"):
        read_labels(p, require_score=True)


def test_calib_parse_by_key_and_round_trip(tmp_path):
    text = format_calib({"P0": P2_KITTI, "P1": P2_KITTI, "P2": P2_KITTI, "P3": P3_KITTI})
    # keys in any order, with an unknown key, still parse
    lines = text.strip().splitlines()
    p = tmp_path / "c.txt"
    p.write_text("\n".join(reversed(lines)) + "\nFOO: 1 2 3\n")
    c = read_calib(p)
    np.testing.assert_allclose(c.P2, P2_KITTI)
    np.testing.assert_allclose(c.P3, P3_KITTI)
    np.testing.assert_allclose(c.R0_rect, np.eye(3))


def test_calib_errors(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("P2: 1 2 3\n")
    with pytest.raises(TLNetError, match=r"c.txt:1: P2 needs 12 values, found 3"):
        read_calib(p)
    p.write_text("P2: " + " ".join(["1"] * 12) + "\n")
    c = read_calib(p)
    with pytest.raises(TLNetError, match=r"c.txt: no P3 \(right camera\)"):
        c.P3
    p.write_text("P3: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(TLNetError, match="no P2"):
        read_calib(p)
    with pytest.raises(TLNetError, match="file not found"):
        read_calib(tmp_path / "missing.txt")


def test_plane_file_and_errors(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text(format_plane([0.0, -1.0, 0.0, 1.7]))
    np.testing.assert_allclose(read_plane(p), [0, -1, 0, 1.7])
    p.write_text("# Matrix\nWIDTH 4\nHEIGHT 1\n0 2 0 -3.4\n")  # unnormalised, upside down
    np.testing.assert_allclose(read_plane(p), [0, -1, 0, 1.7])
    p.write_text("# Matrix\nWIDTH 4\nHEIGHT 1\n0 1 0\n")
    with pytest.raises(TLNetError, match=r"p.txt:4: expected 4 plane coefficients"):
        read_plane(p)


def test_split_file(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("000001\n\n000002\n")
    assert read_split(p) == ["000001", "000002"]
    p.write_text("000001\nfoo bar\n")
    with pytest.raises(TLNetError, match=r"s.txt:2: expected one numeric frame id"):
        read_split(p)


def make_dataset(root, ids=("000000", "000001"), stereo=True, planes=True, size=(64, 32)):
    t = root / "training"
    for d in ("image_2", "image_3", "calib", "label_2") + (("planes",) if planes else ()):
        (t / d).mkdir(parents=True, exist_ok=True)
    for i in ids:
        img = Image.fromarray(np.full((size[1], size[0], 3), 100, np.uint8))
        img.save(t / "image_2" / f"{i}.png")
        if stereo:
            img.save(t / "image_3" / f"{i}.png")
        (t / "calib" / f"{i}.txt").write_text(format_calib({"P0": P2_KITTI, "P1": P2_KITTI, "P2": P2_KITTI, "P3": P3_KITTI}))
        (t / "label_2" / f"{i}.txt").write_text(GT_LINE + "\n")
        if planes:
            (t / "planes" / f"{i}.txt").write_text(format_plane([0, -1, 0, 1.7]))
    (root / "ImageSets").mkdir(exist_ok=True)
    (root / "ImageSets" / "train.txt").write_text("".join(i + "\n" for i in ids))
    return root


def test_dataset_yields_stereo_frame(tmp_path):
    ds = KittiDataset(make_dataset(tmp_path), "train", stereo=True)
    f = ds[0]
    assert len(ds) == 2 and f.frame_id == "000000"
    assert f.left.shape == (32, 64, 3) and f.right.shape == (32, 64, 3)
    np.testing.assert_allclose(f.P3, P3_KITTI)
    np.testing.assert_allclose(f.plane, [0, -1, 0, 1.7])
    assert f.labels.types == ["Car"] and f.image_size == (64, 32)
    mono = KittiDataset(tmp_path, "train", stereo=False)[1]
    assert mono.right is None and mono.P3 is None


def test_dataset_default_plane_without_planes_folder(tmp_path):
    ds = KittiDataset(make_dataset(tmp_path, planes=False), "train")
    np.testing.assert_allclose(ds[0].plane, DEFAULT_PLANE)


def test_dataset_missing_right_image(tmp_path):
    make_dataset(tmp_path)
    (tmp_path / "training" / "image_3" / "000001.png").unlink()
    KittiDataset(tmp_path, "train", stereo=False)  # mono does not need it
    with pytest.raises(TLNetError, match=r"train.txt: frame 000001 of the split has no image_3/000001.png"):
        KittiDataset(tmp_path, "train", stereo=True)


def test_dataset_missing_frame_in_split(tmp_path):
    make_dataset(tmp_path)
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n000005\n")
    with pytest.raises(TLNetError, match=r"frame 000005 of the split has no image_2/000005.png"):
        KittiDataset(tmp_path, "train")


def test_dataset_stereo_without_p3(tmp_path):
    make_dataset(tmp_path)
    (tmp_path / "training" / "calib" / "000000.txt").write_text("P2: " + " ".join(map(str, P2_KITTI.ravel())) + "\n")
    with pytest.raises(TLNetError, match=r"calib/000000.txt: no P3"):
        KittiDataset(tmp_path, "train", stereo=True)[0]


def test_corrupt_and_truncated_png(tmp_path):
    make_dataset(tmp_path)
    png = tmp_path / "training" / "image_2" / "000000.png"
    data = png.read_bytes()
    png.write_bytes(data[: len(data) // 2])
    with pytest.raises(TLNetError, match=r"000000.png: corrupt or truncated image"):
        load_image(png)
    png.write_bytes(b"this is not a png")
    with pytest.raises(TLNetError, match=r"000000.png: not a readable image"):
        KittiDataset(tmp_path, "train")[0]


def test_image_size_mismatch(tmp_path):
    make_dataset(tmp_path)
    Image.fromarray(np.zeros((30, 64, 3), np.uint8)).save(tmp_path / "training" / "image_3" / "000000.png")
    with pytest.raises(TLNetError, match="right image is 64x30 but left is 64x32"):
        KittiDataset(tmp_path, "train", stereo=True)[0]


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys):
    make_dataset(tmp_path)
    (tmp_path / "training" / "label_2" / "000001.txt").write_text("Car 1 2\n")
    code = main(["inspect", "--data", str(tmp_path), "--split", "train"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1] == f"tlnet inspect: error: {tmp_path}/training/label_2/000001.txt:1: expected 15 or 16 fields, found 3"
    assert "Traceback" not in "".join(err)


def test_cli_inspect_ok(tmp_path, capsys):
    make_dataset(tmp_path)
    assert main(["inspect", "--data", str(tmp_path), "--stereo"]) == 0
    out = capsys.readouterr().out
    assert "2 frames" in out and "Car 2" in out and "0.533" in out
