"""train.precision: bf16 autocast on the CPU, float32 where it matters, float32 checkpoints."""

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.errors import TLNetError
from tlnet.model import precision as amp
from tlnet.model.coherence import coherence_scores
from tlnet.model.detector import TLNet, make_input
from tlnet.training import load_checkpoint_file, train

from test_model import CARS, scene  # noqa: F401  (module fixture: a 2-frame stereo scene)

BF16 = amp.supported("bf16", "cpu")
needs_bf16 = pytest.mark.skipif(not BF16, reason="this CPU has no bf16 fast path (AVX-512-BF16 / AMX)")


def test_resolve_falls_back_to_fp32_with_one_notice(capsys):
    assert amp.resolve("fp32", "cpu") == "fp32"
    amp._NOTICED.clear()
    assert amp.resolve("fp16", "cpu") == "fp32"  # fp16 is a CUDA precision
    assert amp.resolve("fp16", "cpu") == "fp32"
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["tlnet: train.precision=fp16 requested but fp16 runs on CUDA only; running in fp32"]
    assert amp.grad_scaler("fp16", "cpu") is None and amp.grad_scaler("bf16", "cpu") is None
    with pytest.raises(ValueError):
        amp.resolve("int8", "cpu")


def test_checkpoints_from_before_the_setting_run_as_they_were_trained():
    from tlnet.config import config_from_dict

    old = make_config("cpu").to_dict()
    for key in ("precision", "channels_last", "workers"):
        del old["train"][key]
    cfg = config_from_dict(old)
    assert cfg.train.precision == "fp32" and cfg.train.channels_last is False


def test_config_checks_precision_and_presets_default_to_bf16():
    with pytest.raises(TLNetError, match="train.precision must be one of fp32, bf16, fp16"):
        make_config("cpu", ["train.precision=half"])
    for preset in ("paper", "cpu", "demo"):
        assert make_config(preset).train.precision == "bf16"
    assert make_config("tiny").train.precision == "fp32"


@needs_bf16
def test_coherence_is_float32_under_autocast():
    g = torch.Generator().manual_seed(0)
    left = torch.rand(6, 4, 5, 5, generator=g)
    right = left + 0.01 * torch.rand(6, 4, 5, 5, generator=g)  # nearly equal: s_i close to 1
    ref = coherence_scores(left.double(), right.double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        s = coherence_scores(left.bfloat16(), right.bfloat16())
        s32 = coherence_scores(left, right)
    assert s.dtype == torch.float32 and s32.dtype == torch.float32
    torch.testing.assert_close(s32.double(), ref, atol=1e-6, rtol=0)
    # the bf16 inputs are rounded (8-bit mantissa), the cosine over them is not
    assert (s.double() - ref).abs().max() < 2e-3


@needs_bf16
def test_bf16_model_keeps_float32_rois_coherence_and_weights(scene):  # noqa: F811
    cfg = make_config("tiny", mode="stereo").model
    torch.manual_seed(0)
    model = TLNet(cfg)
    assert model.set_precision("bf16") == "bf16"
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg)
    pool5, feat, logits = model.features(inp)
    assert feat.dtype == torch.bfloat16 and logits.dtype == torch.float32
    assert feat.is_contiguous(memory_format=torch.channels_last)
    left, right = model.roi_crops(feat, CARS, inp, "refine")
    assert left.dtype == right.dtype == torch.float32
    fused = model.roi_features(feat, CARS, inp, "refine")
    assert fused.dtype == torch.float32
    s = coherence_scores(left, right)[:, :, None, None]
    torch.testing.assert_close(fused, s * (left + right))
    assert all(p.dtype == torch.float32 for p in model.parameters())


def _trained(scene, mode, iterations=60):  # noqa: F811
    torch.manual_seed(0)
    cfg = make_config("tiny", ["model.dropout=0"], mode=mode)
    cfg.model.anchor_size = (1.5, 1.65, 4.0)
    model = TLNet(cfg.model)
    inp = make_input(KittiDataset(scene, "train", stereo=mode == "stereo")[0], cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for it in range(iterations):
        loss = sum(model.forward_train(inp, 3, np.random.default_rng(it)).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval(), inp


def _stages(model, inp, proposals, anchors=None):
    """Objectness map, the anchors it keeps, RPN scores of ``anchors`` (default: those kept),
    and the refined boxes and scores of the given proposals: every stage on fixed inputs, so
    two precisions can be compared."""
    from tlnet.model.anchors import decode_refine

    with torch.no_grad():
        _, feat, logits = model.features(inp)
        prob = torch.softmax(logits, 1)[0, 1].numpy()
        kept = model.select_anchors(prob, inp)
        anchors = kept if anchors is None else anchors
        rpn, _ = model.run_head(model.rpn, model.roi_features(model.rpn_map(feat), anchors, inp, "rpn"))
        cls, box, ori = model.run_head(model.refine, model.roi_features(feat, proposals, inp, "refine"))
    boxes = decode_refine(proposals, torch.cat([box, ori], 1).double().numpy(), model.cfg.orientation)
    return prob, kept, torch.softmax(rpn, 1)[:, 1].numpy(), boxes, torch.softmax(cls, 1)[:, 1].numpy()


@needs_bf16
@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_bf16_and_fp32_agree_on_the_same_weights(scene, mode):  # noqa: F811
    """bf16 rounds activations to 8 mantissa bits (0.4 %). On the same weights and inputs
    it moves the objectness and scores by at most 0.03 (the RPN's, 99 % of them by at most
    0.02 and all by at most 0.06) and the refined boxes by at most 3 cm + 0.5 % of their range
    (centre), 2 % (size) and 0.05 rad, for the same proposals. The final detections then
    differ where two boxes nearly tie in NMS; the best score stays."""
    model, inp = _trained(scene, mode)
    model.set_precision("fp32")
    ref = model.predict(inp)
    props = ref["proposals"]
    p32, a32, r32, b32, s32 = _stages(model, inp, props)
    model.set_precision("bf16")
    out = model.predict(inp)
    # the bf16 RPN scores fp32's anchors: the anchor cap takes whole cells by probability, and
    # where two cells nearly tie, bf16's rounding may swap them (and the kept set with them)
    p16, _, r16, b16, s16 = _stages(model, inp, props, anchors=a32)
    assert np.abs(p16 - p32).max() < 0.03
    threshold = model.cfg.objectness.threshold  # no cell near it here: the same cells pass the filter
    assert np.array_equal(p16 >= threshold, p32 >= threshold)
    # the RPN's scores of 2,000 anchors: a few near 0.5, where a score moves most with its logit
    # (by a quarter of the logit's error), moved by up to 0.034 with one thread's weights
    d = np.abs(r16 - r32)
    assert d.max() < 0.06 and np.quantile(d, 0.99) < 0.02
    assert np.abs(s16 - s32).max() < 0.03
    # a centre decodes as the proposal's plus deltas scaled by its size and depth, so bf16's
    # relative rounding moves a far box more (up to 5.3 cm, 3-17 m away, on a Zen 5 with bf16)
    dist = np.linalg.norm(b32[:, :3], axis=1)
    assert (np.abs(b16[:, :3] - b32[:, :3]).max(axis=1) < 0.03 + 0.005 * dist).all()
    # sizes decode as exp(delta) x anchor size, so their rounding error grows with the size: an
    # untrained proposal can come out 14 m long, where 1 % (the most measured, with one thread's
    # weights) is 11 cm
    assert (np.abs(b16[:, 3:6] - b32[:, 3:6]) / b32[:, 3:6]).max() < 0.02
    dyaw = (b16[:, 6] - b32[:, 6] + np.pi) % (2 * np.pi) - np.pi
    # the heading is the angle of a regressed vector, which a short vector turns most: up to
    # 0.026 rad with one thread's weights, 0.006 for all but a few
    assert np.abs(dyaw).max() < 0.05 and np.quantile(np.abs(dyaw), 0.9) < 0.01
    # the whole pipeline: which boxes survive the RPN's and the final NMS (0.01) turns on near-ties
    # among a 60-step model's scores, which bf16 (and another CPU's kernels) can swap, so only
    # what no tie moves is compared: bf16 detects, finitely, and its best score is fp32's
    assert len(ref["boxes"]) >= 4 and len(out["boxes"]) > 0 and np.isfinite(out["boxes"]).all()
    assert abs(out["scores"].max() - ref["scores"].max()) < 0.05


@needs_bf16
@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_bf16_training_lowers_each_loss_like_fp32(scene, mode):  # noqa: F811
    curves = {}
    for prec in ("fp32", "bf16"):
        torch.manual_seed(0)
        cfg = make_config("tiny", ["model.dropout=0"], mode=mode)
        cfg.model.anchor_size = (1.5, 1.65, 4.0)
        model = TLNet(cfg.model)
        model.set_precision(prec)
        inp = make_input(KittiDataset(scene, "train", stereo=mode == "stereo")[0], cfg.model)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        history = []
        for it in range(40):
            losses = model.forward_train(inp, 3, np.random.default_rng(it))
            assert all(v.dtype == torch.float32 for v in losses.values())
            history.append(float(sum(losses.values()).detach()))
            opt.zero_grad()
            sum(losses.values()).backward()
            opt.step()
        curves[prec] = (history[0], np.mean(history[:5]), np.mean(history[-5:]))
    (f, f0, f1), (b, b0, b1) = curves["fp32"], curves["bf16"]
    assert abs(b - f) < 0.02 * f  # the same weights and frame: the same first loss
    assert b1 < 0.7 * b0  # bf16 learns...
    assert b1 < 1.5 * f1  # ...about as far as fp32 in the same steps


@needs_bf16
def test_bf16_training_writes_float32_checkpoints_and_resumes_exactly(scene, tmp_path):  # noqa: F811
    sets = ["train.precision=bf16", "train.stage_iters=2,2,2,2", "train.checkpoint_every=100"]
    train(make_config("tiny", sets, mode="stereo"), scene, "train", tmp_path / "a", progress=False, max_iterations=5)
    train(make_config("tiny", sets, mode="stereo"), scene, "train", tmp_path / "a", resume=True, progress=False,
          max_iterations=1)
    res = train(make_config("tiny", sets, mode="stereo"), scene, "train", tmp_path / "b", progress=False,
                max_iterations=6)
    assert res["precision"] == "bf16"
    a = load_checkpoint_file(tmp_path / "a" / "last.pt")
    b = load_checkpoint_file(tmp_path / "b" / "last.pt")
    assert a["config"]["train"]["precision"] == "bf16"
    for k, v in b["model"].items():
        assert not v.is_floating_point() or v.dtype == torch.float32, k
        torch.testing.assert_close(a["model"][k], v, msg=k)
    assert "precision" in (tmp_path / "b" / "metrics.csv").read_text().splitlines()[0]


def test_scaled_training_counts_and_logs_skipped_steps(scene, tmp_path, monkeypatch):  # noqa: F811
    """The fp16 path (a GradScaler) on the CPU: a scale so large that the scaled loss
    overflows makes the scaler skip steps; they are counted, logged and leave the weights alone."""
    import tlnet.training as training

    monkeypatch.setattr(training.amp, "grad_scaler",
                        lambda precision, device: torch.amp.GradScaler("cpu", init_scale=2.0 ** 127))
    cfg = make_config("tiny", ["train.stage_iters=2,0,0,0", "train.log_every=1"], mode="mono")
    res = train(cfg, scene, "train", tmp_path / "run", progress=False)
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    skipped = [int(r.split(",")[-1]) for r in rows[1:]]
    assert skipped == [1, 2] and res["skipped_steps"] == 2  # 1.7 x 2^127 overflows, and so does half of it
    state = load_checkpoint_file(tmp_path / "run" / "final.pt")
    assert state["grad_scaler"]["scale"] == 2.0 ** 125  # each skipped step halved the scale
    torch.manual_seed(cfg.train.seed)
    untrained = TLNet(cfg.model).state_dict()
    assert all(torch.equal(v, state["model"][k]) for k, v in untrained.items())  # no step was taken
