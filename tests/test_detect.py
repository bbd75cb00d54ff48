"""``tlnet detect``: one stereo pair (or one image) in, KITTI detections and a picture out."""

import math

import numpy as np
import pytest
from PIL import Image

from tlnet.cli import main
from tlnet.config import make_config
from tlnet.data.kitti import format_calib, read_labels
from tlnet.geometry import alpha_from_ry
from tlnet.training import train

from conftest import P2_KITTI
from test_model import scene  # noqa: F401  (module fixture: a 2-frame stereo scene)


@pytest.fixture(scope="module")
def checkpoints(scene, tmp_path_factory):  # noqa: F811
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for mode in ("mono", "stereo"):
        train(make_config("tiny", mode=mode), scene, "train", root / mode, progress=False)
        out[mode] = root / mode / "final.pt"
    return out


def _pair(scene):  # noqa: F811
    t = scene / "training"
    return ["--left", str(t / "image_2" / "000000.png"), "--right", str(t / "image_3" / "000000.png"),
            "--calib", str(t / "calib" / "000000.txt")]


def _check_result(path, width=1242):
    obj = read_labels(path, require_score=True)
    assert np.all(obj.box2d[:, 0] >= 0) and np.all(obj.box2d[:, 2] <= width - 1)
    np.testing.assert_allclose(obj.alpha, alpha_from_ry(obj.boxes[:, 6], obj.boxes[:, 0], obj.boxes[:, 2]), atol=0.02)
    return obj


def test_detect_stereo_and_mono_write_results_and_picture(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    assert main(["detect"] + _pair(scene) + ["--checkpoint", str(checkpoints["stereo"]), "--out",
                                             str(tmp_path / "s")]) == 0
    assert "stereo model" in capsys.readouterr().out
    _check_result(tmp_path / "s" / "000000.txt")
    with Image.open(tmp_path / "s" / "000000.png") as picture:
        assert picture.size[0] > 400
    left_only = _pair(scene)[:2] + _pair(scene)[4:]
    assert main(["detect"] + left_only + ["--checkpoint", str(checkpoints["mono"]), "--out", str(tmp_path / "m")]) == 0
    _check_result(tmp_path / "m" / "000000.txt")


def test_detect_precision_reaches_the_model(scene, checkpoints, tmp_path, monkeypatch):  # noqa: F811
    import tlnet.inference as inference

    seen = []
    load = inference.load_model
    monkeypatch.setattr(inference, "load_model", lambda *a, **k: seen.append(load(*a, **k)) or seen[-1])
    for prec in ("fp32", "bf16"):
        assert main(["detect"] + _pair(scene) + ["--checkpoint", str(checkpoints["stereo"]), "--precision", prec,
                                                 "--out", str(tmp_path / prec)]) == 0
        _check_result(tmp_path / prec / "000000.txt")
    from tlnet.model.precision import supported

    # the tiny checkpoints are trained in fp32; --precision overrides what they say
    assert [m.precision for m, _ in seen] == ["fp32", "bf16" if supported("bf16", "cpu") else "fp32"]


def test_detect_set_reaches_the_model_and_refuses_training_keys(scene, checkpoints, tmp_path, monkeypatch,  # noqa: F811
                                                                capsys):
    import tlnet.inference as inference

    seen = []
    load = inference.load_model
    monkeypatch.setattr(inference, "load_model", lambda *a, **k: seen.append(load(*a, **k)) or seen[-1])
    assert main(["detect"] + _pair(scene) + ["--checkpoint", str(checkpoints["stereo"]), "--set",
                                             "model.stereo_align=true", "--set", "model.align.yaws=4",
                                             "--out", str(tmp_path / "a")]) == 0
    cfg = seen[0][1].model
    assert cfg.stereo_align is True and cfg.align.yaws == 4
    _check_result(tmp_path / "a" / "000000.txt")
    # a setting the weights depend on is refused before anything is loaded or written
    assert main(["detect"] + _pair(scene) + ["--checkpoint", str(checkpoints["stereo"]), "--set",
                                             "model.widths=8,8,8,8,8", "--out", str(tmp_path / "b")]) != 0
    err = capsys.readouterr().err
    assert "model.widths" in err and "cannot change at inference" in err and len(seen) == 1
    assert not (tmp_path / "b").exists()


def test_detect_bad_inputs_give_one_line(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    stereo = ["--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path / "o")]
    # stereo checkpoint without --right
    assert main(["detect"] + _pair(scene)[:2] + _pair(scene)[4:] + stereo) == 2
    assert "pass --right" in capsys.readouterr().err
    # right image of another size
    small = tmp_path / "small.png"
    Image.new("RGB", (600, 200)).save(small)
    args = _pair(scene)
    args[3] = str(small)
    assert main(["detect"] + args + stereo) == 2
    assert "600x200" in capsys.readouterr().err
    # calibration without P3
    calib = tmp_path / "no_p3.txt"
    full = format_calib({"P0": P2_KITTI, "P1": P2_KITTI, "P2": P2_KITTI, "P3": P2_KITTI})
    calib.write_text("".join(line + "\n" for line in full.splitlines() if not line.startswith("P3")))
    args = _pair(scene)
    args[5] = str(calib)
    assert main(["detect"] + args + stereo) == 2
    assert "no P3" in capsys.readouterr().err
    # unreadable image
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG not really")
    args = _pair(scene)
    args[1] = str(broken)
    assert main(["detect"] + args + stereo) == 2
    err = capsys.readouterr().err
    assert "broken.png" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_detect_without_checkpoint_says_how_to_get_one(scene, tmp_path, capsys, monkeypatch):  # noqa: F811
    monkeypatch.chdir(tmp_path)  # no runs/demo here
    assert main(["detect"] + _pair(scene)) == 2
    assert "tlnet demo" in capsys.readouterr().err


def test_detect_runs_on_real_kitti_000107(kitti_samples, checkpoints, tmp_path):
    t = kitti_samples / "training"
    args = ["--left", str(t / "image_2" / "000107.png"), "--right", str(t / "image_3" / "000107.png"),
            "--calib", str(t / "calib" / "000107.txt")]
    if (t / "planes" / "000107.txt").exists():
        args += ["--plane", str(t / "planes" / "000107.txt")]
    assert main(["detect"] + args + ["--checkpoint", str(checkpoints["stereo"]), "--out", str(tmp_path)]) == 0
    _check_result(tmp_path / "000107.txt")
    assert (tmp_path / "000107.png").stat().st_size > 10_000
    # and with the stereo depth alignment on the real pair
    assert main(["detect"] + args + ["--checkpoint", str(checkpoints["stereo"]), "--set", "model.stereo_align=true",
                                     "--out", str(tmp_path / "aligned")]) == 0
    _check_result(tmp_path / "aligned" / "000107.txt")


# ------------------------------------------------------------------ known answers

def _detect_args(scene, ckpt, out, *extra):  # noqa: F811
    plane = scene / "training" / "planes" / "000000.txt"
    return ["detect"] + _pair(scene) + ["--plane", str(plane), "--checkpoint", str(ckpt), "--device", "cpu",
                                        "--out", str(out), *extra]


def test_detect_writes_what_predict_frame_finds(scene, checkpoints, tmp_path, capsys):  # noqa: F811
    from tlnet.data import KittiDataset
    from tlnet.inference import load_model, predict_frame

    assert main(_detect_args(scene, checkpoints["stereo"], tmp_path)) == 0
    got = read_labels(tmp_path / "000000.txt", require_score=True)
    model, _ = load_model(checkpoints["stereo"], "cpu")
    want = predict_frame(model, KittiDataset(scene, ["000000"], stereo=True)[0])
    assert len(got) == len(want) > 0
    assert f"{len(want)} detections" in capsys.readouterr().out
    # the file holds 2 decimals (score 4): equal up to that rounding
    np.testing.assert_allclose(got.boxes, want.boxes, atol=0.005 + 1e-9)
    np.testing.assert_allclose(got.box2d, want.box2d, atol=0.005 + 1e-9)
    np.testing.assert_allclose(got.alpha, want.alpha, atol=0.005 + 1e-9)
    np.testing.assert_allclose(got.score, want.score, atol=5e-5 + 1e-9)
    assert got.types == want.types


def _hand_box2d(box, P, width=1242, height=375):
    """The 2D box of a 3D box by hand: its 8 corners (x +- l/2, z +- w/2 turned by ry
    about the y axis; y and y - h), projected with P, min/max, clipped to the image."""
    x, y, z, h, w, l, ry = box
    uv = []
    for a in (l / 2, -l / 2):
        for c in (w / 2, -w / 2):
            for top in (0.0, -h):
                X, Y, Z = x + a * math.cos(ry) + c * math.sin(ry), y + top, z - a * math.sin(ry) + c * math.cos(ry)
                assert Z > 0.1  # every corner in front: no near-plane clipping in this check
                s = P @ [X, Y, Z, 1.0]
                uv.append(s[:2] / s[2])
    u, v = np.array(uv).T
    return [min(max(u.min(), 0), width - 1), min(max(v.min(), 0), height - 1),
            min(max(u.max(), 0), width - 1), min(max(v.max(), 0), height - 1)]


def test_detect_result_file_holds_the_models_boxes_and_their_p2_projection(scene, checkpoints, tmp_path,  # noqa: F811
                                                                         monkeypatch, capsys):
    from tlnet.model.detector import TLNet

    boxes = np.array([
        [2.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.3],     # in view
        [0.0, 1.65, -10.0, 1.5, 1.6, 3.9, 0.0],    # behind the camera: no image, not written
        [-6.0, 1.65, 8.0, 1.5, 1.6, 3.9, 1.0],     # crosses the left image border: clipped at u = 0
    ])
    # the last scores below --min-score: not drawn, but every detection is written
    scores = np.array([0.91234, 0.8, 0.1])
    monkeypatch.setattr(TLNet, "predict", lambda self, inp: {"boxes": boxes.copy(), "scores": scores.copy()})
    assert main(_detect_args(scene, checkpoints["stereo"], tmp_path)) == 0
    lines = (tmp_path / "000000.txt").read_text().splitlines()
    assert len(lines) == 2 and all(line.startswith("Car -1.00 -1 ") for line in lines)
    assert lines[0] == "Car -1.00 -1 0.20 608.12 177.91 758.19 236.63 1.50 1.60 3.90 2.00 1.65 20.00 0.30 0.9123"
    got = read_labels(tmp_path / "000000.txt", require_score=True)
    np.testing.assert_allclose(got.boxes, boxes[[0, 2]], atol=1e-9)  # exact in 2 decimals
    np.testing.assert_allclose(got.score, [0.9123, 0.1], atol=1e-9)
    # alpha = ry - atan2(x, z): 0.3 - atan2(2, 20) = 0.2003; 1.0 - atan2(-6, 8) = 1.6435
    np.testing.assert_allclose(got.alpha, [0.20, 1.64], atol=1e-9)
    for written, box in zip(got.box2d, boxes[[0, 2]]):
        np.testing.assert_allclose(written, _hand_box2d(box, P2_KITTI), atol=0.005 + 1e-9)
    assert got.box2d[1, 0] == 0.0  # the second box really is clipped
    out = capsys.readouterr().out
    assert "2 detections" in out and "score 0.91  x 2.0 y 1.6 z 20.0 m" in out


# ------------------------------------------------------------------ --force

def test_detect_refuses_to_replace_results_without_force(scene, checkpoints, tmp_path, capsys,  # noqa: F811
                                                         monkeypatch):
    import tlnet.inference as inference

    out = tmp_path / "o"
    out.mkdir()
    (out / "000000.txt").write_bytes(b"old result\n")
    (out / "000000.png").write_bytes(b"old picture")
    (out / "other.txt").write_bytes(b"another frame\n")
    # the refusal comes before the (slow) model load
    with monkeypatch.context() as m:
        m.setattr(inference, "load_model", lambda *a, **k: pytest.fail("loaded the model before refusing"))
        assert main(_detect_args(scene, checkpoints["stereo"], out)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"tlnet detect: error: {out}: already holds 000000.txt "
                                                       "and 000000.png; pass --force to replace them")
        (out / "000000.txt").unlink()  # half of an earlier run's output is refused too
        assert main(_detect_args(scene, checkpoints["stereo"], out)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "already holds 000000.png; pass --force to replace it" in err
        assert not (out / "000000.txt").exists()
        assert (out / "000000.png").read_bytes() == b"old picture"
        assert sorted(p.name for p in out.iterdir()) == ["000000.png", "other.txt"]
        (tmp_path / "file").write_text("")
        assert main(_detect_args(scene, checkpoints["stereo"], tmp_path / "file")) == 2
        assert "file: --out is a file, not a folder" in capsys.readouterr().err
    assert main(_detect_args(scene, checkpoints["stereo"], out, "--force")) == 0
    _check_result(out / "000000.txt")
    with Image.open(out / "000000.png") as picture:
        assert picture.format == "PNG"
    assert (out / "other.txt").read_bytes() == b"another frame\n"
    assert sorted(p.name for p in out.iterdir()) == ["000000.png", "000000.txt", "other.txt"]  # no temporary file
