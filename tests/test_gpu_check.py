"""benchmarks/gpu_check.py: the CPU smoke run end to end, the missing-CUDA exit, and the loss
comparison it rests on."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.py"


def _load(name):
    path = REPO / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(*args, timeout=300):
    """The script as a user runs it: ``PYTHONPATH=src python benchmarks/gpu_check.py ...`` from
    the repository root, on one thread."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src")] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_cpu_tiny_smoke_run_reports_real_numbers(tmp_path):
    out = tmp_path / "check.json"
    done = _run("--device", "cpu", "--tiny", "--threads", "1", "--json", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "PASS"
    work = re.search(r"work folder (\S+)", done.stdout).group(1)
    assert not Path(work).exists()  # the temporary folder is removed
    s = json.loads(out.read_text())
    assert s["device"] == "cpu" and s["preset"] == "tiny" and s["torch"] == torch.__version__
    assert s["frames"] == 3 and s["iters"] == 8 and s["compare_iters"] == 4
    assert s["errors"] == [] and s["skipped"] == []
    for p in ("fp32", "bf16"):
        assert math.isfinite(s[f"it_per_s_{p}"]) and s[f"it_per_s_{p}"] > 0
        run = s["train"][p]
        assert run["complete"] and run["iterations"] == 8 and run["wall_it_per_s"] > 0
        assert [st["stage"] for st in run["stages"]] == [1, 2, 3, 4]
        assert all(st["iterations"] == 2 and st["steady_ms_per_it"] > 0 for st in run["stages"])
        assert run["precision"] in ("fp32", "bf16")  # bf16 falls back to fp32 on a CPU without it
        inf = s["inference"][p]
        assert math.isfinite(s[f"ms_per_frame_{p}"]) and s[f"ms_per_frame_{p}"] > 0
        assert inf["frames"] == 3 and inf["timed_frames"] == 2  # the first frame is the warm-up
        assert isinstance(inf["detections"], int) and inf["detections"] >= 0
    assert s["peak_memory_gib"] is None and s["peak_memory_gib_by_phase"] == {}  # no GPU
    assert 0 < s["wall_seconds"] < 120
    lc = s["loss_check"]
    assert lc["status"] == "PASS" and lc["passed"] is True
    assert lc["iterations_asked"] == 4 and lc["iterations_compared"] == 4
    assert lc["same_device"] and lc["rtol"] == 0 and lc["atol"] == 0  # CPU against CPU: exactly
    rows = lc["rows"]
    assert {r["stage"] for r in rows} == {1, 2, 3, 4}
    assert {r["term"] for r in rows if r["stage"] == 1} == {"objectness"}
    assert {r["term"] for r in rows if r["stage"] >= 3} >= {"objectness", "rpn_cls", "refine_cls", "refine_box"}
    assert len(rows) == lc["values_compared"] == 1 + 3 + 6 + 6
    for r in rows:
        assert math.isfinite(r["cpu"]) and math.isfinite(r["device"]) and r["cpu"] >= 0
        assert r["ok"] and r["cpu"] == r["device"]
    assert any(r["cpu"] > 0 for r in rows)
    assert "| loss check (CPU vs cpu) | PASS" in done.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_asked_without_cuda_is_one_line_and_exit_2(tmp_path):
    done = _run("--device", "cuda", "--work", str(tmp_path / "work"), "--json", str(tmp_path / "j.json"),
                timeout=120)
    assert done.returncode == 2
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert len(lines) == 1 and "CUDA" in lines[0], lines
    assert not (tmp_path / "work").exists() and not (tmp_path / "j.json").exists()  # nothing was started


def test_non_empty_work_folder_is_refused(tmp_path):
    (tmp_path / "old.txt").write_text("x")
    done = _run("--device", "cpu", "--tiny", "--work", str(tmp_path), timeout=120)
    assert done.returncode == 2
    assert "not an empty folder" in done.stderr and (tmp_path / "old.txt").exists()


def test_spread_covers_every_stage():
    spread = _load("gpu_check").spread
    assert spread(4) == (1, 1, 1, 1)
    assert spread(200) == (50, 50, 50, 50)
    assert spread(6) == (2, 2, 1, 1)
    assert spread(2) == (1, 1, 0, 0)
    assert sum(spread(203)) == 203


def _rows(values_by_iteration):
    """metrics.csv-like rows: iteration k+1 at stage k+1, the given loss terms, others 0."""
    gc = _load("gpu_check")
    rows = []
    for k, values in enumerate(values_by_iteration):
        row = {"iteration": str(k + 1), "stage": str(min(k + 1, 4)), "seconds": "0.1", "precision": "fp32"}
        row.update({t: f"{values.get(t, 0.0):.5f}" for t in gc.LOSS_TERMS})
        rows.append(row)
    return rows


CPU = [{"objectness": 2.0}, {"objectness": 1.5, "rpn_cls": 1.4, "rpn_reg": 0.0},
       {"objectness": 1.0, "rpn_cls": 1.4, "rpn_reg": 8.2, "refine_cls": 2.1, "refine_box": 12.4, "refine_ori": 2.0},
       {"objectness": 0.9, "rpn_cls": 1.5, "rpn_reg": 3.8, "refine_cls": 1.3, "refine_box": 7.8, "refine_ori": 1.0}]


def test_compare_losses_tolerance_and_stage_terms():
    compare = _load("gpu_check").compare_losses
    same = compare(_rows(CPU), _rows(CPU), 4, rtol=0.0, atol=0.0)
    assert same["passed"] and same["iterations_compared"] == 4 and same["values_compared"] == 16
    assert same["max_rel_diff"] == 0.0

    near = [dict(v) for v in CPU]
    near[2]["refine_box"] *= 1.03  # 3 % off: within 5 %
    near[1]["rpn_reg"] = 0.0005  # a near-zero term: within the absolute floor
    near[0]["rpn_cls"] = 9.0  # not trained at stage 1: not compared
    res = compare(_rows(CPU), _rows(near), 4, rtol=0.05, atol=1e-3)
    assert res["passed"], res["problems"]
    assert res["max_rel_diff"] == pytest.approx(0.03, abs=1e-4)
    assert not compare(_rows(CPU), _rows(near), 4, rtol=0.0, atol=0.0)["passed"]

    far = [dict(v) for v in CPU]
    far[3]["rpn_cls"] *= 1.10  # 10 % off: a failure
    res = compare(_rows(CPU), _rows(far), 4, rtol=0.05, atol=1e-3)
    assert not res["passed"] and len(res["problems"]) == 1 and "iteration 4 rpn_cls" in res["problems"][0]

    broken = _rows(CPU)
    broken[2]["refine_cls"] = "nan"
    res = compare(_rows(CPU), broken, 4, rtol=0.05, atol=1e-3)
    assert not res["passed"] and "not finite" in res["problems"][0]


def test_compare_losses_needs_every_iteration():
    compare = _load("gpu_check").compare_losses
    res = compare(_rows(CPU), _rows(CPU)[:3], 4, rtol=0.05, atol=1e-3)
    assert not res["passed"] and res["iterations_compared"] == 3
    assert "iteration 4 missing from the device log" in res["problems"]
    assert not compare(_rows(CPU), _rows(CPU), 5, rtol=0.05, atol=1e-3)["passed"]  # asked for more than ran


def test_a_failing_phase_is_reported_and_the_rest_still_runs(tmp_path, monkeypatch):
    gc = _load("gpu_check")
    real, calls = gc.train, []

    def flaky(cfg, data_root, split, out_dir, **kw):
        calls.append(Path(out_dir).name)
        if Path(out_dir).name == "train_fp32" and kw.get("resume"):  # fp32 breaks in its second stage
            raise RuntimeError("simulated device failure")
        return real(cfg, data_root, split, out_dir, **kw)

    monkeypatch.setattr(gc, "train", flaky)
    threads = torch.get_num_threads()
    try:
        rc = gc.main(["--device", "cpu", "--tiny", "--threads", "1", "--iters", "4", "--compare-iters", "2",
                      "--json", str(tmp_path / "s.json")])
    finally:
        torch.set_num_threads(threads)
    assert rc == 1
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["errors"] == ["train fp32: RuntimeError: simulated device failure"]
    fp32, bf16 = s["train"]["fp32"], s["train"]["bf16"]
    assert not fp32["complete"] and fp32["iterations"] == 1 and fp32["it_per_s"] > 0
    assert bf16["complete"] and bf16["iterations"] == 4
    assert s["inference"]["fp32"]["checkpoint"].endswith("train_bf16/final.pt")  # the finished run's
    assert s["loss_check"]["status"] == "PASS" and s["loss_check"]["iterations_compared"] == 2
    assert calls.count("train_bf16") == 4 and "compare_cpu" in calls and "compare_device" in calls
