"""ONNX export (``tlnet export``) and onnxruntime in torch's place (``--runtime onnx``)."""

import json
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from tlnet.cli import main  # noqa: E402
from tlnet.config import make_config  # noqa: E402
from tlnet.data.dataset import KittiDataset  # noqa: E402
from tlnet.data.kitti import read_labels  # noqa: E402
from tlnet.errors import TLNetError  # noqa: E402
from tlnet.export import export_onnx, graph_inputs, load_onnx_model, read_export  # noqa: E402
from tlnet.inference import load_model  # noqa: E402
from tlnet.model.detector import TLNet, make_input  # noqa: E402

from test_detect import checkpoints  # noqa: E402,F401  (module fixture: tiny mono and stereo checkpoints)
from test_model import scene  # noqa: E402,F401  (module fixture: a 2-frame stereo scene)

# float32 graphs against the same modules in float32: what the fused kernels' summation order moves
BOX_TOL = 1e-3  # m and rad
SCORE_TOL = 1e-4


@pytest.fixture(scope="module")
def exported(checkpoints, tmp_path_factory):  # noqa: F811
    """(checkpoint, its export folder) of the tiny mono and stereo models."""
    root = tmp_path_factory.mktemp("onnx")
    for mode in ("mono", "stereo"):
        export_onnx(checkpoints[mode], root / f"{mode}_onnx")
    return {mode: (checkpoints[mode], root / f"{mode}_onnx") for mode in ("mono", "stereo")}


def _same_detections(a: dict, b: dict) -> None:
    assert len(a["boxes"]) == len(b["boxes"])
    np.testing.assert_allclose(a["boxes"][:, :6], b["boxes"][:, :6], atol=BOX_TOL)
    heading = np.angle(np.exp(1j * (a["boxes"][:, 6] - b["boxes"][:, 6])))  # modulo 2 pi
    assert np.abs(heading).max(initial=0) <= BOX_TOL
    np.testing.assert_allclose(a["scores"], b["scores"], atol=SCORE_TOL)
    np.testing.assert_array_equal(a["labels"], b["labels"])


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_onnxruntime_gives_torchs_detections(scene, exported, mode):  # noqa: F811
    ckpt, folder = exported[mode]
    torch_model, cfg = load_model(ckpt, "cpu")
    onnx_model, onnx_cfg = load_onnx_model(folder)
    assert onnx_cfg.to_dict() == cfg.to_dict() and onnx_model.pixel_centres == torch_model.pixel_centres
    ds = KittiDataset(scene, "train", stereo=mode == "stereo", with_labels=False)
    total = 0
    for i in range(len(ds)):
        inp = make_input(ds[i], cfg.model)
        a, b = torch_model.predict(inp), onnx_model.predict(inp)
        assert a["num_anchors"] == b["num_anchors"] > 0
        np.testing.assert_allclose(a["objectness"], b["objectness"], atol=1e-5)
        assert len(a["proposals"]) == len(b["proposals"]) > 0
        _same_detections(a, b)
        total += len(a["boxes"])
    assert total > 0  # the comparison saw detections


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_head_graphs_with_geometry_context_and_classes_equal_the_modules(tmp_path, mode):
    # the refinement's optional inputs and several classes, on a fresh model's weights
    from tlnet.checkpoint import save_checkpoint

    cfg = make_config("tiny", mode=mode, overrides=["model.refine_geometry=true", "model.refine_context=1.5",
                                                    "model.classes=Car,Pedestrian,Cyclist"])
    torch.manual_seed(0)
    model = TLNet(cfg.model).eval()
    save_checkpoint(tmp_path / "m.pt", model, torch.optim.SGD(model.parameters(), lr=0.1), cfg, 0)
    export_onnx(tmp_path / "m.pt", tmp_path / "x")
    onnx_model, _ = load_onnx_model(tmp_path / "x")
    shapes = graph_inputs(cfg.model)
    assert list(shapes["refine"]) == (["left", "right", "left_context", "right_context"] if mode == "stereo"
                                      else ["left", "left_context"]) + ["geometry"]
    for stage, head in (("rpn", model.rpn), ("refine", model.refine)):
        for rois in (1, 7):
            g = torch.Generator().manual_seed(rois)
            inputs = [torch.rand([rois if d == "R" else d for d in s], generator=g) for s in shapes[stage].values()]
            with torch.no_grad():
                crops = inputs[:-1] if stage == "refine" else inputs
                x = model.fuse_head_crops(crops, stage)
                want = head(x) if stage == "rpn" else head(x, inputs[-1])
            got = onnx_model._run(stage, inputs)
            assert [tuple(o.shape) for o in got] == [tuple(w.shape) for w in want]
            for o, w in zip(got, want):
                np.testing.assert_allclose(o.numpy(), w.numpy(), atol=1e-5, rtol=1e-4)
    assert [tuple(o.shape) for o in onnx_model._run("refine", inputs)] == [(7, 4), (7, 18), (7, 6)]


def test_export_folder_is_checked(exported, tmp_path):
    mono = shutil.copytree(exported["mono"][1], tmp_path / "mono")
    read_export(mono)  # intact
    meta = json.loads((mono / "export.json").read_text())
    bad = dict(meta, format="tlnet-onnx-0")
    (mono / "export.json").write_text(json.dumps(bad))
    with pytest.raises(TLNetError, match="export format 'tlnet-onnx-0'"):
        read_export(mono)
    bad = dict(meta, input_size=[416, 128])
    (mono / "export.json").write_text(json.dumps(bad))
    with pytest.raises(TLNetError, match="input size"):
        read_export(mono)
    (mono / "export.json").write_text(json.dumps(meta))
    shutil.copy(exported["stereo"][1] / "rpn.onnx", mono / "rpn.onnx")  # another model's graph
    with pytest.raises(TLNetError, match="SHA-256 differs"):
        read_export(mono)
    shutil.copy(exported["mono"][1] / "rpn.onnx", mono / "rpn.onnx")
    read_export(mono)
    (mono / "refine.onnx").unlink()
    with pytest.raises(TLNetError, match="missing refine.onnx"):
        read_export(mono)


def test_export_cli_refuses_to_overwrite_and_bad_folders_exit_2(scene, exported, tmp_path, capsys):  # noqa: F811
    ckpt, folder = exported["stereo"]
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("keep")
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(taken)]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and err.count("\n") == 1
    assert [p.name for p in taken.iterdir()] == ["mine.txt"]
    # --force replaces an export, never a folder of other files (here: the run folder itself)
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(ckpt.parent), "--force"]) == 2
    assert "not an export's" in capsys.readouterr().err and ckpt.exists()
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "e")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err and not (tmp_path / "e").exists()
    t = scene / "training"
    pair = ["--left", str(t / "image_2" / "000000.png"), "--right", str(t / "image_3" / "000000.png"),
            "--calib", str(t / "calib" / "000000.txt")]
    assert main(["detect", *pair, "--runtime", "onnx", "--model", str(tmp_path / "nothing"),
                 "--out", str(tmp_path / "d")]) == 2
    assert "not an export folder" in capsys.readouterr().err
    assert main(["detect", *pair, "--runtime", "onnx", "--out", str(tmp_path / "d")]) == 2
    assert "--runtime onnx needs --model" in capsys.readouterr().err
    assert main(["infer", "--runtime", "onnx", "--model", str(folder), "--data", str(scene), "--split", "train",
                 "--out", str(tmp_path / "r"), "--set", "model.widths=8,8,8,8,8"]) == 2
    assert "cannot change at inference" in capsys.readouterr().err
    assert not (tmp_path / "d").exists() and not (tmp_path / "r").exists()


def test_detect_and_infer_run_the_export(scene, exported, tmp_path, capsys):  # noqa: F811
    ckpt, folder = exported["stereo"]
    t = scene / "training"
    pair = ["--left", str(t / "image_2" / "000000.png"), "--right", str(t / "image_3" / "000000.png"),
            "--calib", str(t / "calib" / "000000.txt")]
    assert main(["detect", *pair, "--checkpoint", str(ckpt), "--out", str(tmp_path / "t")]) == 0
    assert main(["detect", *pair, "--runtime", "onnx", "--model", str(folder), "--out", str(tmp_path / "o")]) == 0
    assert "ONNX export" in capsys.readouterr().out
    a, b = read_labels(tmp_path / "t" / "000000.txt"), read_labels(tmp_path / "o" / "000000.txt")
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.boxes, b.boxes, atol=0.011)  # the files' 2 decimals
    # an inference-only setting reaches the ONNX model as it reaches torch's
    run = ["infer", "--runtime", "onnx", "--model", str(folder), "--data", str(scene), "--split", "train",
           "--no-progress"]
    assert main(run + ["--out", str(tmp_path / "r")]) == 0
    record = json.loads((tmp_path / "r" / "inference.json").read_text())
    assert record["runtime"] == "onnx" and record["checkpoint"] == str(ckpt.resolve())
    scores = np.concatenate([read_labels(p, require_score=True).score for p in sorted((tmp_path / "r").glob("0*.txt"))])
    levels = np.unique(scores)
    gap = int(np.argmax(np.diff(levels)))  # a threshold well clear of the files' rounding
    cut = float(levels[gap: gap + 2].mean())
    assert main(run + ["--out", str(tmp_path / "r2"), "--set", f"model.score_threshold={cut}"]) == 0
    kept = [read_labels(p, require_score=True) for p in sorted((tmp_path / "r2").glob("0*.txt"))]
    assert 0 < sum(len(k) for k in kept) == int((scores > cut).sum()) < len(scores)
