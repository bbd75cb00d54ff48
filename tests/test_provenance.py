"""Provenance (tlnet.provenance) of runs, checkpoints, inference and evaluation, and the
determinism the README states: identical settings give identical weights."""

import csv
import json
import subprocess

import pytest
import torch

from tlnet import provenance
from tlnet.cli import main as cli_main
from tlnet.config import make_config
from tlnet.training import train

from conftest import REPO

SETTINGS = ["train.threads=1"]


@pytest.fixture(scope="module")
def runs(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    threads = torch.get_num_threads()
    try:
        for name in ("a", "b"):
            train(make_config("tiny", SETTINGS, mode="stereo"), scene, "train", root / name, progress=False)
    finally:
        torch.set_num_threads(threads)
    return root


def test_two_runs_with_identical_settings_end_with_identical_weights(runs):
    a = torch.load(runs / "a" / "final.pt", weights_only=True)
    b = torch.load(runs / "b" / "final.pt", weights_only=True)
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    rows = [list(csv.DictReader(open(runs / n / "metrics.csv"))) for n in ("a", "b")]
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in rows[0]] == \
        [{k: v for k, v in r.items() if k != "seconds"} for r in rows[1]]
    # and training did something: the weights moved from their start
    torch.manual_seed(0)
    from tlnet.model.detector import TLNet

    init = TLNet(make_config("tiny", mode="stereo").model).state_dict()
    assert any(not torch.equal(init[k], a["model"][k]) for k in init)


def test_a_run_records_what_produced_it(runs):
    record = json.loads((runs / "a" / "provenance.json").read_text())["runs"]
    assert len(record) == 1
    r = record[0]
    assert r["threads"] == 1 and r["device"] == "cpu" and r["precision"] == "fp32"
    assert r["torch"] == torch.__version__ and r["torchvision"] and r["python"]
    assert r["iterations_from"] == 0 and r["iterations_to"] == 8 and r["wall_s"] > 0
    assert r["config"] == json.loads((runs / "a" / "config.json").read_text())
    assert r["command"] and r["world_size"] == 1
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout (CI's clone is one): the commit is this one
        assert r["commit"] == head.stdout.strip() and isinstance(r["dirty"], bool)
    state = torch.load(runs / "a" / "final.pt", weights_only=True)
    assert state["provenance"]["commit"] == r["commit"] and state["provenance"]["iterations_to"] == 8


def test_a_resumed_run_adds_an_entry(scene, tmp_path):
    threads = torch.get_num_threads()
    try:
        train(make_config("tiny", SETTINGS, mode="stereo"), scene, "train", tmp_path, progress=False,
              max_iterations=4)
        train(make_config("tiny", mode="stereo"), scene, "train", tmp_path, resume=True, progress=False,
              resume_overrides=["train.threads=2"])
    finally:
        torch.set_num_threads(threads)
    first, second = json.loads((tmp_path / "provenance.json").read_text())["runs"]
    assert (first["iterations_from"], first["iterations_to"]) == (0, 4)
    assert (second["iterations_from"], second["iterations_to"]) == (4, 8)
    assert (first["threads"], second["threads"]) == (1, 2)  # the change that makes the run differ is on record


def test_infer_and_eval_record_the_run_they_come_from(runs, scene, tmp_path, capsys):
    run = runs / "a"
    results = run / "val_results"
    assert cli_main(["infer", "--checkpoint", str(run / "final.pt"), "--data", str(scene), "--split", "train",
                     "--out", str(results), "--no-progress", "--device", "cpu"]) == 0
    inference = json.loads((results / "inference.json").read_text())
    assert inference["checkpoint"] == str((run / "final.pt").resolve()) and inference["frames"] == 2
    assert inference["provenance"]["torch"] == torch.__version__
    out = tmp_path / "eval.json"
    # a result folder outside the run folder: found through inference.json's checkpoint
    moved = tmp_path / "elsewhere"
    results.rename(moved)
    assert cli_main(["eval", "--label-dir", str(scene / "training" / "label_2"), "--result-dir", str(moved),
                     "--json", str(out)]) == 0
    meta = json.loads(out.read_text())["meta"]
    assert meta["run"]["run_dir"] == str(run.resolve()) or meta["run"]["run_dir"] == str(run)
    assert meta["run"]["runs"][0]["iterations_to"] == 8 and meta["run"]["config"]["model"]["mode"] == "stereo"
    assert meta["label_dir"] == str((scene / "training" / "label_2").resolve())
    assert meta["result_dir"] == str(moved.resolve())
    assert meta["provenance"]["command"].startswith("tlnet eval") or meta["provenance"]["command"]


def test_an_unreadable_provenance_file_is_kept_aside(tmp_path):
    (tmp_path / "provenance.json").write_text("{ torn")
    provenance.append_run(tmp_path, {"id": "x", "threads": 1})
    kept = list(tmp_path.glob("provenance.unreadable-*.json"))
    assert len(kept) == 1 and kept[0].read_text() == "{ torn"
    assert json.loads((tmp_path / "provenance.json").read_text())["runs"] == [{"id": "x", "threads": 1}]
    provenance.append_run(tmp_path, {"id": "x", "threads": 2})  # the same call brought up to date: replaced
    provenance.append_run(tmp_path, {"id": "y", "threads": 1})
    assert [r["threads"] for r in json.loads((tmp_path / "provenance.json").read_text())["runs"]] == [2, 1]
    # a second unreadable file is kept beside the first, not over it
    (tmp_path / "provenance.json").write_text('{"runs": [1, 2]}')
    provenance.append_run(tmp_path, {"id": "z"})
    assert len(list(tmp_path.glob("provenance.unreadable-*.json"))) == 2


def test_command_line_reads_as_typed():
    assert provenance.command_line(["/usr/bin/tlnet", "train", "--out", "a b"]) == "tlnet train --out 'a b'"
    assert provenance.command_line(["/x/src/tlnet/__main__.py", "eval"]) == "tlnet eval"
    assert provenance.command_line(["bench.py", "--x"]) == "bench.py --x"


def test_a_benchmark_line_states_threads_code_and_command(monkeypatch):
    threads = torch.get_num_threads()
    try:
        assert provenance.use_threads(1) == 1 and torch.get_num_threads() == 1
        assert provenance.use_threads(0) == 1  # 0 keeps what is in force
        monkeypatch.setattr("sys.argv", ["benchmarks/inference_cost.py", "--fusion-swap", "--threads", "1"])
        line = provenance.describe("fp32")
    finally:
        torch.set_num_threads(threads)
    code = provenance.code_version()
    assert ", 1 torch threads, precision fp32;" in line
    assert line.endswith("command: benchmarks/inference_cost.py --fusion-swap --threads 1")
    assert (code["commit"][:10] in line) if code["commit"] else "no git checkout" in line
    assert provenance.cpu_name() in line and provenance.cpu_name() not in ("", None)
