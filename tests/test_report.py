"""Tables built from run folders (tlnet.evaluation.report, `tlnet report`)."""

import json

import numpy as np
import pytest

from tlnet.cli import main as cli_main
from tlnet.data.kitti import Objects
from tlnet.errors import TLNetError
from tlnet.evaluation import evaluate
from tlnet.evaluation.report import build_report, r40_line, seed_groups

CAR = np.array([[0.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.0]])


def objects(boxes, score=None):
    n = len(boxes)
    b2d = np.tile([500.0, 150.0, 620.0, 230.0], (n, 1))
    return Objects(types=["Car"] * n, truncated=np.zeros(n), occluded=np.zeros(n, np.int64), alpha=np.zeros(n),
                   box2d=b2d, boxes=np.asarray(boxes, float), score=score)


def make_run(root, name, shift, commit="abc1234567890", threads=1):
    """A run folder whose single detection is `shift` metres off in depth."""
    run = root / name
    run.mkdir()
    det = CAR.copy()
    det[0, 2] += shift
    # 45 frames of one car each, distinct scores: with fewer than 41 ground truths the devkit's
    # recall sampling caps a perfect AP below 100 (tests/test_eval.py, small-n quirk)
    res = evaluate([objects(CAR)] * 45, [objects(det, np.array([0.9 - 0.001 * k])) for k in range(45)],
                   classes=("Car",))
    (run / "eval.json").write_text(json.dumps(res))
    (run / "provenance.json").write_text(json.dumps({"runs": [{
        "commit": commit, "dirty": False, "torch": "2.14.1", "threads": threads, "device": "cpu",
        "precision": "fp32", "world_size": 1, "iterations_from": 0, "iterations_to": 8, "wall_s": 90.0,
        "command": f"tlnet train --out {name}"}]}))
    return run


def test_the_report_holds_each_runs_figures_and_what_produced_them(tmp_path):
    runs = [make_run(tmp_path, "stereo_s0", 0.0), make_run(tmp_path, "stereo_s1", 0.6, threads=2),
            make_run(tmp_path, "mono_s0", 3.0, commit=None)]
    text = build_report(runs, "R40")
    lines = text.splitlines()
    # 0.6 m off in depth, the car lying along x (its 1.6 m width along z): BEV IoU 1.0 / 2.2 = 0.45
    assert "| stereo_s1 | 100.00 / 100.00 / 100.00 | 0.00 / 0.00 / 0.00 | 0.00 / 0.00 / 0.00 |" in lines
    # AP_LOC at 2 m / 1 m / 0.5 m: found, found, missed
    assert "| stereo_s1 | 100.00 / 100.00 / 100.00 | 100.00 / 100.00 / 100.00 | 0.00 / 0.00 / 0.00 |" in lines
    # seeds: two of stereo, one of mono
    assert seed_groups(["stereo_s0", "stereo_s1", "mono_s0", "x"]) == {"stereo": [0, 1], "mono": [0]}
    summary = next(line for line in lines if line.startswith("| stereo | 0,1 |"))
    assert summary.split(" | ")[2] == "100.00 / 0.00; 50.00 +- 50.00"  # AP_3D@0.5 of the two seeds
    # provenance rows: commit, threads, command; an unknown commit says so
    assert "| stereo_s1 | abc1234567 | 2.14.1 | 2 | cpu | fp32 | 1 | 0-8 | 1.5 | `tlnet train --out stereo_s1` |" \
        in lines
    assert any(line.startswith("| mono_s0 | unknown |") for line in lines)


def test_a_run_without_eval_json_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(TLNetError, match="no eval.json") as err:
        build_report([tmp_path / "empty"])
    assert "\n" not in str(err.value) and "empty" in str(err.value)


def test_cli_report_prints_and_writes(tmp_path, capsys):
    run = make_run(tmp_path, "stereo", 0.0)
    out = tmp_path / "report.md"
    assert cli_main(["report", str(run), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "AP_3D IoU=0.7" in printed and "| stereo |" in printed
    assert out.read_text().strip() == printed.strip()
    assert cli_main(["report", str(tmp_path / "nowhere")]) == 2


def test_runs_without_car_results_leave_the_car_tables_out(tmp_path):
    run = tmp_path / "peds"
    run.mkdir()
    def ped(score=None):
        o = objects(CAR, score)
        o.types = ["Pedestrian"]
        return o

    res = evaluate([ped()] * 45, [ped(np.array([0.9 - 0.001 * k])) for k in range(45)], classes=("Pedestrian",))
    (run / "eval.json").write_text(json.dumps(res))
    text = build_report([run])
    assert "(no run has Car results at the paper's thresholds)" in text
    assert "| peds | Pedestrian @ 0.5 |" in text


def test_a_row_inferred_from_another_runs_checkpoint_carries_that_training_and_its_settings(tmp_path):
    source = make_run(tmp_path, "stereo_s0", 0.0)
    derived = make_run(tmp_path, "stereo_align_s0", 0.0)
    (derived / "provenance.json").unlink()  # it trained nothing
    (derived / "results").mkdir()
    (derived / "results" / "inference.json").write_text(json.dumps({
        "checkpoint": str(source / "final.pt"), "overrides": ["model.stereo_align=true"]}))
    lines = build_report([source, derived]).splitlines()
    assert "| stereo_align_s0 | abc1234567 | 2.14.1 | 1 | cpu | fp32 | 1 | 0-8 | 1.5 | " \
           "`tlnet train --out stereo_s0; infer --set model.stereo_align=true` |" in lines
    # without inference.json it says that nothing was recorded
    (derived / "results" / "inference.json").unlink()
    assert any(line.startswith("| stereo_align_s0 | no provenance.json") for line in build_report([derived]).splitlines())


def test_the_r40_line_shows_what_r11s_first_recall_point_hides():
    # 45 frames of one car; only the best-scored detection is right, the others 5 m off in
    # depth. R11 samples recall 0, where the precision is 1: 1/11 = 9.09. R40 starts at recall
    # 1/40, above the 1/45 this model reaches: 0.
    dets = [objects(CAR + [[0, 0, 5.0 * (k > 0), 0, 0, 0, 0]], np.array([0.9 - 0.001 * k])) for k in range(45)]
    res = evaluate([objects(CAR)] * 45, dets, classes=("Car",))
    assert res["Car"]["3d"]["0.5"]["R11"]["moderate"] == pytest.approx(100 / 11)
    perfect = evaluate([objects(CAR)] * 45, [objects(CAR, np.array([0.9 - 0.001 * k])) for k in range(45)],
                       classes=("Car",))
    line = r40_line({"lucky": res, "perfect": perfect, "no_car": {"Pedestrian": {}}})
    assert line == (f"AP_3D@0.5 moderate, R40: lucky 0.00, "
                    f"perfect {perfect['Car']['3d']['0.5']['R40']['moderate']:.2f}")
    assert perfect["Car"]["3d"]["0.5"]["R40"]["moderate"] > 90
    assert r40_line({}) == "AP_3D@0.5 moderate, R40: (no run has Car AP_3D@0.5)"
