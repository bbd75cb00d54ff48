"""Every writer writes a file completely or not at all (tlnet.atomic).

For each kind of writer (text via ``open``, PNG via PIL, PNG via matplotlib) two checks:
on success the file is complete and the folder holds no temporary file; when the
writer fails part-way (a few bytes written, then an error, as on a full disk) the
earlier file at that path is byte-for-byte unchanged and no temporary file is left.
"""

import errno
import io
import json

import numpy as np
import pytest
from PIL import Image

import tlnet.atomic
from tlnet.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from tlnet.data.kitti import Objects, read_labels, write_labels

from conftest import P2_KITTI, P3_KITTI

OLD = b"the earlier file\n"


def _names(folder):
    """Every entry under ``folder`` (a temporary file would show up here)."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def _disk_full(path):
    """An error after a few bytes reached ``path``: what a full disk does mid-write."""
    with open(path, "wb") as fh:
        fh.write(b"\x89PN")
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture
def full_disk_open(monkeypatch):
    """``open`` inside tlnet.atomic (the text/bytes writers) gives files whose ``write``
    puts half the data on disk, then raises ENOSPC."""

    class HalfFile(io.FileIO):
        def write(self, data):
            super().write(bytes(data)[: max(1, len(data) // 2)])
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tlnet.atomic, "open", lambda path, mode="r": HalfFile(path, "wb"), raising=False)


# ------------------------------------------------------------------ tlnet.atomic itself

def test_atomic_path_renames_on_success_and_creates_the_folder(tmp_path):
    target = tmp_path / "a" / "b" / "x.png"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".png" and tmp != target
        tmp.write_bytes(b"complete")
        assert not target.exists()  # nobody sees the file before it is whole
    assert target.read_bytes() == b"complete"
    assert _names(tmp_path / "a" / "b") == ["x.png"]


def test_atomic_path_keeps_the_earlier_file_on_error(tmp_path):
    target = tmp_path / "x.txt"
    target.write_bytes(OLD)
    with pytest.raises(KeyboardInterrupt):  # not only Exception: Ctrl-C mid-write too
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert target.read_bytes() == OLD
    assert _names(tmp_path) == ["x.txt"]
    with pytest.raises(ValueError):  # the writer failed before creating anything
        with atomic_path(target):
            raise ValueError("nothing written")
    assert target.read_bytes() == OLD and _names(tmp_path) == ["x.txt"]


def test_atomic_write_text_and_bytes(tmp_path):
    atomic_write_text(tmp_path / "t.txt", "héllo\n")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "t.txt").read_bytes() == "héllo\n".encode("utf-8")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    assert _names(tmp_path) == ["b.bin", "t.txt"]


def test_atomic_write_text_full_disk_keeps_the_earlier_file(tmp_path, full_disk_open):
    (tmp_path / "t.txt").write_bytes(OLD)
    with pytest.raises(OSError, match="No space"):
        atomic_write_text(tmp_path / "t.txt", "new content " * 100)
    assert (tmp_path / "t.txt").read_bytes() == OLD
    assert _names(tmp_path) == ["t.txt"]


# ------------------------------------------------------------------ text writers

def _curves():
    from tlnet.evaluation import evaluate_with_curves

    boxes = np.array([[0.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.0]])
    box2d = np.array([[560.0, 150.0, 660.0, 250.0]])
    gt = Objects(types=["Car"], truncated=np.zeros(1), occluded=np.zeros(1, np.int64), alpha=np.zeros(1),
                 box2d=box2d, boxes=boxes)
    det = Objects(types=["Car"], truncated=np.full(1, -1.0), occluded=np.full(1, -1, np.int64), alpha=np.zeros(1),
                  box2d=box2d, boxes=boxes, score=np.array([0.9]))
    return evaluate_with_curves([gt], [det], iou_2d=[0.5], iou_bev=[0.5], iou_3d=[0.5], loc_dist=[1.0])


def test_text_writers_write_whole_files(tmp_path):
    from tlnet.evaluation import write_json
    from tlnet.evaluation.plots import write_curve_csvs

    result, curves = _curves()
    written = write_curve_csvs(curves, tmp_path / "csv")
    assert written and _names(tmp_path / "csv") == sorted(p.name for p in written)
    lines = (tmp_path / "csv" / "car_3d_0.5.csv").read_text().splitlines()
    assert len(lines) == 42 and lines[0].startswith("k,recall_grid,easy_precision")
    write_json(tmp_path / "eval.json", result)
    assert json.loads((tmp_path / "eval.json").read_text()) == json.loads(json.dumps(result))
    write_labels(tmp_path / "000000.txt", Objects(types=["Car"], truncated=np.zeros(1),
                                                  occluded=np.zeros(1, np.int64), alpha=np.zeros(1),
                                                  box2d=np.array([[1.0, 2.0, 3.0, 4.0]]),
                                                  boxes=np.array([[0.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.0]])))
    assert len(read_labels(tmp_path / "000000.txt")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.txt", "csv", "eval.json"]


def test_text_writers_on_a_full_disk_keep_the_earlier_files(tmp_path, full_disk_open):
    from tlnet.evaluation import write_json
    from tlnet.evaluation.plots import write_curve_csvs

    result, curves = _curves()
    (tmp_path / "csv").mkdir()
    for name in ("csv/car_3d_0.5.csv", "eval.json", "000000.txt"):
        (tmp_path / name).write_bytes(OLD)
    before = _names(tmp_path)
    with pytest.raises(OSError, match="No space"):
        write_curve_csvs(curves, tmp_path / "csv")
    with pytest.raises(OSError, match="No space"):
        write_json(tmp_path / "eval.json", result)
    with pytest.raises(OSError, match="No space"):
        write_labels(tmp_path / "000000.txt", Objects())
    for name in ("csv/car_3d_0.5.csv", "eval.json", "000000.txt"):
        assert (tmp_path / name).read_bytes() == OLD, name
    assert _names(tmp_path) == before


# ------------------------------------------------------------------ PNG via PIL (synthetic datasets)

def _png_bytes(image, compress_level):
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def test_synth_png_is_whole_and_byte_identical_to_a_plain_save(tmp_path):
    from tlnet.data.synth.generate import PNG_COMPRESS_LEVEL, _save_png

    image = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    _save_png(tmp_path / "image_2" / "000000.png", image, PNG_COMPRESS_LEVEL)
    # the temporary name must not change what PIL writes: synthetic datasets stay byte-identical
    assert (tmp_path / "image_2" / "000000.png").read_bytes() == _png_bytes(image, PNG_COMPRESS_LEVEL)
    assert _names(tmp_path) == ["image_2", "image_2/000000.png"]


@pytest.fixture
def tiny_synth(tmp_path):
    from tlnet.data.synth import render_frame, write_frame

    root = tmp_path / "synth"
    for i in range(2):
        write_frame(root, f"{i:06d}", render_frame(i, width=96, height=32))
    return root


def test_pil_writers_fail_midway_and_keep_the_earlier_files(tiny_synth, tmp_path, monkeypatch):
    from tlnet.data.synth.generate import PNG_COMPRESS_LEVEL, _save_png, make_contact_sheet

    make_contact_sheet(tiny_synth, ["000000", "000001"], tmp_path / "sheet.png")
    with Image.open(tmp_path / "sheet.png") as im:
        im.load()
        assert im.format == "PNG" and im.size == (2 * 48 + 4, 2 * (16 + 4))
    sheet = (tmp_path / "sheet.png").read_bytes()
    png = tiny_synth / "training" / "image_2" / "000000.png"
    old_png = png.read_bytes()
    before = _names(tmp_path)
    monkeypatch.setattr(Image.Image, "save", lambda self, fp, *a, **k: _disk_full(fp))
    with pytest.raises(OSError, match="No space"):
        _save_png(png, np.zeros((32, 96, 3), np.uint8), PNG_COMPRESS_LEVEL)
    with pytest.raises(OSError, match="No space"):
        make_contact_sheet(tiny_synth, ["000001"], tmp_path / "sheet.png")
    assert png.read_bytes() == old_png
    assert (tmp_path / "sheet.png").read_bytes() == sheet
    assert _names(tmp_path) == before


# ------------------------------------------------------------------ PNG via matplotlib

def _figure(path):
    from tlnet.viz import save_detection_figure

    img = np.full((375, 1242, 3), 90, np.uint8)
    box = np.array([[0.0, 1.6, 15.0, 1.5, 1.6, 3.9, 0.3]])
    return save_detection_figure(path, img, P2_KITTI, img, P3_KITTI, gt=box, pred=box + 0.2, scores=[0.9])


def test_matplotlib_writers_write_whole_pngs(tmp_path):
    import matplotlib.pyplot as plt

    from tlnet.evaluation.plots import write_curve_plots

    open_figures = len(plt.get_fignums())
    _figure(tmp_path / "pictures" / "f.png")
    _, curves = _curves()
    written = write_curve_plots(curves, tmp_path / "curves")
    for path in [tmp_path / "pictures" / "f.png"] + written:
        with Image.open(path) as im:
            im.load()  # a truncated PNG fails here
            assert im.format == "PNG"
    assert _names(tmp_path / "pictures") == ["f.png"]
    assert _names(tmp_path / "curves") == sorted(p.name for p in written)
    assert len(plt.get_fignums()) == open_figures


def test_matplotlib_writers_fail_midway_and_keep_the_earlier_files(tmp_path, monkeypatch):
    import matplotlib.figure
    import matplotlib.pyplot as plt

    from tlnet.evaluation.plots import write_curve_plots

    _, curves = _curves()
    (tmp_path / "curves").mkdir()
    (tmp_path / "f.png").write_bytes(OLD)
    (tmp_path / "curves" / "car_3d.png").write_bytes(OLD)
    before = _names(tmp_path)
    open_figures = len(plt.get_fignums())
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda self, fname, *a, **k: _disk_full(fname))
    with pytest.raises(OSError, match="No space"):
        _figure(tmp_path / "f.png")
    with pytest.raises(OSError, match="No space"):
        write_curve_plots(curves, tmp_path / "curves")
    assert (tmp_path / "f.png").read_bytes() == OLD
    assert (tmp_path / "curves" / "car_3d.png").read_bytes() == OLD
    assert _names(tmp_path) == before
    assert len(plt.get_fignums()) == open_figures  # a failed save does not leak the figure



def test_a_killed_writers_temporary_file_is_no_frame(tmp_path):
    # kill -9 during a write leaves ".ID.txt.tmpPID.txt" (no cleanup runs); the evaluator must
    # not read it as frame ".ID.txt.tmpPID" (a half-written, malformed label file)
    from tlnet.evaluation import evaluate_folders

    box = np.array([[0.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.0]])
    objs = dict(types=["Car"], alpha=np.zeros(1), box2d=np.array([[560.0, 150.0, 660.0, 250.0]]), boxes=box)
    write_labels(tmp_path / "label" / "000000.txt",
                 Objects(truncated=np.zeros(1), occluded=np.zeros(1, np.int64), **objs))
    write_labels(tmp_path / "results" / "000000.txt",
                 Objects(truncated=np.full(1, -1.0), occluded=np.full(1, -1, np.int64), score=np.array([0.9]), **objs))
    for folder in ("label", "results"):
        (tmp_path / folder / ".000001.txt.tmp4242.txt").write_text("Car 0.00 0 0.00 560.00 15")
    meta = evaluate_folders(tmp_path / "label", tmp_path / "results")["meta"]
    assert meta["split"] == "all 1 label files"
    assert meta["missing_result_files"] == 0 and meta["extra_result_files"] == 0


def test_synth_force_removes_a_killed_runs_temporary_files(tmp_path):
    from tlnet.data.synth import generate_dataset

    out = tmp_path / "synth"
    generate_dataset(out, 1, width=64, height=32, workers=1, progress=False, contact_sheet=False)
    stale = [out / ".stats.json.tmp4242.json", out / "ImageSets" / ".val.txt.tmp4242.txt",
             out / "training" / "image_2" / ".000000.png.tmp4242.png"]
    for path in stale:
        path.write_bytes(b"half")
    generate_dataset(out, 1, width=64, height=32, workers=1, progress=False, contact_sheet=False, force=True)
    assert not any(p.name.startswith(".") for p in out.rglob("*"))
