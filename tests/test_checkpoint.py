"""Checkpoint files (tlnet.checkpoint): weights_only reading, one-line errors, old files,
device names, and resumed runs that log every iteration once."""

import csv
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from tlnet.checkpoint import (
    FORMAT, build_model, load_checkpoint_file, resolve_device, save_checkpoint,
)
from tlnet.cli import main as cli_main
from tlnet.config import config_from_dict, make_config
from tlnet.data.dataset import KittiDataset
from tlnet.errors import TLNetError
from tlnet.inference import load_model, predict_frame
from tlnet.model.detector import TLNet
from tlnet.training import train

W, H = 1242, 375
HAS_CUDA = torch.cuda.is_available()

# ------------------------------------------------------------------ fixtures (the two-car scene of conftest.py)


@pytest.fixture(scope="module")
def run(scene, tmp_path_factory):
    """A tiny stereo run folder with final.pt (read-only for the tests: copy before editing)."""
    out = tmp_path_factory.mktemp("run")
    train(make_config("tiny", ["train.stage_iters=1,1,1,1"], mode="stereo"), scene, "train", out, progress=False)
    return out


def one_line(exc_or_text) -> str:
    text = str(exc_or_text.value if hasattr(exc_or_text, "value") else exc_or_text).strip()
    assert "\n" not in text, text
    return text


# ------------------------------------------------------------------ pickled code is refused

PLANTED = {"ran": False}


def _plant(marker):
    """What a malicious checkpoint's object would call on unpickling."""
    PLANTED["ran"] = True
    open(marker, "w").close()
    return {}


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return _plant, (self.marker,)


def test_a_checkpoint_with_a_pickled_object_is_refused_and_its_code_never_runs(run, scene, tmp_path, capsys):
    # a complete checkpoint, so that an unsafe loader would accept it whole
    state = torch.load(run / "final.pt", weights_only=True)
    marker = tmp_path / "planted"
    state["extra"] = _Payload(str(marker))
    evil = tmp_path / "evil.pt"
    torch.save(state, evil)
    PLANTED["ran"] = False
    with pytest.raises(TLNetError, match="pickled Python objects") as err:
        load_checkpoint_file(evil)
    assert str(evil) in one_line(err) and "_plant" in str(err.value)
    with pytest.raises(TLNetError):
        load_model(evil, "cpu")
    code = cli_main(["infer", "--checkpoint", str(evil), "--data", str(scene), "--split", "train",
                     "--out", str(tmp_path / "res"), "--no-progress"])
    assert code == 2 and "pickled Python objects" in one_line(capsys.readouterr().err)
    assert not marker.exists() and not PLANTED["ran"]


# ------------------------------------------------------------------ unreadable and foreign files

def test_a_truncated_checkpoint_names_the_file(run, tmp_path):
    data = (run / "final.pt").read_bytes()
    half = tmp_path / "half.pt"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(TLNetError, match="truncated") as err:
        load_checkpoint_file(half)
    assert one_line(err).startswith(str(half))


@pytest.mark.parametrize("content", [b"", b"\x80\x02}q\x00.", bytes(np.random.default_rng(0).integers(0, 256, 4096,
                                                                                                  dtype=np.uint8))])
def test_random_or_empty_bytes_are_not_a_checkpoint(tmp_path, content):
    f = tmp_path / "noise.pt"
    f.write_bytes(content)
    with pytest.raises(TLNetError) as err:
        load_checkpoint_file(f)
    assert one_line(err).startswith(str(f))


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(TLNetError, match="checkpoint not found"):
        load_checkpoint_file(tmp_path / "nope.pt")
    with pytest.raises(TLNetError, match="not a file"):
        load_checkpoint_file(tmp_path)


def test_a_torch_file_without_the_format_tag_is_not_a_tlnet_checkpoint(run, tmp_path):
    state = torch.load(run / "final.pt", weights_only=True)
    del state["format"]
    torch.save(state, tmp_path / "untagged.pt")
    with pytest.raises(TLNetError, match="not a tlnet checkpoint") as err:
        load_checkpoint_file(tmp_path / "untagged.pt")
    one_line(err)
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(TLNetError, match="not a tlnet checkpoint"):
        load_checkpoint_file(tmp_path / "list.pt")
    torch.save({"format": "tlnet-checkpoint-9"}, tmp_path / "future.pt")
    with pytest.raises(TLNetError, match="another version"):
        load_checkpoint_file(tmp_path / "future.pt")


def test_a_checkpoint_without_config_or_iteration_gets_one_line(tmp_path):
    torch.save({"format": FORMAT, "model": {}}, tmp_path / "bare.pt")
    with pytest.raises(TLNetError, match="incomplete checkpoint: no config, iteration") as err:
        load_checkpoint_file(tmp_path / "bare.pt")
    one_line(err)
    torch.save({"format": FORMAT, "model": {"w": 3}, "config": {}, "iteration": 1}, tmp_path / "noweights.pt")
    with pytest.raises(TLNetError, match="not a state dict"):
        load_checkpoint_file(tmp_path / "noweights.pt")


def test_a_checkpoint_for_inference_only_cannot_be_resumed(run, scene, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    state = torch.load(run / "final.pt", weights_only=True)
    del state["optimizer"]
    torch.save(state, out / "last.pt")
    with pytest.raises(TLNetError, match="cannot resume from this checkpoint: it has no optimizer") as err:
        train(make_config("tiny", mode="stereo"), scene, "train", out, resume=True, progress=False)
    one_line(err)


# ------------------------------------------------------------------ weights that do not fit

def test_weights_of_another_preset_give_one_line_with_the_presets_and_a_shape(run, tmp_path):
    state = torch.load(run / "final.pt", weights_only=True)
    # the checkpoint's config edited to say cpu: the cpu network is wider than tiny's weights
    state["config"] = make_config("cpu", mode="stereo").to_dict()
    torch.save(state, tmp_path / "edited.pt")
    with pytest.raises(TLNetError, match="weights do not fit this model") as err:
        load_model(tmp_path / "edited.pt", "cpu")
    text = one_line(err)
    assert text.startswith(str(tmp_path / "edited.pt")) and "preset 'cpu', stereo" in text
    assert "shape mismatch" in text and "(8, 3, 3, 3) in the file vs (16, 3, 3, 3) in the model" in text
    # a model asked for with another preset: both are named
    state = load_checkpoint_file(run / "final.pt")
    with pytest.raises(TLNetError) as err:
        build_model(state, run / "final.pt", make_config("cpu", mode="stereo"))
    text = one_line(err)
    assert "checkpoint preset 'tiny', stereo; this model preset 'cpu', stereo" in text and "shape mismatch" in text


def test_missing_and_unexpected_weights_are_named(run, tmp_path):
    state = torch.load(run / "final.pt", weights_only=True)
    gone = sorted(state["model"])[0]
    del state["model"][gone]
    state["model"]["head.extra.weight"] = torch.zeros(2)
    torch.save(state, tmp_path / "holes.pt")
    with pytest.raises(TLNetError, match="weights do not fit") as err:
        load_model(tmp_path / "holes.pt", "cpu")
    text = one_line(err)
    assert f"1 missing key: {gone}" in text and "1 unexpected key: head.extra.weight" in text
    assert "checkpoint preset 'tiny', stereo" in text


def test_config_errors_name_the_checkpoint(run, tmp_path, monkeypatch):
    import tlnet.checkpoint as ckpt

    state = load_checkpoint_file(run / "final.pt")

    def refuse(d):
        raise TLNetError("model.rpn_fc must be >= 1, got 0")

    monkeypatch.setattr(ckpt, "config_from_dict", refuse)
    with pytest.raises(TLNetError) as err:
        ckpt.checkpoint_config(state, run / "final.pt")
    assert one_line(err) == f"{run / 'final.pt'}: model.rpn_fc must be >= 1, got 0"
    monkeypatch.undo()
    with pytest.raises(TLNetError, match="not a dict of model and train settings"):
        ckpt.checkpoint_config({**state, "config": {"model": 3}}, run / "final.pt")


# ------------------------------------------------------------------ writing

def test_saved_checkpoints_read_back_with_weights_only(tmp_path):
    """Optimizer (Adam and SGD with momentum), GradScaler and numpy-valued extras all
    survive ``torch.load(weights_only=True)``; an object that would not is refused at save."""
    cfg = make_config("tiny", mode="mono")
    model = torch.nn.Linear(3, 2)
    for opt in (torch.optim.Adam(model.parameters()), torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)):
        model(torch.ones(1, 3)).sum().backward()
        opt.step()
        path = tmp_path / f"{type(opt).__name__}.pt"
        save_checkpoint(path, model, opt, cfg, 7, extra={"skipped_steps": np.int64(2), "loss": np.float32(0.5)},
                        scaler=torch.amp.GradScaler("cpu"))
        state = torch.load(path, weights_only=True)
        assert state["extra"] == {"skipped_steps": 2, "loss": 0.5} and state["grad_scaler"]["scale"] == 65536.0
        assert load_checkpoint_file(path)["optimizer_kind"] == type(opt).__name__
        assert config_from_dict(state["config"]).model.widths == cfg.model.widths
    with pytest.raises(TypeError, match="cannot be stored"):
        save_checkpoint(tmp_path / "bad.pt", model, opt, cfg, 7, extra={"obj": _Payload("x")})
    assert not (tmp_path / "bad.pt").exists() and not list(tmp_path.glob(".bad.pt*"))


# ------------------------------------------------------------------ checkpoints written before this change

def test_an_old_style_checkpoint_loads_predicts_the_same_and_resumes(run, scene, tmp_path):
    # the model the old file comes from, read the way the old loader did
    state = torch.load(run / "final.pt", weights_only=False)
    cfg = config_from_dict(state["config"])
    source = TLNet(cfg.model)
    source.load_state_dict(state["model"])
    source.pixel_centres = False  # how files of format 1 map projected pixels into the input
    source.eval()
    source.set_precision(cfg.train.precision, cfg.train.channels_last)
    old = {"format": "tlnet-checkpoint-1", "mode": cfg.model.mode, "config": cfg.to_dict(), "iteration": 4,
           "model": {**source.state_dict(), "backbone.stale.running_mean": torch.zeros(8)},
           "optimizer": state["optimizer"], "optimizer_kind": state["optimizer_kind"],
           "torch_rng": torch.get_rng_state(),
           "cuda_rng": [], "extra": {}}  # no grad_scaler: files from before fp16 lack it
    (tmp_path / "r").mkdir()
    torch.save(old, tmp_path / "r" / "last.pt")
    model, _ = load_model(tmp_path / "r" / "last.pt", "cpu")
    assert model.pixel_centres is False  # decided by the file's format, not by a setting
    frame = KittiDataset(scene, "train", stereo=True)[0]
    with torch.inference_mode():
        a, b = predict_frame(source, frame), predict_frame(model, frame)
    assert len(a) > 0  # a meaningful comparison
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.score, b.score)
    # and --resume continues from it (one more SGD iteration)
    res = train(make_config("tiny", mode="stereo"), scene, "train", tmp_path / "r", resume=True, progress=False,
                resume_overrides=["train.stage_iters=1,1,2,1"])
    assert res["iterations"] == 1
    # the resumed run keeps its mapping, and says so in the files it writes
    assert torch.load(tmp_path / "r" / "final.pt", weights_only=True)["format"] == "tlnet-checkpoint-1"
    # and a file of today's format keeps pixel centres
    assert state["format"] == FORMAT == "tlnet-checkpoint-2" and load_model(run / "final.pt", "cpu")[0].pixel_centres


# ------------------------------------------------------------------ devices

@pytest.mark.skipif(HAS_CUDA, reason="needs a machine without CUDA")
def test_cuda_on_a_machine_without_it_is_one_line():
    for name in ("cuda", "cuda:0", "CUDA:1"):
        with pytest.raises(TLNetError, match="has no CUDA device") as err:
            resolve_device(name, "train.device")
        assert one_line(err).startswith(f"train.device: '{name}' asked for")


def test_device_names(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" auto ").type == ("cuda" if HAS_CUDA else "cpu")
    for bad in ("bogus", "cuda:x", "gpu", "", "cuda:-1"):
        with pytest.raises(TLNetError, match="unknown device") as err:
            resolve_device(bad, "--device")
        assert one_line(err).startswith("--device: ")
    # a one-GPU machine: cuda:1 does not exist
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("cuda:0") == torch.device("cuda", 0)
    assert resolve_device("auto") == torch.device("cuda")
    with pytest.raises(TLNetError, match=r"has 1 CUDA device \(cuda:0\)"):
        resolve_device("cuda:1")


def test_cli_device_problems_exit_2_before_any_work(run, scene, tmp_path, capsys):
    missing = str(tmp_path / "missing.pt")  # never read: the device fails first
    base = ["infer", "--checkpoint", missing, "--data", str(scene), "--split", "train", "--out",
            str(tmp_path / "res"), "--no-progress"]
    assert cli_main(base + ["--device", "nonsense"]) == 2
    err = one_line(capsys.readouterr().err)
    assert "--device: unknown device 'nonsense'" in err and "missing.pt" not in err
    if not HAS_CUDA:
        assert cli_main(base + ["--device", "cuda"]) == 2
        assert "has no CUDA device" in one_line(capsys.readouterr().err)
        assert cli_main(["train", "--data", str(scene), "--preset", "tiny", "--out", str(tmp_path / "t"),
                         "--set", "train.device=cuda", "--no-progress"]) == 2
        captured = capsys.readouterr()
        assert "train.device: 'cuda' asked for" in one_line(captured.err) and not (tmp_path / "t").exists()
        assert "resolved config" not in captured.out
    assert not (tmp_path / "res").exists()
    # a bad checkpoint through the CLI: exit 2, one line naming it
    assert cli_main(base) == 2
    assert one_line(capsys.readouterr().err) == f"tlnet infer: error: {missing}: checkpoint not found"
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert cli_main(base[:2] + [str(tmp_path / "bad.pt")] + base[3:]) == 2
    assert "not a readable checkpoint" in one_line(capsys.readouterr().err)


# ------------------------------------------------------------------ resume and the CSV logs

def _iterations(path):
    with open(path, newline="") as fh:
        return [int(r["iteration"]) for r in csv.DictReader(fh)]


def test_a_resumed_run_logs_each_iteration_once(scene, tmp_path):
    """A run interrupted after logging iterations 6 and 7 but before checkpointing them
    (last.pt says 5) logs 6 and 7 again when resumed; the log must hold each once."""
    sets = ["train.stage_iters=2,2,2,2", "train.checkpoint_every=5", "train.log_every=1", "train.val_every=1",
            "train.val_frames=1"]
    out = tmp_path / "run"

    def go(**kw):
        return train(make_config("tiny", sets, mode="mono"), scene, "train", out, progress=False, val_split="train",
                     **kw)

    go(max_iterations=5)
    shutil.copy(out / "last.pt", tmp_path / "at5.pt")
    go(resume=True, max_iterations=2)  # logs 6, 7 and checkpoints 7 ...
    shutil.copy(tmp_path / "at5.pt", out / "last.pt")  # ... which the crash never wrote
    assert _iterations(out / "metrics.csv") == [1, 2, 3, 4, 5, 6, 7]
    go(resume=True)
    assert _iterations(out / "metrics.csv") == list(range(1, 9))
    assert _iterations(out / "val.csv") == [5, 6, 7, 8]
    assert load_checkpoint_file(out / "final.pt")["iteration"] == 8
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporary files
    # resuming a finished run validates it again: the row for iteration 8 is replaced, not repeated
    go(resume=True)
    assert _iterations(out / "val.csv") == [5, 6, 7, 8]
    assert _iterations(out / "metrics.csv") == list(range(1, 9))
    raw = (out / "val.csv").read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n")  # one line ending throughout


def test_inference_and_checkpoints_do_not_import_training():
    """Layering: training uses checkpoint and inference, never the other way round."""
    probe = "import sys, tlnet.inference, tlnet.checkpoint; print('tlnet.training' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


# ------------------------------------------------------------------ --init: a run started from another's weights

def test_init_copies_every_tensor_of_matching_name_and_shape(scene, tmp_path):
    from tlnet.checkpoint import init_weights

    mono_run = tmp_path / "mono"
    train(make_config("tiny", ["train.stage_iters=1,1,1,1"], mode="mono"), scene, "train", mono_run, progress=False)
    state = load_checkpoint_file(mono_run / "final.pt")
    # reweighting has no parameters: a mono model fills every tensor of TLNet
    torch.manual_seed(1)
    stereo = TLNet(make_config("tiny", mode="stereo").model)
    took = init_weights(stereo, state, mono_run / "final.pt")
    assert took["copied"] == took["of"] == len(stereo.state_dict()) and took["from"].endswith("mono")
    for k, v in stereo.state_dict().items():
        assert torch.equal(v, state["model"][k]), k
    # concatenation doubles the heads' first inputs: those keep their own initialisation
    torch.manual_seed(1)
    concat = TLNet(make_config("tiny", ["model.fusion_rpn=concat", "model.fusion_refine=concat"], mode="stereo").model)
    before = {k: v.clone() for k, v in concat.state_dict().items()}
    took = init_weights(concat, state, mono_run / "final.pt")
    differ = {k for k, v in concat.state_dict().items() if tuple(v.shape) != tuple(state["model"][k].shape)}
    assert differ == {"rpn.cls.0.0.weight", "rpn.reg.0.0.weight", "refine.trunk.0.weight"}
    assert took["copied"] == took["of"] - len(differ)
    for k, v in concat.state_dict().items():
        assert torch.equal(v, before[k] if k in differ else state["model"][k]), k
    # a file of another network fits nothing: one line naming it
    with pytest.raises(TLNetError) as err:
        init_weights(concat, {"model": {"fc.weight": torch.zeros(3)}, "config": state["config"]}, tmp_path / "x.pt")
    assert "x.pt" in one_line(err) and "--init: no tensor of this checkpoint" in str(err.value)


def test_a_run_started_with_init_records_it_and_cannot_resume_with_it(scene, tmp_path, run):
    import json

    out = tmp_path / "warm"
    rc = cli_main(["train", "--data", str(scene), "--preset", "tiny", "--mode", "stereo", "--out", str(out),
                   "--init", str(run / "final.pt"), "--set", "train.stage_iters=1,1,0,0", "--no-progress"])
    assert rc == 0
    entry = json.loads((out / "provenance.json").read_text())["runs"][0]
    assert entry["init"]["checkpoint"] == str(run / "final.pt") and entry["init"]["copied"] == entry["init"]["of"]
    with pytest.raises(TLNetError, match="--init starts a new run"):
        train(make_config("tiny", mode="stereo"), scene, "train", out, resume=True, init=run / "final.pt",
              progress=False)
    # a missing file is one line before any work (exit 2)
    assert cli_main(["train", "--data", str(scene), "--preset", "tiny", "--out", str(tmp_path / "none"),
                     "--init", str(tmp_path / "missing.pt"), "--no-progress"]) == 2
    assert not (tmp_path / "none").exists()
