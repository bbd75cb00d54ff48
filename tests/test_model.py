"""Detector stages: shapes, anchors, objectness targets, encodings, training, resume, export."""

import math

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import read_labels
from tlnet.geometry import alpha_from_ry, project_points
from tlnet.model.anchors import (
    anchor_grid, decode_refine, decode_rpn, encode_refine, encode_rpn, frame_anchors, from_axis_aligned,
    objectness_targets, to_axis_aligned,
)
from tlnet.model.detector import TLNet, make_input
from tlnet.model.matching import depth_jitter
from tlnet.training import load_checkpoint_file, stage_of, train

from conftest import CARS, P2_KITTI, write_two_car_scene

W, H = 1242, 375


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_two_car_scene(tmp_path_factory.mktemp("scene"))


# ------------------------------------------------------------------ anchors and targets

def test_anchor_count_and_placement_on_flat_plane():
    grid = anchor_grid(0.25, (0.0, 70.0), (-40.0, 40.0))
    assert len(grid) == 320 * 280
    np.testing.assert_allclose(np.unique(np.diff(np.unique(grid[:, 0]))), 0.25)
    anchors = frame_anchors(grid, (1.5, 1.6, 3.9), [0, -1, 0, 1.65], P2_KITTI, (W, H), min_depth=1.0)
    assert np.all(anchors[:, 1] == 1.65)  # bottoms on the road 1.65 m below the camera
    n = len(anchors) // 2
    assert np.all(anchors[:n, 6] == 0) and np.allclose(anchors[n:, 6], math.pi / 2)
    centre = anchors[:, :3] - [0, 0.75, 0]
    uv = project_points(centre, P2_KITTI)
    assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
    assert anchors[:, 2].min() >= 1.0 and anchors[:, 2].max() < 70.0
    # at depth z the frustum is |x| < z * cx / f wide: count one row by hand
    row = anchors[:n][np.isclose(anchors[:n, 2], 40.125)]
    expected = np.sum((np.arange(-40 + 0.125, 40, 0.25) * 721.5377 / 40.125 + 609.5593 + 44.85728 / 40.125 >= 0)
                      & (np.arange(-40 + 0.125, 40, 0.25) * 721.5377 / 40.125 + 609.5593 + 44.85728 / 40.125 < W))
    assert len(row) == expected
    tilted = frame_anchors(grid, (1.5, 1.6, 3.9), [0, -1, 0.05, 1.65], P2_KITTI, (W, H), 1.0)
    np.testing.assert_allclose(tilted[:, 1], 1.65 + 0.05 * tilted[:, 2])  # y = -(c z + d) / b


def test_objectness_targets_paper_and_official_rules():
    box = np.array([[0.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.0]])
    centre = project_points(box[:, :3] - [0, 0.75, 0], P2_KITTI)[0]
    t = objectness_targets(box, np.zeros((1, 4)), P2_KITTI, (W, H), (W, H // 32 * 32 + 32), "paper", 1.8, cell=32)
    rows, cols = np.nonzero(t)
    # every foreground cell centre is within 1.8 cells of the projected centre, and only those
    gy, gx = np.mgrid[0:t.shape[0], 0:t.shape[1]]
    sy = (H // 32 * 32 + 32) / H
    d = np.hypot((gx + 0.5) * 32 - centre[0], (gy + 0.5) * 32 - centre[1] * sy)
    np.testing.assert_array_equal(t == 1, d < 1.8 * 32)
    assert t.sum() >= 8
    b2d = np.array([[100.0, 100.0, 300.0, 200.0]])
    t2 = objectness_targets(box, b2d, P2_KITTI, (W, H), (W + 6, 384), "official", box_fraction=0.25, cell=32)
    assert t2.shape == (12, 39) and t2.sum() > 0
    rows, cols = np.nonzero(t2)
    assert cols.min() * 32 + 16 >= 150 * (W + 6) / W - 32 and cols.max() * 32 + 16 <= 250 * (W + 6) / W + 32


def test_encodings_round_trip():
    rng = np.random.default_rng(0)
    gt = np.c_[rng.uniform(-10, 10, 30), rng.uniform(1, 2, 30), rng.uniform(5, 50, 30), rng.uniform(1.3, 1.8, 30),
               rng.uniform(1.5, 1.8, 30), rng.uniform(3.5, 4.5, 30), rng.uniform(-math.pi, math.pi, 30)]
    anchors = gt + rng.normal(0, 0.3, gt.shape) * [1, 0.1, 1, 0.05, 0.05, 0.1, 0]
    anchors[:, 6] = rng.choice([0.0, math.pi / 2], 30)
    a_aa, g_aa = to_axis_aligned(anchors), to_axis_aligned(gt)
    np.testing.assert_allclose(decode_rpn(a_aa, encode_rpn(a_aa, g_aa)), g_aa, atol=1e-9)
    for orientation in ("local", "global"):
        t = encode_refine(anchors, gt, orientation)
        back = decode_refine(anchors, t, orientation)
        np.testing.assert_allclose(back[:, :6], gt[:, :6], atol=1e-9)
        np.testing.assert_allclose(np.cos(back[:, 6] - gt[:, 6]), 1.0, atol=1e-9)  # heading, no pi ambiguity
    # axis-aligned form: the longer side becomes the length, yaw 0 or 90 degrees
    box = from_axis_aligned(np.array([[0, 1, 10, 1.6, 1.5, 3.9]]))
    np.testing.assert_allclose(box, [[0, 1, 10, 1.5, 1.6, 3.9, math.pi / 2]])


def test_stage_schedule():
    assert [stage_of(i, (2, 3, 1, 2)) for i in range(8)] == [1, 1, 2, 2, 2, 3, 4, 4]


# ------------------------------------------------------------------ the network

OFFICIAL = ["model.coherence=official", "model.fused_maps=official"]


@pytest.mark.parametrize("mode,fusion,extra", [("mono", "reweight", []), ("stereo", "reweight", []),
                                              ("stereo", "reweight", OFFICIAL),
                                              ("stereo", "reweight", ["model.coherence_pool=2,3"]),
                                              ("stereo", "concat", []), ("stereo", "add", [])])
def test_shapes_through_every_stage(scene, mode, fusion, extra):
    cfg = make_config("tiny", [f"model.fusion_rpn={fusion}", f"model.fusion_refine={fusion}"] + extra, mode=mode).model
    model = TLNet(cfg)
    ds = KittiDataset(scene, "train", stereo=mode == "stereo")
    inp = make_input(ds[0], cfg)
    assert inp.images.shape == (2 if mode == "stereo" else 1, 3, 64, 192)
    pool5, feat = model.backbone(inp.images)
    assert pool5.shape == (inp.images.shape[0], 16, 2, 6) and feat.shape == (inp.images.shape[0], 8, 64, 192)
    losses = model.forward_train(inp, 3, np.random.default_rng(0))
    assert set(losses) == {"objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box", "refine_ori"}
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    first = model.backbone.blocks[0][0].weight.grad
    assert first is not None and first.abs().sum() > 0
    model.eval()
    out = model.predict(inp)
    assert out["boxes"].shape[1] == 7 and len(out["scores"]) == len(out["boxes"])
    assert out["objectness"].shape == (2, 6)


def test_stereo_gradients_flow_through_both_images(scene):
    cfg = make_config("tiny", mode="stereo").model
    model = TLNet(cfg)
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg)
    images = inp.images.clone().requires_grad_(True)
    inp.images = images
    losses = model.forward_train(inp, 3, np.random.default_rng(0))
    (losses["rpn_cls"] + losses["refine_cls"]).backward()
    assert images.grad[0].abs().sum() > 0 and images.grad[1].abs().sum() > 0


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_few_iterations_lower_each_loss(scene, mode):
    torch.manual_seed(0)
    cfg = make_config("tiny", ["model.dropout=0", "train.lr=3e-3"], mode=mode)
    cfg.model.anchor_size = (1.5, 1.65, 4.0)
    model = TLNet(cfg.model)
    inp = make_input(KittiDataset(scene, "train", stereo=mode == "stereo")[0], cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for it in range(40):
        losses = model.forward_train(inp, 3, np.random.default_rng(it))
        history.append({k: float(v.detach()) for k, v in losses.items()})
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    for key in history[0]:
        first = np.mean([h[key] for h in history[:5]])
        last = np.mean([h[key] for h in history[-5:]])
        assert last < first, (key, first, last)


def test_checkpoint_resume_gives_the_same_next_step(scene, tmp_path):
    cfg = make_config("tiny", ["train.stage_iters=2,2,2,2", "train.checkpoint_every=100"], mode="stereo")
    train(cfg, scene, "train", tmp_path / "a", progress=False, max_iterations=5)
    train(cfg, scene, "train", tmp_path / "a", resume=True, progress=False, max_iterations=1)
    cfg2 = make_config("tiny", ["train.stage_iters=2,2,2,2", "train.checkpoint_every=100"], mode="stereo")
    train(cfg2, scene, "train", tmp_path / "b", progress=False, max_iterations=6)
    a = load_checkpoint_file(tmp_path / "a" / "last.pt")
    b = load_checkpoint_file(tmp_path / "b" / "last.pt")
    assert a["iteration"] == b["iteration"] == 6
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], msg=k)


def test_resume_applies_train_overrides_and_refuses_model_ones(scene, tmp_path):
    from tlnet.errors import TLNetError

    cfg = make_config("tiny", ["train.stage_iters=1,1,1,1"], mode="mono")
    train(cfg, scene, "train", tmp_path, progress=False)
    assert load_checkpoint_file(tmp_path / "final.pt")["iteration"] == 4
    with pytest.raises(TLNetError, match="cannot change model.dropout"):
        train(make_config("tiny", mode="mono"), scene, "train", tmp_path, resume=True, progress=False,
              resume_overrides=["model.dropout=0.1"])
    res = train(make_config("tiny", mode="mono"), scene, "train", tmp_path, resume=True, progress=False,
                resume_overrides=["train.stage_iters=1,1,3,1"])
    assert res["iterations"] == 2
    state = load_checkpoint_file(tmp_path / "final.pt")
    assert state["iteration"] == 6 and tuple(state["config"]["train"]["stage_iters"]) == (1, 1, 3, 1)


def test_refuses_to_overwrite_a_run(scene, tmp_path):
    from tlnet.errors import TLNetError

    cfg = make_config("tiny", mode="mono")
    train(cfg, scene, "train", tmp_path, progress=False, max_iterations=1)
    with pytest.raises(TLNetError, match="already holds a checkpoint"):
        train(make_config("tiny", mode="mono"), scene, "train", tmp_path, progress=False, max_iterations=1)


def test_inference_writes_kitti_files_the_evaluator_reads(scene, tmp_path):
    from tlnet.cli import main

    cfg = make_config("tiny", mode="stereo")
    train(cfg, scene, "train", tmp_path / "run", progress=False)
    assert main(["infer", "--checkpoint", str(tmp_path / "run" / "final.pt"), "--data", str(scene), "--split", "train",
                 "--out", str(tmp_path / "res"), "--no-progress"]) == 0
    files = sorted((tmp_path / "res").glob("*.txt"))
    assert [f.stem for f in files] == ["000000", "000001"]
    for f in files:
        obj = read_labels(f, require_score=True)
        assert np.all(obj.box2d[:, 0] >= 0) and np.all(obj.box2d[:, 2] <= W - 1)
        np.testing.assert_allclose(obj.alpha, alpha_from_ry(obj.boxes[:, 6], obj.boxes[:, 0], obj.boxes[:, 2]), atol=0.02)
    code = main(["eval", "--label-dir", str(scene / "training" / "label_2"), "--result-dir", str(tmp_path / "res"),
                 "--json", str(tmp_path / "ap.json")])
    assert code == 0 and (tmp_path / "ap.json").exists()
    # a second run into the same folder refuses to replace the results, unless --force
    before = {f.name: f.read_text() for f in files}
    (tmp_path / "res" / "000000.txt").write_text("")
    again = ["infer", "--checkpoint", str(tmp_path / "run" / "final.pt"), "--data", str(scene), "--split", "train",
             "--out", str(tmp_path / "res"), "--no-progress"]
    assert main(again) == 2
    assert (tmp_path / "res" / "000000.txt").read_text() == ""
    assert main(again + ["--force"]) == 0
    assert (tmp_path / "res" / "000000.txt").read_text() == before["000000.txt"]


def test_infer_set_changes_inference_keys_only(scene, tmp_path, capsys):
    from tlnet.cli import main
    from tlnet.inference import load_model

    cfg = make_config("tiny", mode="mono")
    train(cfg, scene, "train", tmp_path / "run", progress=False)
    ckpt = str(tmp_path / "run" / "final.pt")
    model, c = load_model(ckpt, "cpu", ["model.score_threshold=0.9", "model.roi_sampling=1"])
    assert c.model.score_threshold == 0.9 and model.cfg.roi_sampling == 1
    # a threshold above every score of this barely trained model (0.5-0.7) leaves every result file empty
    base = ["infer", "--checkpoint", ckpt, "--data", str(scene), "--split", "train", "--no-progress"]
    assert main(base + ["--out", str(tmp_path / "none"), "--set", "model.score_threshold=1"]) == 0
    assert all(f.read_text() == "" for f in (tmp_path / "none").glob("*.txt"))
    assert len(list((tmp_path / "none").glob("*.txt"))) == 2
    # keys that shape the network (or training) cannot change on a trained checkpoint
    for bad in ("model.rpn_fc=64", "train.lr=1", "model.mode=stereo"):
        assert main(base + ["--out", str(tmp_path / "bad"), "--set", bad]) == 2
        assert "cannot change at inference" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_roi_sampling_reaches_roialign(scene):
    """sampling_ratio 1 samples the bin centre only: on a map that is linear in x the
    bin average equals the centre value, so both settings agree; on a quadratic map
    they differ by the bilinear samples' spread."""
    cfg = make_config("tiny", mode="mono").model
    inp = make_input(KittiDataset(scene, "train")[0], cfg)
    xs = torch.arange(cfg.image_width, dtype=torch.float32)
    outs = {}
    for sr in (1, 2):
        cfg.roi_sampling = sr
        model = TLNet(cfg)
        lin = xs.expand(1, 1, cfg.image_height, cfg.image_width).contiguous()
        quad = (xs ** 2).expand(1, 1, cfg.image_height, cfg.image_width).contiguous()
        outs[sr] = [model.roi_features(m, CARS, inp, "rpn") for m in (lin, quad)]
    torch.testing.assert_close(outs[1][0], outs[2][0], atol=1e-3, rtol=1e-5)
    assert (outs[2][1] - outs[1][1]).abs().max() > 1e-2


def test_official_maps_are_unit_norm_in_the_rpn_only(scene):
    """roi_features tells fuse which stage it serves: scaling the feature map leaves the
    official RPN features unchanged (unit norm) and scales the refinement ones."""
    cfg = make_config("tiny", ["model.coherence=official", "model.fused_maps=official"], mode="stereo").model
    model = TLNet(cfg)
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg)
    fmap = torch.rand(2, 4, cfg.image_height, cfg.image_width)
    rpn = [model.roi_features(fmap * k, CARS, inp, "rpn") for k in (1.0, 10.0)]
    ref = [model.roi_features(fmap * k, CARS, inp, "refine") for k in (1.0, 10.0)]
    torch.testing.assert_close(rpn[0], rpn[1], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(ref[1], 10 * ref[0], atol=1e-4, rtol=1e-4)
    assert rpn[0].abs().sum() > 0


def test_perfect_objectness_keeps_an_anchor_for_every_car(scene):
    """With the ground-truth objectness map as prediction, the anchors that survive the
    filter and the max_anchors cap still contain a positive (BEV IoU >= 0.5) for each car."""
    from tlnet.model.anchors import iou_bev_axis_aligned
    from tlnet.model.detector import CELL

    cfg = make_config("cpu", mode="mono").model
    cfg.anchor_size = (1.5, 1.65, 4.0)
    model = TLNet(cfg)
    inp = make_input(KittiDataset(scene, "train")[0], cfg)
    prob = objectness_targets(inp.gt_boxes, inp.gt_box2d, inp.P2, inp.image_size, model.input_size,
                              cfg.objectness.rule, cfg.objectness.radius, cfg.objectness.box_fraction, CELL)
    kept = model.select_anchors(prob, inp)
    assert len(kept) <= cfg.max_anchors
    best = iou_bev_axis_aligned(to_axis_aligned(kept), to_axis_aligned(inp.gt_boxes)).max(axis=0)
    assert np.all(best >= 0.5), best
    # and the cap does not thin out the positives: most positives of the pool survive
    pool = frame_anchors(model.grid, cfg.anchor_size, inp.plane, inp.P2, inp.image_size, cfg.anchor_min_depth)
    positives = lambda a: (iou_bev_axis_aligned(to_axis_aligned(a), to_axis_aligned(inp.gt_boxes)) >= 0.5).sum(axis=0)
    assert np.all(positives(kept) >= 0.8 * positives(pool)), (positives(kept), positives(pool))


def test_nms_topk_equals_full_nms_prefix():
    """The doubling-prefix NMS keeps exactly the first k boxes of NMS on all boxes,
    including boxes with tied (saturated) scores, and handles k above the survivors."""
    from torchvision.ops import nms

    from tlnet.model.detector import nms_topk

    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(1, 3000))
        xy = torch.from_numpy(rng.uniform(0, 60, (n, 2))).float()
        wh = torch.from_numpy(rng.uniform(1, 6, (n, 2))).float()
        boxes = torch.cat([xy, xy + wh], 1)
        scores = torch.from_numpy(rng.random(n)).float()
        if trial % 2:
            scores[rng.random(n) < 0.3] = 1.0  # ties
        order = torch.argsort(scores, descending=True, stable=True)
        full = order[nms(boxes[order], torch.arange(n, 0, -1, dtype=torch.float32), 0.5)]
        for k in (1, 7, 256, n + 5):
            torch.testing.assert_close(nms_topk(boxes, scores, 0.5, k), full[:k])
    # heavy overlap: few survivors, so the prefix has to double several times
    for k in (17, 40):  # about 18 boxes survive of 2000; k = 40 asks for more than there are
        xy = torch.from_numpy(rng.uniform(0, 30, (2000, 2))).float()
        boxes = torch.cat([xy, xy + 8.0], 1)
        scores = torch.from_numpy(rng.random(2000)).float()
        order = torch.argsort(scores, descending=True, stable=True)
        full = order[nms(boxes[order], torch.arange(2000, 0, -1, dtype=torch.float32), 0.1)]
        first = order[: max(4 * k, 64)]
        assert len(nms(boxes[first], scores[first], 0.1)) < k  # the first prefix is not enough
        torch.testing.assert_close(nms_topk(boxes, scores, 0.1, k), full[:k])
    assert len(nms_topk(boxes[:0], scores[:0], 0.5, 10)) == 0 and len(nms_topk(boxes, scores, 0.5, 0)) == 0
    # with distinct scores it is torchvision's NMS itself
    scores = torch.from_numpy(rng.permutation(len(boxes))).float()
    torch.testing.assert_close(nms_topk(boxes, scores, 0.3, 50), nms(boxes, scores, 0.3)[:50])


# ------------------------------------------------------------------ depth correction
def test_depth_jitter_slides_ground_truths_along_the_left_ray(scene):
    cfg = make_config("tiny", ["model.refine_jitter_copies=3", "model.refine_depth_jitter=2.0"])
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
    boxes, src = depth_jitter(cfg.model, inp.gt_boxes, inp.P2, np.random.default_rng(0))
    assert boxes.shape == (6, 7) and src.tolist() == [0, 0, 0, 1, 1, 1]
    dz = boxes[:, 2] - CARS[src, 2]
    assert np.all(np.abs(dz) <= 2.0) and np.all(np.abs(dz) > 0)
    # the left image of the bottom centre does not move; sizes and yaw are kept
    uv, _ = project_points(boxes[:, :3], P2_KITTI, return_depth=True)
    uv0, _ = project_points(CARS[src, :3], P2_KITTI, return_depth=True)
    np.testing.assert_allclose(uv, uv0, atol=1e-6)
    np.testing.assert_array_equal(boxes[:, 3:], CARS[src, 3:])
    none = make_config("tiny", ["model.refine_jitter_copies=0"]).model
    assert len(depth_jitter(none, inp.gt_boxes, inp.P2, np.random.default_rng(0))[0]) == 0


def test_slid_copies_train_the_box_regression_whatever_their_iou(scene):
    # no proposal can be a positive (IoU >= 1 without the ground truths among them): without the slid copies the regression has
    # nothing to learn from, with them it learns to bring every copy back to its car
    ds = KittiDataset(scene, "train", stereo=True)
    losses = {}
    for copies in (0, 4):
        cfg = make_config("tiny", ["model.refine_pos_iou=1", "model.add_gt_proposals=false",
                                   f"model.refine_jitter_copies={copies}"])
        torch.manual_seed(0)
        model = TLNet(cfg.model)
        model.train()
        out = model.forward_train(make_input(ds[0], cfg.model), 3, np.random.default_rng(0))
        losses[copies] = float(out["refine_box"].detach())
    assert losses[0] == 0.0 and losses[4] > 0.01


def test_box_voting_is_the_score_weighted_mean_of_overlapping_boxes():
    """Hand-computed: three cars at z = 10, 10.4 and 30 (yaw 0: 3.9 m along x, 1.6 m along z).
    The first two overlap by BEV IoU (1.6 - 0.4) / (1.6 + 0.4) = 0.6, the third overlaps neither."""
    from tlnet.model.postprocess import vote

    boxes = np.array([[0.0, 1.6, 10.0, 1.5, 1.6, 3.9, 0.0],
                      [0.0, 1.6, 10.4, 1.7, 1.6, 3.9, 0.3],
                      [2.0, 1.6, 30.0, 1.5, 1.6, 3.9, 0.0]])
    scores = np.array([0.6, 0.2, 0.9])
    out = vote(boxes[[0, 2]], boxes, scores, iou=0.55, min_score=0.05)
    # z = (0.6 * 10 + 0.2 * 10.4) / 0.8 = 10.1; h = (0.6 * 1.5 + 0.2 * 1.7) / 0.8 = 1.55
    np.testing.assert_allclose(out[0], [0.0, 1.6, 10.1, 1.55, 1.6, 3.9, 0.0])
    np.testing.assert_allclose(out[1], boxes[2])  # alone: unchanged
    # above the pair's IoU (0.6) or below the second box's score, nobody else votes
    np.testing.assert_allclose(vote(boxes[[0]], boxes, scores, iou=0.65, min_score=0.05)[0], boxes[0])
    np.testing.assert_allclose(vote(boxes[[0]], boxes, scores, iou=0.55, min_score=0.3)[0], boxes[0])


def test_training_proposals_run_the_rpn_as_at_inference(scene):
    # stage 3's proposals: the RPN on every anchor in eval mode (no dropout noise), without a
    # gradient, and the RPN left in the mode it was in
    from tlnet.model.postprocess import proposals

    ds = KittiDataset(scene, "train", stereo=True)
    cfg = make_config("tiny", ["model.dropout=0.5"], mode="stereo")
    torch.manual_seed(0)
    model = TLNet(cfg.model)
    model.train()
    inp = make_input(ds[0], cfg.model)
    rpn_map = model.rpn_map(model.features([inp])[1])
    pool, _, _, pool_labels = model.anchor_pool(inp)
    anchors, labels = pool[::40].copy(), pool_labels[::40].copy()
    rois = model.project_rois(anchors, inp)
    a = model.training_proposals(anchors, labels, rois, rpn_map, inp)
    b = model.training_proposals(anchors, labels, rois, rpn_map, inp)
    assert model.rpn.training and len(a) > 0
    np.testing.assert_array_equal(a, b)  # dropout on would draw other proposals each time
    model.rpn.eval()
    with torch.no_grad():
        logits, deltas = model.run_head(model.rpn, model.roi_features(rpn_map, None, inp, "rpn", rois))
    np.testing.assert_array_equal(a, proposals(anchors, logits, deltas, cfg.model, labels)[0])


def test_the_weight_average_is_final_pt_and_resumes_exactly(scene, tmp_path):
    from tlnet.training import WeightAverage

    # the update, by hand: decay min(0.5, (1 + n) / (10 + n)) = 2/11 at the first update
    net = torch.nn.Linear(2, 1)
    with torch.no_grad():
        net.weight.fill_(1.0)
        net.bias.fill_(0.0)
    avg = WeightAverage(net, 0.5)
    with torch.no_grad():
        net.weight.fill_(12.0)
    avg.update(net)
    torch.testing.assert_close(avg.weights["weight"], torch.full((1, 2), 2 / 11 * 1.0 + 9 / 11 * 12.0))
    torch.testing.assert_close(avg.averaged_state(net)["bias"], torch.zeros(1))
    for _ in range(20):  # past the warm-up the decay is 0.5
        avg.update(net)
    assert avg.updates == 21 and abs(float(avg.weights["weight"][0, 0]) - 12.0) < 1e-4

    over = ["train.stage_iters=2,2,2,2", "train.checkpoint_every=100", "train.ema=0.9"]
    cfg = make_config("tiny", over, mode="stereo")
    train(cfg, scene, "train", tmp_path / "a", progress=False, max_iterations=5)
    train(cfg, scene, "train", tmp_path / "a", resume=True, progress=False)
    train(make_config("tiny", over, mode="stereo"), scene, "train", tmp_path / "b", progress=False)
    a, b = (load_checkpoint_file(tmp_path / r / "final.pt") for r in "ab")
    last = load_checkpoint_file(tmp_path / "b" / "last.pt")
    assert last["weight_average"]["updates"] == 8 and "weight_average" not in a
    moved = 0
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], msg=k)  # the resumed average is the same
        torch.testing.assert_close(b["model"][k], last["weight_average"]["weights"][k], msg=k)
        moved += not torch.equal(b["model"][k], last["model"][k])
    assert moved > 0  # final.pt holds the average, last.pt the last step's weights
    # a saved average that does not fit the model is one line naming last.pt, before any step
    from tlnet.errors import TLNetError

    train(make_config("tiny", over, mode="stereo"), scene, "train", tmp_path / "c", progress=False, max_iterations=3)
    state = torch.load(tmp_path / "c" / "last.pt", weights_only=True)
    key = next(iter(state["weight_average"]["weights"]))
    state["weight_average"]["weights"][key] = torch.zeros(2, *state["weight_average"]["weights"][key].shape)
    torch.save(state, tmp_path / "c" / "last.pt")
    with pytest.raises(TLNetError, match="weight average does not fit") as err:
        train(cfg, scene, "train", tmp_path / "c", resume=True, progress=False)
    assert "last.pt" in str(err.value)
    with pytest.raises(ValueError):
        WeightAverage(net, 0.5, {"updates": -1, "weights": avg.weights})
