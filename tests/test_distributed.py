"""Mini-batches and multi-process training (tlnet.distributed): per-frame BatchNorm, a
batch's losses as the mean of its frames', and torchrun runs on the CPU (gloo) that match
one process and resume after a checkpoint."""

import copy
import csv
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.model.backbone import FrameBatchNorm
from tlnet.model.detector import TLNet, make_input
from tlnet.model.inputs import Targets

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
# dropout and flip off: the runs compared below must draw nothing that depends on the split
EXACT = ["--set", "model.dropout=0", "--set", "train.flip=0", "--set", "train.threads=1"]


def tiny_model(mode="stereo", **model):
    cfg = make_config("tiny", [f"model.{k}={v}" for k, v in {"dropout": 0, **model}.items()], mode=mode)
    torch.manual_seed(0)
    return TLNet(cfg.model).train(), cfg


def frames_of(scene, cfg):
    ds = KittiDataset(scene, "train", stereo=cfg.model.mode == "stereo")
    return [make_input(ds[i], cfg.model) for i in range(len(ds))]


# ------------------------------------------------------------------ BatchNorm per frame


@pytest.mark.parametrize("per_frame", [1, 2])
def test_batchnorm_of_a_batch_is_each_frames_own(per_frame):
    torch.manual_seed(0)
    bn = FrameBatchNorm(5, per_frame)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 2.0)
        bn.bias.uniform_(-1.0, 1.0)
    # frames with very different statistics: a batch-wide mean would mix them
    x = torch.cat([torch.randn(per_frame, 5, 6, 7) * (k + 1) + 3 * k for k in range(3)]).requires_grad_()
    y = bn(x)
    ref = torch.cat([bn(x[k * per_frame:(k + 1) * per_frame]) for k in range(3)])
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-5)
    # by hand for the last frame: zero mean, unit variance per channel before the affine map
    z = (y[2 * per_frame:] - bn.bias.view(1, -1, 1, 1)) / bn.weight.view(1, -1, 1, 1)
    assert z.mean(dim=(0, 2, 3)).abs().max() < 1e-4
    assert (z.var(dim=(0, 2, 3), unbiased=False) - 1).abs().max() < 1e-3
    # gradients flow to the shared affine parameters as in three separate calls
    (y * torch.arange(y.numel()).view_as(y).sin()).sum().backward()
    g = bn.weight.grad.clone()
    bn.weight.grad = None
    (ref * torch.arange(y.numel()).view_as(y).sin()).sum().backward()
    torch.testing.assert_close(g, bn.weight.grad, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="whole frames"):
        FrameBatchNorm(5, 2)(torch.randn(3, 5, 4, 4))


def test_a_stereo_batchnorm_model_computes_each_frame_as_alone(scene):
    model, cfg = tiny_model("stereo", batchnorm=True)
    f0, f1 = frames_of(scene, cfg)
    _, feat, logits = model.features([f0, f1])
    for k, f in enumerate((f0, f1)):
        _, feat_k, logits_k = model.features(f)
        torch.testing.assert_close(feat[2 * k: 2 * k + 2], feat_k, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(logits[k: k + 1], logits_k, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------ a batch in one process


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_the_losses_of_a_batch_are_the_mean_of_its_frames(scene, mode):
    model, cfg = tiny_model(mode)
    f0, f1 = frames_of(scene, cfg)
    f1 = f1.flip()  # a frame unlike the first: other boxes, other image

    def targets(*frames):
        return [Targets.of(f, np.random.default_rng([3, k])) for k, f in enumerate(frames)]

    both = model([f0, f1], targets(f0, f1), stage=3)
    # each frame alone in a batch of the same size (the same conv kernels, which may round
    # otherwise for another batch size on some CPUs): twice the frame with its own targets' seed
    one = model([f0, f0], [Targets.of(f0, np.random.default_rng([3, 0])) for _ in range(2)], stage=3)
    two = model([f1, f1], [Targets.of(f1, np.random.default_rng([3, 1])) for _ in range(2)], stage=3)
    assert set(both) == {"objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box", "refine_ori"}
    for k in both:
        assert one[k].item() != pytest.approx(two[k].item(), rel=1e-3) or k == "refine_ori"
        assert both[k].item() == pytest.approx((one[k].item() + two[k].item()) / 2, rel=1e-4, abs=1e-6), k
    # the RoIs of the second frame read the second frame's maps (batch index 2 in stereo, 1 in mono)
    rois = model.project_rois(f1.gt_boxes, f1, first=model.views)
    assert rois[:, :, 0].unique().tolist() == [float(model.views + v) for v in range(model.views)]


def test_training_mode_needs_a_target_per_frame_and_eval_mode_detects_each_frame(scene):
    model, cfg = tiny_model("stereo")
    f0, f1 = frames_of(scene, cfg)
    with pytest.raises(ValueError, match="one Targets per frame"):
        model([f0, f1], [Targets.of(f0, np.random.default_rng(0))])
    model.eval()
    out = model([f0, f1])
    assert len(out) == 2
    for f, o in zip((f0, f1), out):
        # against the same frame in a batch of the same size (the same conv kernels: a batch of
        # another size may round otherwise on some CPUs, and the untrained boxes go through NMS
        # and a threshold): the other frame of the batch does not leak in
        alone = model([f, f])[0]
        np.testing.assert_allclose(o["boxes"], alone["boxes"], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(o["scores"], alone["scores"], rtol=1e-4, atol=1e-5)


def test_a_two_frame_batch_lowers_the_loss(scene):
    model, cfg = tiny_model("stereo")
    frames = frames_of(scene, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    seen = []
    for step in range(12):
        targets = [Targets.of(f, np.random.default_rng([step, k])) for k, f in enumerate(frames)]
        loss = sum(model(frames, targets, stage=3).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        seen.append(loss.item())
    assert np.mean(seen[-3:]) < 0.8 * np.mean(seen[:3]), seen


# ------------------------------------------------------------------ which frames and draws a rank gets


def test_each_place_of_a_step_draws_from_its_own_generator():
    from tlnet.training import _frame_rng

    draws = {j: tuple(_frame_rng(0, 5, j, 4).random(3)) for j in range(4)}
    assert len(set(draws.values())) == 4  # frames of one step draw independently
    assert tuple(_frame_rng(0, 5, 2, 4).random(3)) == draws[2]  # keyed, so repeatable on any rank
    assert tuple(_frame_rng(0, 6, 2, 4).random(3)) != draws[2]
    # one frame per step keeps the key of earlier versions (their runs repeat)
    assert _frame_rng(0, 5, 0, 1).random() == np.random.default_rng([0, 1_000_003, 5]).random()


def test_rank_r_takes_places_r_r_plus_k_of_each_global_batch(scene, tmp_path, monkeypatch):
    from tlnet import training
    from tlnet.distributed import Context

    class Stop(Exception):
        pass

    seen = {}

    def stream(cache, jobs, workers):  # records the rank's jobs, then stops before any collective
        seen["jobs"] = list(jobs)
        raise Stop
        yield

    monkeypatch.setattr(training, "frame_stream", stream)
    monkeypatch.setattr(training.distributed, "wrap", lambda model, ctx: model)  # no process group here
    cfg = make_config("tiny", ["train.batch_size=2", "train.threads=0"], mode="stereo")  # 0: keeps torch's threads
    places = {}
    for rank in (0, 1):
        out = tmp_path / f"rank{rank}"
        out.mkdir()
        with torch.random.fork_rng(), pytest.raises(Stop):  # _train seeds the global RNG
            training._train(copy.deepcopy(cfg), Context(rank, 2), torch.device("cpu"), scene, "train", out,
                            None, None, False, 3, False)
        places[rank] = [job for job, _ in seen["jobs"]]
    assert places[0] == [(it, j) for it in range(3) for j in (0, 2)]
    assert places[1] == [(it, j) for it in range(3) for j in (1, 3)]


# ------------------------------------------------------------------ torchrun (gloo, 2 processes)


def tlnet_train(scene, out, *extra, procs=1):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"] \
        if procs > 1 else [sys.executable]
    cmd = launcher + ["-m", "tlnet", "train", "--data", str(scene), "--out", str(out), "--preset", "tiny",
                      "--mode", "stereo", "--no-progress", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def weights(path):
    return torch.load(path, weights_only=True)["model"]


def relative_differences(a, b):
    assert a.keys() == b.keys()
    return {k: float((a[k] - b[k]).norm() / b[k].norm().clamp(min=1e-12)) for k in a}


@pytest.fixture(scope="module")
def ddp_runs(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    tlnet_train(scene, root / "one_x2", *EXACT, "--set", "train.batch_size=2")
    tlnet_train(scene, root / "two_x1", *EXACT, procs=2)
    return root


def test_two_processes_of_one_frame_end_where_one_process_of_two_frames_does(ddp_runs):
    a, b = weights(ddp_runs / "two_x1" / "final.pt"), weights(ddp_runs / "one_x2" / "final.pt")
    diff = relative_differences(a, b)
    # Rounding, not arrangement: one batch of 4 images and two of 2 (averaged by gloo) take other
    # kernels' summation orders, which differ by CPU (AVX2, AVX-512, AMX), and Adam turns the noise
    # in near-zero gradients into whole steps: the bound of the 2 x 2 test below (a wrong
    # arrangement is 0.28 off), with the bulk of the weights held much closer
    assert max(diff.values()) < 2e-2, sorted(diff.items(), key=lambda kv: -kv[1])[:3]
    assert np.median(list(diff.values())) < 1e-4
    # and training moved the weights by far more than that
    torch.manual_seed(0)  # the run's seed: its initial weights
    init = TLNet(make_config("tiny", mode="stereo").model).state_dict()
    moved = relative_differences(b, init)
    assert np.median([moved[k] for k in moved if k.endswith("weight")]) > 1e-3
    state = torch.load(ddp_runs / "two_x1" / "final.pt", weights_only=True)
    assert state["extra"]["world_size"] == 2 and len(state["rank_rng"]) == 2
    assert not any((ddp_runs / "two_x1").glob(".*tmp*")), "a rank left a temporary file"


def test_the_logged_losses_are_those_of_the_whole_step(ddp_runs):
    rows = {name: list(csv.DictReader(open(ddp_runs / name / "metrics.csv"))) for name in ("two_x1", "one_x2")}
    assert [r["iteration"] for r in rows["two_x1"]] == [str(i) for i in range(1, 9)]  # rank 0 alone logs
    for x, y in zip(rows["two_x1"], rows["one_x2"]):
        # the refinement's loss depends on which proposals pass the NMS and the sampler, where
        # weights a rounding apart (test above) can swap a near-tie: a looser bound for it
        for k, rel in (("objectness", 1e-3), ("rpn_cls", 1e-3), ("refine_cls", 1e-2)):
            assert float(x[k]) == pytest.approx(float(y[k]), rel=rel, abs=1e-4), (x["iteration"], k)


def test_a_ddp_run_stopped_after_a_checkpoint_resumes_exactly(scene, tmp_path):
    # dropout and flip on: each rank's random state has to come back from the checkpoint
    whole, part = tmp_path / "whole", tmp_path / "part"
    tlnet_train(scene, whole, "--set", "train.threads=1", "--set", "train.flip=0.5", procs=2)
    tlnet_train(scene, part, "--set", "train.threads=1", "--set", "train.flip=0.5", "--max-iterations", "4", procs=2)
    assert (part / "last.pt").exists() and not (part / "final.pt").exists()
    assert torch.load(part / "last.pt", weights_only=True)["iteration"] == 4
    tlnet_train(scene, part, "--resume", procs=2)
    diff = relative_differences(weights(part / "final.pt"), weights(whole / "final.pt"))
    assert max(diff.values()) < 1e-6, sorted(diff.items(), key=lambda kv: -kv[1])[:3]
    logged = [r["iteration"] for r in csv.DictReader(open(part / "metrics.csv"))]
    assert logged == [str(i) for i in range(1, 9)]


def test_resuming_with_another_global_batch_is_refused(scene, tmp_path):
    from tlnet.errors import TLNetError
    from tlnet.training import train

    out = tmp_path / "run"
    train(make_config("tiny", ["train.threads=0"], mode="stereo"), scene, "train", out, progress=False,
          max_iterations=4)
    before = (out / "last.pt").read_bytes(), (out / "config.json").read_text()
    with pytest.raises(TLNetError, match=r"1 process\(es\) x 1 frame\(s\) per step.*now 1 x 2") as err:
        train(make_config("tiny", mode="stereo"), scene, "train", out, resume=True, progress=False,
              resume_overrides=["train.batch_size=2"])
    assert "\n" not in str(err.value)
    assert ((out / "last.pt").read_bytes(), (out / "config.json").read_text()) == before  # nothing written


def test_a_ddp_run_killed_after_a_checkpoint_resumes_exactly(scene, tmp_path):
    """A real SIGKILL of torchrun and both ranks once the first checkpoint exists, then
    --resume: the end is the uninterrupted run's, and every step is logged once."""
    import signal
    import time

    sets = ["--set", "train.threads=1", "--set", "train.flip=0.5", "--set", "train.stage_iters=10,10,10,10",
            "--set", "train.checkpoint_every=5"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    tlnet_train(scene, whole, *sets, procs=2)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "tlnet",
           "train", "--data", str(scene), "--out", str(killed), "--preset", "tiny", "--mode", "stereo",
           "--no-progress", *sets]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.time() + 300
        while not (killed / "last.pt").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert (killed / "last.pt").exists() and not (killed / "final.pt").exists(), "the run ended before the kill"
    stopped_at = torch.load(killed / "last.pt", weights_only=True)["iteration"]
    assert stopped_at % 5 == 0 and 5 <= stopped_at < 40
    tlnet_train(scene, killed, "--resume", procs=2)
    diff = relative_differences(weights(killed / "final.pt"), weights(whole / "final.pt"))
    assert max(diff.values()) < 1e-6, (stopped_at, sorted(diff.items(), key=lambda kv: -kv[1])[:3])
    logged = [r["iteration"] for r in csv.DictReader(open(killed / "metrics.csv"))]
    assert logged == [str(i) for i in range(1, 41)]


def test_two_processes_of_two_frames_end_where_one_process_of_four_does(scene, tmp_path):
    # two frames per rank: each rank's backbone runs a batch of 4 images (per-frame BatchNorm,
    # tiny has it) and takes places r and r + 2 of every global batch of 4
    tlnet_train(scene, tmp_path / "one_x4", *EXACT, "--set", "train.batch_size=4")
    tlnet_train(scene, tmp_path / "two_x2", *EXACT, "--set", "train.batch_size=2", procs=2)
    assert make_config("tiny").model.batchnorm
    diff = relative_differences(weights(tmp_path / "two_x2" / "final.pt"), weights(tmp_path / "one_x4" / "final.pt"))
    # Rounding, not arrangement: a batch of 8 images and two of 4 take other conv kernels' summation
    # orders, and Adam turns the noise in near-zero bias gradients into whole steps. Measured: 4.5e-4
    # at most (a bias) on a Xeon with AVX-512, 4.3e-3 on an EPYC with ATEN_CPU_CAPABILITY=default
    # (scalar kernels); 1 process of 2 frames (another global batch) is 0.28 from one_x4, so 2e-2
    # still tells a wrong step apart 14 times over, whatever the CPU's kernels.
    assert max(diff.values()) < 2e-2, sorted(diff.items(), key=lambda kv: -kv[1])[:3]
