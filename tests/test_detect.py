"""``tlnet detect``: one stereo pair (or one image) in, KITTI detections and a picture out."""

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
