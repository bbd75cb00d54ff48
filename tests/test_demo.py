"""The demo pipeline end to end at toy size (the real demo's budget is measured in docs/results.md)."""

import csv
import json

import numpy as np
import torch

from tlnet.cli import main
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import read_labels
from tlnet.geometry import gravity_center, project_points
from tlnet.inference import load_model
from tlnet.model.detector import CELL, TLNet, make_input

TOY = ["model.widths=8,8,16,16,16", "model.convs_per_block=1,1,1,1,1", "model.pyramid_channels=8",
       "model.image_height=64", "model.image_width=192", "model.rpn_fc=16", "model.refine_fc=16"]


def objectness_fit(model, ds, cfg):
    """(mean objectness loss, mean probability at the pool5 cells of the ground-truth centres
    minus the mean elsewhere) of a model over the frames it trains on (those with a car),
    each as it is and mirrored (the flip augmentation). The cells are found here by hand:
    the gravity centre projected with P2, scaled to the input, divided by the cell size."""
    losses, gaps = [], []
    with torch.no_grad():
        for i in range(len(ds)):
            inp = make_input(ds[i], cfg.model)
            if not len(inp.gt_boxes):
                continue
            for x in (inp, inp.flip()):
                logits = model.features(x)[2]
                losses.append(float(model.objectness_loss(logits, x)))
                prob = torch.softmax(logits, 1)[0, 1].numpy()
                # input coordinates keep pixel centres: (u + 0.5) * s (tlnet.model.inputs.to_input_coords)
                uv = (project_points(gravity_center(x.gt_boxes), x.P2) + 0.5) * np.divide(model.input_size,
                                                                                        x.image_size)
                cells = np.zeros(prob.shape, bool)
                cells[np.clip(uv[:, 1] // CELL, 0, prob.shape[0] - 1).astype(int),
                      np.clip(uv[:, 0] // CELL, 0, prob.shape[1] - 1).astype(int)] = True
                gaps.append(prob[cells].mean() - prob[~cells].mean())
    assert len(losses) >= 2, "no training frame with a car"
    return float(np.mean(losses)), float(np.mean(gaps))


def assert_learned(run_dir, data):
    """The trained model fits its training frames better than its own initialisation (the
    seed-fixed untrained model the run started from), and every part of it was trained."""
    trained, cfg = load_model(run_dir / "final.pt", "cpu")
    torch.manual_seed(cfg.train.seed)
    untrained = TLNet(cfg.model).eval()
    untrained.set_precision(trained.precision, trained.channels_last, notice=False)  # the same arithmetic
    ds = KittiDataset(data, "train", stereo=cfg.model.mode == "stereo")
    loss0, gap0 = objectness_fit(untrained, ds, cfg)
    loss1, gap1 = objectness_fit(trained, ds, cfg)
    # measured: loss 1.8 -> 0.9 (mono), 2.1 -> 0.9 (stereo); gap -0.08 -> 0.35, -0.04 -> 0.26
    assert loss1 < 0.8 * loss0, (cfg.model.mode, loss0, loss1)
    assert gap1 > gap0 + 0.1 and gap1 > 0.1, (cfg.model.mode, gap0, gap1)
    before = dict(untrained.named_parameters())
    for name, value in trained.named_parameters():
        assert not torch.equal(value, before[name]), f"{cfg.model.mode}: {name} never changed"
    # the losses were logged, through the last stage
    with open(run_dir / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and int(rows[-1]["iteration"]) == sum(cfg.train.stage_iters) and rows[-1]["stage"] == "4"
    assert all(np.isfinite(float(rows[-1][k])) for k in ("objectness", "rpn_cls", "refine_cls", "refine_box"))


def test_demo_writes_report_and_reuses_steps(tmp_path, capsys):
    out = tmp_path / "demo"
    # no voting after the alignment (it averages the aligned boxes; tested on its own): each
    # aligned detection below is then one of the stereo model's, moved
    # the demo's own plan, replayed at a toy size: a base mono model of 60 iterations, then mono
    # 40 from its weights and TLNet 40 from mono's
    args = ["demo", "--out", str(out), "--frames", "6", "--iterations", "60,40", "--no-progress"] + \
        sum((["--set", s] for s in TOY + ["model.align.vote_iou=0"]), [])
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "AP_3D IoU=0.5" in printed and "| mono |" in printed and "| stereo |" in printed
    r40 = {m: json.loads((out / m / "eval.json").read_text())["Car"]["3d"]["0.5"]["R40"]["moderate"]
           for m in ("mono", "stereo", "stereo_align")}
    assert (f"AP_3D@0.5 moderate, R40: mono {r40['mono']:.2f}, stereo {r40['stereo']:.2f}, "
            f"stereo_align {r40['stereo_align']:.2f}") in printed
    report = (out / "report.md").read_text()
    assert "| stereo |" in report and "AP_LOC" in report and "replayed by `tlnet demo --iterations 60,40`" in report
    assert json.loads((out / "stereo" / "plan.json").read_text())["stage_iters"] == {"stereo": [0, 0, 33, 7]}
    for mode in ("mono", "stereo"):
        res = json.loads((out / mode / "eval.json").read_text())
        assert set(res["Car"]) >= {"3d", "bev", "loc"} and res["meta"]["frames"] == 3
        assert (out / mode / "final.pt").exists()
        assert_learned(out / mode, out / "data")
        init = json.loads((out / mode / "provenance.json").read_text())["runs"][0]["init"]
        # every tensor of a mono model fits TLNet too (the fusion adds no parameter)
        start = {"mono": "base", "stereo": "mono"}[mode]
        assert init["checkpoint"] == str(out / start / "final.pt") and init["copied"] == init["of"] > 0
    # the stereo model once more with the depth alignment: each of its detections is one of the
    # stereo model's, slid along the left ray (its bottom centre projects to the same left pixel),
    # perhaps turned, with its size and a score at most its score there to the power 1 - w
    # (rescored by a weighted geometric mean with the alignment's contrast, which is at most 1)
    assert "| stereo_align |" in report and "| stereo_align |" in printed
    align = json.loads((out / "stereo_align" / "eval.json").read_text())
    assert align["meta"]["frames"] == 3
    from tlnet.data.kitti import read_calib

    for fid in KittiDataset(out / "data", "val").ids:
        plain = read_labels(out / "stereo" / "results" / f"{fid}.txt")
        moved = read_labels(out / "stereo_align" / "results" / f"{fid}.txt")
        assert len(moved.boxes) <= len(plain.boxes)
        P2 = read_calib(out / "data" / "training" / "calib" / f"{fid}.txt").P2
        uv_p, uv_m = project_points(plain.boxes[:, :3], P2), project_points(moved.boxes[:, :3], P2)
        for b, uv, score in zip(moved.boxes, uv_m, moved.score):
            same = (np.abs(plain.boxes[:, 3:6] - b[3:6]).max(1) < 0.011) & (np.abs(uv_p - uv).max(1) < 2.0)
            w = make_config("demo").model.align.rescore_weight
            assert same.any() and score <= plain.score[same].max() ** (1 - w) + 1e-4, (fid, b)
    pictures = sorted(p.name for p in (out / "pictures").glob("*.png"))
    assert any(p.endswith("_stereo_align.png") for p in pictures)
    assert any(p.endswith("_stereo.png") for p in pictures) and any(p.endswith("_mono.png") for p in pictures)
    assert any(p.endswith("_coherence.png") for p in pictures) and "coherence score s_i" in report
    stamp = (out / "mono" / "final.pt").stat().st_mtime_ns
    assert main(args) == 0  # second run reuses the trained models
    assert (out / "mono" / "final.pt").stat().st_mtime_ns == stamp


def test_the_demo_seed_seeds_both_trainings_and_an_explicit_seed_wins(tmp_path, monkeypatch):
    import tlnet.training
    from tlnet.demo import _train_models

    seen = []
    monkeypatch.setattr(tlnet.training, "train", lambda cfg, *a, **k: seen.append((cfg.model.mode, cfg.train.seed)))
    _train_models(tmp_path, tmp_path / "data", [], False, {}, seed=2)
    assert seen == [("mono", 2), ("stereo", 2)]
    seen.clear()
    _train_models(tmp_path, tmp_path / "data", ["train.seed=7"], False, {}, seed=2)
    assert seen == [("mono", 7), ("stereo", 7)]
