"""The demo pipeline end to end at toy size (the real demo's budget is measured in docs/results.md)."""

import json

from tlnet.cli import main

TOY = ["model.widths=8,8,16,16,16", "model.convs_per_block=1,1,1,1,1", "model.pyramid_channels=8",
       "model.image_height=64", "model.image_width=192", "model.rpn_fc=16", "model.refine_fc=16",
       "train.stage_iters=2,2,2,2"]


def test_demo_writes_report_and_reuses_steps(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--frames", "6", "--no-progress"] + sum((["--set", s] for s in TOY), [])
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "AP_3D IoU=0.5" in printed and "| mono |" in printed and "| stereo |" in printed
    report = (out / "report.md").read_text()
    assert "| stereo |" in report and "AP_LOC" in report
    for mode in ("mono", "stereo"):
        res = json.loads((out / mode / "eval.json").read_text())
        assert set(res["Car"]) >= {"3d", "bev", "loc"} and res["meta"]["frames"] == 3
        assert (out / mode / "final.pt").exists()
    pictures = sorted(p.name for p in (out / "pictures").glob("*.png"))
    assert any(p.endswith("_stereo.png") for p in pictures) and any(p.endswith("_mono.png") for p in pictures)
    assert any(p.endswith("_coherence.png") for p in pictures) and "coherence score s_i" in report
    stamp = (out / "mono" / "final.pt").stat().st_mtime_ns
    assert main(args) == 0  # second run reuses the trained models
    assert (out / "mono" / "final.pt").stat().st_mtime_ns == stamp
