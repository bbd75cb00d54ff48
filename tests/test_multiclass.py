"""Car, Pedestrian and Cyclist in one model (issue 18): config, per-class anchors and
strides, class-aware RPN matching, per-class refinement outputs and NMS, result files
with class names, and `tlnet eval` of every class the labels hold."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from tlnet.cli import main as cli_main
from tlnet.config import (KITTI_MEAN_SIZES, class_anchor_cap, class_sizes, class_stride, config_from_dict,
                          make_config)
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import Objects, read_labels, write_labels
from tlnet.errors import TLNetError
from tlnet.geometry import alpha_from_ry, project_box3d_to_2d
from tlnet.inference import predict_frame
from tlnet.model.detector import TLNet, make_input
from tlnet.model.matching import match, refine_targets, sample, sample_per_class, sample_rpn
from tlnet.model.postprocess import class_rows, detections
from tlnet.training import train

from conftest import CARS, SCENE_H, SCENE_W, write_two_car_scene

THREE = "model.classes=Car,Pedestrian,Cyclist"
PED = np.array([1.0, 1.65, 10.0, 1.76, 0.66, 0.84, 0.0])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The two-car scene with a pedestrian and a cyclist added to every frame's labels."""
    root = write_two_car_scene(tmp_path_factory.mktemp("scene3"))
    from conftest import P2_KITTI

    cyc = np.array([-5.0, 1.65, 12.0, 1.74, 0.6, 1.76, 1.2])
    boxes = np.concatenate([CARS, PED[None], cyc[None]])
    b2d, trunc = project_box3d_to_2d(boxes, P2_KITTI, (SCENE_W, SCENE_H))
    for fid in ("000000", "000001"):
        write_labels(root / "training" / "label_2" / f"{fid}.txt", Objects(
            types=["Car", "Car", "Pedestrian", "Cyclist"], truncated=trunc, occluded=np.zeros(4, np.int64),
            alpha=alpha_from_ry(boxes[:, 6], boxes[:, 0], boxes[:, 2]), box2d=b2d, boxes=boxes))
    return root


def test_three_classes_get_their_own_sizes_and_strides():
    cfg = make_config("cpu", [THREE], mode="stereo")
    m = cfg.model
    assert class_sizes(m) == [KITTI_MEAN_SIZES[c] for c in ("Car", "Pedestrian", "Cyclist")]
    assert [class_stride(m, c) for c in m.classes] == [0.5, 0.25, 0.25]
    # the paper preset: one stride for every class (0 = anchor_stride)
    paper = make_config("paper", [THREE]).model
    assert [class_stride(paper, c) for c in paper.classes] == [0.25, 0.25, 0.25]
    assert make_config("paper").model.classes == ("Car",)  # the paper's preset stays Car-only


def test_the_anchor_pool_holds_each_class_at_its_size_and_stride(scene):
    cfg = make_config("tiny", [THREE, "model.anchor_stride=1.0", "model.anchor_stride_small=0.5"], mode="stereo")
    model = TLNet(cfg.model)
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
    pool, cells, _, label = model.anchor_pool(inp)
    assert set(np.unique(label)) == {0, 1, 2}
    for k, size in enumerate(class_sizes(cfg.model)):
        own = pool[label == k]
        np.testing.assert_allclose(own[:, 3:6], np.broadcast_to(size, own[:, 3:6].shape))
        spacing = np.diff(np.unique(np.round(own[:, 0], 6))).min()
        assert spacing == pytest.approx(1.0 if k == 0 else 0.5)
    # half the stride: about four times the anchors over the same ground
    assert 3.0 < (label == 1).sum() / (label == 0).sum() < 5.0
    # every anchor passes a zero threshold; each class is capped on its own, the classes at
    # half the stride at 4 x 50 (the same ground as the car's 50)
    model.cfg.objectness.threshold = 0.0
    model.cfg.max_anchors = 50
    assert (label == 1).sum() > 200 and (label == 2).sum() > 200  # so that the cap cuts
    anchors, kept = model.select_anchors(np.ones((2, 6)), inp, with_classes=True)
    assert [int((kept == k).sum()) for k in range(3)] == [50, 200, 200]
    assert len(model.select_anchors(np.ones((2, 6)), inp)) == 450
    # the rule of checkpoints written before anchor_cap_by_area: one cap for every class
    model.cfg.anchor_cap_by_area = False
    anchors, kept = model.select_anchors(np.ones((2, 6)), inp, with_classes=True)
    assert [int((kept == k).sum()) for k in range(3)] == [50, 50, 50]
    assert len(model.select_anchors(np.ones((2, 6)), inp)) == 150


def test_the_anchor_cap_of_a_class_scales_with_its_ground_per_anchor():
    m = make_config("cpu", [THREE]).model
    assert (m.max_anchors, m.anchor_stride, m.anchor_stride_small) == (12000, 0.5, 0.25)
    assert [class_anchor_cap(m, c) for c in m.classes] == [12000, 48000, 48000]
    m = make_config("cpu", [THREE, "model.anchor_stride_small=0.2"]).model
    assert [class_anchor_cap(m, c) for c in m.classes] == [12000, 75000, 75000]  # (0.5 / 0.2)^2 = 6.25
    m = make_config("cpu", [THREE, "model.anchor_cap_by_area=false"]).model
    assert [class_anchor_cap(m, c) for c in m.classes] == [12000, 12000, 12000]
    paper = make_config("paper", [THREE]).model  # one stride for all: one cap
    assert [class_anchor_cap(paper, c) for c in paper.classes] == [paper.max_anchors] * 3


def test_an_anchor_matches_ground_truth_of_its_own_class_only():
    car = np.array([0.0, 1.65, 10.0, 1.5, 1.6, 3.9, 0.0])
    gt = np.stack([car, PED])  # the pedestrian's footprint lies inside the car's
    # by hand: BEV IoU(car, pedestrian) = (0.84 * 0.66) / (3.9 * 1.6)
    small = 0.84 * 0.66 / (3.9 * 1.6)
    assert small == pytest.approx(0.0888, abs=1e-4)
    boxes = np.stack([car, PED])
    pos, neg, best = match(boxes, gt, 0.5, 0.3, box_labels=np.array([0, 1]), gt_labels=np.array([0, 1]))
    assert pos.tolist() == [True, True] and best.tolist() == [0, 1]
    # labels swapped: each box may only match the other class's ground truth, which it
    # overlaps by 0.089 < 0.3: both negative, although each sits exactly on an object
    pos, neg, best = match(boxes, gt, 0.5, 0.3, box_labels=np.array([1, 0]), gt_labels=np.array([0, 1]))
    assert pos.tolist() == [False, False] and neg.tolist() == [True, True]
    assert best.tolist() == [1, 0]
    # keep_best: each ground truth keeps its best box *of its class* (IoU 0.089 > 0)
    pos, _, _ = match(boxes, gt, 0.5, 0.3, keep_best=True, box_labels=np.array([1, 0]), gt_labels=np.array([0, 1]))
    assert pos.tolist() == [True, True]
    # without labels (the refinement) both boxes match the car (IoU 1 and 0.089 -> the car is best for box 0)
    pos, neg, best = match(boxes, gt, 0.5, 0.3)
    assert pos.tolist() == [True, True] and best.tolist() == [0, 1]


def test_the_refinement_judges_every_class_by_the_papers_thresholds():
    # the pedestrian (0.84 m long along x, 0.66 m wide) and a car (3.9 x 1.6) far apart;
    # proposals slid along x. By hand, axis-aligned BEV IoU of a box slid by d along its
    # length l (width w): (l - d) w / (2 l w - (l - d) w):
    #   pedestrian 0.3 m: 0.54 * 0.66 / (1.1088 - 0.3564) = 0.4737
    #   pedestrian 0.4 m: 0.44 * 0.66 / (1.1088 - 0.2904) = 0.3548
    #   pedestrian 0.5 m: 0.34 * 0.66 / (1.1088 - 0.2244) = 0.2537
    #   car 1.2 m: 2.7 * 1.6 / (12.48 - 4.32) = 0.5294
    iou = lambda d, l, w: (l - d) * w / (2 * l * w - (l - d) * w)
    assert [round(iou(d, 0.84, 0.66), 4) for d in (0.3, 0.4, 0.5)] == [0.4737, 0.3548, 0.2537]
    assert round(iou(1.2, 3.9, 1.6), 4) == 0.5294
    car = np.array([-10.0, 1.65, 20.0, 1.5, 1.6, 3.9, 0.0])
    gt = np.stack([car, PED])  # a Car and a Pedestrian
    props = np.stack([PED + [d, 0, 0, 0, 0, 0, 0] for d in (0.3, 0.4, 0.5)] + [car + [1.2, 0, 0, 0, 0, 0, 0]])
    base = ["model.classes=Car,Pedestrian", "model.add_gt_proposals=false"]
    # the paper's 0.6 / 0.5 for every class: the pedestrian's three near misses train as
    # background; the car's 0.53 is neither
    _, pos, neg, best = refine_targets(make_config("tiny", base).model, props, gt)
    assert pos.tolist() == [False] * 4 and neg.tolist() == [True, True, True, False]
    assert best.tolist() == [1, 1, 1, 0]
    # with add_gt_proposals the ground truths join last, each its own positive
    boxes, pos, neg, best = refine_targets(make_config("tiny", ["model.classes=Car,Pedestrian"]).model, props, gt)
    np.testing.assert_array_equal(boxes[-2:], gt)
    assert pos.tolist()[-2:] == [True, True] and best.tolist()[-2:] == [0, 1]


def _pools(counts):
    """pos, neg, labels of boxes given per class (n_pos, n_neg, n_neither), class by class."""
    pos, neg, labels = [], [], []
    for k, (p, n, x) in enumerate(counts):
        pos += [True] * p + [False] * (n + x)
        neg += [False] * p + [True] * n + [False] * x
        labels += [k] * (p + n + x)
    return np.array(pos), np.array(neg), np.array(labels)


def test_the_rpn_batch_is_shared_equally_by_the_classes():
    # the cars' pool is a ninth of the anchors: one draw gives cars a ninth of the negatives
    pos, neg, labels = _pools([(10, 1000, 5), (1, 4000, 0), (0, 4000, 0)])
    p, n = sample_per_class(pos, neg, labels, 256, 0.5, np.random.default_rng(0))
    # by hand: shares 86, 85, 85 (256 = 3 * 85 + 1, the remainder to the first class);
    # positives 10 (<= 43), 1, 0; negatives fill each share: 76, 84, 85
    assert np.bincount(labels[p], minlength=3).tolist() == [10, 1, 0]
    assert np.bincount(labels[n], minlength=3).tolist() == [76, 84, 85]
    assert pos[p].all() and neg[n].all() and len(set(p) | set(n)) == 256
    assert p.tolist() == sorted(p.tolist()) and n.tolist() == sorted(n.tolist())
    # one draw over all anchors: 11 positives, 245 negatives spread by the pools' sizes
    p1, n1 = sample(pos, neg, 256, 0.5, np.random.default_rng(0))
    cars = np.bincount(labels[n1], minlength=3)[0]
    assert len(p1) == 11 and len(n1) == 245 and cars < 76 / 2  # expected 245 / 9 = 27


def test_a_class_without_boxes_to_train_gets_no_share_and_a_short_pool_stays_short():
    # class 1 has only boxes in between (neither positive nor negative): two shares of 15
    pos, neg, labels = _pools([(2, 100, 0), (0, 0, 7), (0, 100, 0)])
    p, n = sample_per_class(pos, neg, labels, 30, 0.5, np.random.default_rng(1))
    assert np.bincount(labels[p], minlength=3).tolist() == [2, 0, 0]
    assert np.bincount(labels[n], minlength=3).tolist() == [13, 0, 15]
    # a class that cannot fill its share leaves it empty (10 + 10 + 4: a smaller batch)
    pos, neg, labels = _pools([(0, 50, 0), (0, 50, 0), (1, 3, 0)])
    p, n = sample_per_class(pos, neg, labels, 30, 0.5, np.random.default_rng(2))
    assert np.bincount(labels[p], minlength=3).tolist() == [0, 0, 1]
    assert np.bincount(labels[n], minlength=3).tolist() == [10, 10, 3]
    # nothing to train at all
    p, n = sample_per_class(np.zeros(4, bool), np.zeros(4, bool), np.zeros(4, int), 30, 0.5, np.random.default_rng(3))
    assert len(p) == 0 and len(n) == 0


def test_one_class_samples_exactly_as_one_draw():
    pos, neg, labels = _pools([(40, 900, 20)])
    a = sample_per_class(pos, neg, labels, 64, 0.25, np.random.default_rng(7))
    b = sample(pos, neg, 64, 0.25, np.random.default_rng(7))
    assert [x.tolist() for x in a] == [x.tolist() for x in b]


def test_the_model_draws_its_rpn_batch_by_its_setting():
    pos, neg, labels = _pools([(10, 1000, 5), (1, 4000, 0), (0, 4000, 0)])

    def draw(*overrides):
        cfg = make_config("tiny", list(overrides)).model
        return [x.tolist() for x in sample_rpn(cfg, pos, neg, labels, np.random.default_rng(5))]

    b = make_config("tiny").model.rpn_batch
    f = make_config("tiny").model.rpn_pos_fraction
    per_class = [x.tolist() for x in sample_per_class(pos, neg, labels, b, f, np.random.default_rng(5))]
    one = [x.tolist() for x in sample(pos, neg, b, f, np.random.default_rng(5))]
    assert per_class != one
    assert draw(THREE) == per_class
    assert draw(THREE, "model.rpn_sample_per_class=false") == one
    assert draw() == one  # a Car-only model draws once, whatever the setting


def test_per_class_rpn_sampling_is_on_and_older_checkpoints_keep_one_draw():
    cfg = make_config("cpu", [THREE])
    assert cfg.model.rpn_sample_per_class is True
    d = cfg.to_dict()
    del d["model"]["rpn_sample_per_class"]
    assert config_from_dict(d).model.rpn_sample_per_class is False
    assert make_config("cpu", [THREE, "model.rpn_sample_per_class=false"]).model.rpn_sample_per_class is False


def test_class_rows_take_each_rows_block():
    x = torch.arange(2 * 3 * 6, dtype=torch.float32).view(2, 18)
    out = class_rows(x, [2, 0], 6)
    assert out.tolist() == [list(range(12, 18)), list(range(18, 24))]
    assert class_rows(x[:, :6], [0, 0], 6) is not None and class_rows(x[:, :6], [0, 0], 6).shape == (2, 6)


def test_detections_use_each_class_score_and_deltas_and_suppress_within_a_class():
    cfg = make_config("tiny", [THREE]).model
    cfg.score_threshold = 0.05
    props = np.array([[0.0, 1.65, 10.0, 1.5, 1.6, 3.9, 0.0], [0.0, 1.65, 10.2, 1.5, 1.6, 3.9, 0.0],
                      [5.0, 1.65, 20.0, 1.7, 0.6, 0.8, 0.0]])
    # proposal 0 and 1 overlap (same place); 0 is a sure car, 1 a likely pedestrian, 2 a cyclist
    logits = torch.log(torch.tensor([[0.05, 0.9, 0.03, 0.02], [0.1, 0.3, 0.6, 0.0 + 1e-6],
                                     [0.1, 0.0 + 1e-6, 0.1, 0.8]]))
    box = torch.zeros(3, 18)
    box[2, 12] = 0.5  # the cyclist block of proposal 2: x += 0.5 * its extent along x
    ori = torch.zeros(3, 6)
    ori[:, 0::2] = 1.0  # cos = 1 for every class: alpha = 0
    boxes, scores, labels = detections(props, logits, box, ori, cfg)
    top = {(int(lab), round(float(s), 2)) for lab, s in zip(labels, scores)}
    assert (0, 0.9) in top and (1, 0.6) in top and (2, 0.8) in top  # different classes never suppress each other
    assert list(scores) == sorted(scores, reverse=True)
    cyc = boxes[(labels == 2) & (np.round(scores, 2) == 0.8)][0]
    # the cyclist's own deltas, scaled by its extent along x (yaw 0: the length, 0.8 m)
    assert cyc[0] == pytest.approx(5.0 + 0.5 * 0.8)
    # the car proposal 1 (score 0.3) lies on car proposal 0 (0.9): suppressed within Car
    assert not any((lab == 0) and abs(s - 0.3) < 1e-3 for lab, s in zip(labels, scores))


def test_best_class_assignment_outputs_each_proposal_once_as_its_most_probable_class():
    """class_assign "every": each of K proposals is a box of each of the C classes (C * K rows);
    "best": only the row of its most probable non-background class, even where background is
    more probable still (the score threshold decides those), with the same box and score."""
    from tlnet.model.postprocess import refined_boxes

    cfg = make_config("tiny", [THREE]).model
    props = np.array([[0.0, 1.65, 10.0, 1.5, 1.6, 3.9, 0.0], [3.0, 1.65, 15.0, 1.7, 0.6, 0.8, 0.0],
                      [-4.0, 1.65, 20.0, 1.7, 0.6, 1.8, 0.0], [6.0, 1.65, 30.0, 1.7, 0.6, 0.8, 0.0]])
    # best non-background class: Car, Pedestrian, Cyclist (behind a likelier background), Pedestrian
    probs = torch.tensor([[0.1, 0.5, 0.3, 0.1], [0.1, 0.2, 0.6, 0.1], [0.7, 0.05, 0.1, 0.15],
                          [0.2, 0.1, 0.4, 0.3]])
    box = torch.linspace(-0.3, 0.3, 4 * 18).view(4, 18)
    ori = torch.zeros(4, 6)
    ori[:, 0::2] = 1.0
    every = refined_boxes(props, torch.log(probs), box, ori, cfg)
    cfg.class_assign = "best"
    best = refined_boxes(props, torch.log(probs), box, ori, cfg)
    assert len(every[0]) == 12 and best[2].tolist() == [0, 1, 1, 2]  # class by class: props 0 | 1, 3 | 2
    np.testing.assert_allclose(best[1], [0.5, 0.6, 0.4, 0.15], rtol=1e-6)
    for row, (k, i) in enumerate([(0, 0), (1, 1), (1, 3), (2, 2)]):  # the same box as "every"'s row
        np.testing.assert_array_equal(best[0][row], every[0][4 * k + i])
    cfg.score_threshold = 0.2  # proposal 2's cyclist (0.15) is dropped, as under "every"
    kept = detections(props, torch.log(probs), box, ori, cfg)
    assert sorted(np.round(kept[1], 2).tolist()) == [0.4, 0.5, 0.6]


def test_the_balanced_loss_averages_positives_and_negatives_apart():
    """Row i's logit is L_i at its own label and 0 at the 3 others, so its cross-entropy is
    log(e^L_i + 3) - L_i. Negatives (0) and positives are averaged apart, then summed."""
    from tlnet.model.losses import balanced_ce

    labels = torch.tensor([0, 0, 1, 1, 1, 3])
    L = torch.tensor([2.0, 0.0, 1.0, 3.0, -1.0, 0.5])
    logits = torch.zeros(6, 4)
    logits[torch.arange(6), labels] = L
    ce = [math.log(math.exp(v) + 3) - v for v in L.tolist()]
    assert balanced_ce(logits, labels).item() == pytest.approx((ce[0] + ce[1]) / 2 + sum(ce[2:]) / 4, rel=1e-6)
    # no positive: the negatives' mean alone
    assert balanced_ce(logits, torch.zeros(6, dtype=torch.long)).item() == pytest.approx(
        sum(math.log(math.exp(logits[i, 0].item()) + sum(math.exp(x) for x in logits[i, 1:].tolist()))
            - logits[i, 0].item() for i in range(6)) / 6, rel=1e-6)


def test_a_three_class_model_trains_and_writes_class_names(scene, tmp_path):
    out = tmp_path / "run"
    res = train(make_config("tiny", [THREE, "train.stage_iters=2,2,3,1"], mode="stereo"), scene, "train", out,
                progress=False)
    assert np.isfinite(list(res["losses"].values())).all()
    saved = json.loads((out / "config.json").read_text())["model"]
    # sizes measured from the labels, in class order
    np.testing.assert_allclose(saved["anchor_size"], [1.5, 1.65, 4.0, 1.76, 0.66, 0.84, 1.74, 0.6, 1.76])
    from tlnet.inference import load_model

    model, cfg = load_model(out / "final.pt", "cpu", ["model.score_threshold=0.0"])
    assert model.refine.cls.out_features == 4 and model.refine.box.out_features == 18
    frame = KittiDataset(scene, "train", stereo=True)[0]
    out_d = model.predict(make_input(frame, cfg.model))
    assert set(np.unique(out_d["labels"])) <= {0, 1, 2} and len(out_d["labels"]) == len(out_d["boxes"])
    objects = predict_frame(model, frame)
    assert set(objects.types) <= {"Car", "Pedestrian", "Cyclist"} and len(set(objects.types)) >= 2
    write_labels(tmp_path / "res" / "000000.txt", objects)
    back = read_labels(tmp_path / "res" / "000000.txt", require_score=True)
    assert back.types == objects.types


def test_the_refinement_learns_the_class_of_each_box(scene):
    """Repeated steps on one frame: the refinement's class scores of the ground-truth boxes
    move to their own classes."""
    cfg = make_config("tiny", [THREE, "model.dropout=0"], mode="stereo")
    torch.manual_seed(0)
    model = TLNet(cfg.model).train()
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)

    def class_probs():
        with torch.no_grad():
            _, feat, _ = model.features(inp)
            cls, _, _ = model.run_head(model.refine, model.roi_features(feat, inp.gt_boxes, inp, "refine"))
        return torch.softmax(cls, 1)[:, 1:]  # (G, 3): Car, Pedestrian, Cyclist

    own = torch.from_numpy(inp.gt_labels)
    assert own.tolist() == [0, 0, 1, 2]
    before = class_probs()
    for it in range(60):
        # the refinement's own terms: what the RPN's sample draws does not steer the result
        loss = sum(v for k, v in model.forward_train(inp, 3, np.random.default_rng(it)).items()
                   if k.startswith("refine"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = class_probs()
    rows = torch.arange(len(own))
    assert after.argmax(1).tolist() == own.tolist(), after  # each box scored highest as its own class
    assert float(after[rows, own].mean()) > float(before[rows, own].mean()) + 0.1


def test_eval_scores_every_class_the_labels_hold(scene, tmp_path, capsys):
    labels = scene / "training" / "label_2"
    res = tmp_path / "res"
    shutil.copytree(labels, res)  # perfect "results" (scores added below)
    for p in res.iterdir():
        o = read_labels(p)
        o.score = np.linspace(0.9, 0.5, len(o))
        write_labels(p, o)
    out = tmp_path / "eval.json"
    assert cli_main(["eval", "--label-dir", str(labels), "--result-dir", str(res), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert set(data) == {"Car", "Pedestrian", "Cyclist", "meta"}
    for cls in ("Car", "Pedestrian", "Cyclist"):
        assert printed.count(f"{cls}  AP|R11") == 1
    # KITTI's thresholds: Car at 0.7 (and the paper's 0.5, 0.3), the others at 0.5 (and 0.25)
    assert set(data["Car"]["3d"]) == {"0.7", "0.5", "0.3"} and set(data["Pedestrian"]["3d"]) == {"0.5", "0.25"}
    assert set(data["Cyclist"]["bbox"]) == {"0.5"}
    # --classes still narrows it
    assert cli_main(["eval", "--label-dir", str(labels), "--result-dir", str(res), "--json", str(out),
                     "--classes", "Car"]) == 0
    assert set(json.loads(out.read_text())) == {"Car", "meta"}
    assert math.isfinite(data["Pedestrian"]["bev"]["0.5"]["R40"]["moderate"])


def test_no_proposals_give_no_detections_of_any_class():
    cfg = make_config("tiny", [THREE]).model
    assert class_rows(torch.zeros(0, 18), np.zeros(0, np.int64), 6).shape == (0, 6)
    boxes, scores, labels = detections(np.zeros((0, 7)), torch.zeros(0, 4), torch.zeros(0, 18), torch.zeros(0, 6), cfg)
    assert boxes.shape == (0, 7) and len(scores) == 0 and len(labels) == 0


def test_a_single_other_class_starts_from_its_kitti_size():
    assert make_config("cpu", ["model.classes=Pedestrian"]).model.anchor_size == KITTI_MEAN_SIZES["Pedestrian"]
    assert make_config("cpu", ["model.classes=Pedestrian", "model.anchor_size=1.7,0.6,0.8"]).model.anchor_size == \
        (1.7, 0.6, 0.8)


def test_box_geometry_by_hand():
    """model.refine_geometry's inputs: log sizes, log(z / 20), log(RoI size / 64 px)."""
    from tlnet.model.heads import box_geometry

    boxes = torch.tensor([[1.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.3],
                          [0.0, 1.6, 0.1, 1.76, 0.6, 1.76, 0.0],  # behind 0.5 m: depth clamped
                          [0.0, 1.6, 40.0, 0.0, 0.6, 0.84, 0.0]], dtype=torch.float64)  # h clamped at 1 cm
    rois = torch.tensor([[0, 10.0, 20.0, 74.0, 84.0],  # 64 x 64 px
                         [0, 100.0, 50.0, 132.0, 178.0],  # 32 x 128
                         [0, 30.0, 30.0, 29.0, 30.0]])  # degenerate: clamped at 1 px
    g = box_geometry(boxes, rois).numpy()
    expected = [[math.log(1.5), math.log(1.6), math.log(3.9), 0.0, 0.0, 0.0],
                [math.log(1.76), math.log(0.6), math.log(1.76), math.log(0.5 / 20), math.log(0.5), math.log(2.0)],
                [math.log(0.01), math.log(0.6), math.log(0.84), math.log(2.0), math.log(1 / 64), math.log(1 / 64)]]
    np.testing.assert_allclose(g, expected, atol=1e-6)
    assert g.dtype == np.float32


def test_the_refinement_reads_the_boxes_geometry_when_asked(scene):
    """With model.refine_geometry the head has 6 more inputs and its scores change with a box's
    size where its crops do not; without it the head is the paper's."""
    from tlnet.model.heads import GEOMETRY_FEATURES

    frame = KittiDataset(scene, "train", stereo=True)[0]
    sizes = {}
    for flag in ("false", "true"):
        cfg = make_config("tiny", [THREE, f"model.refine_geometry={flag}"], mode="stereo").model
        torch.manual_seed(0)
        model = TLNet(cfg).eval()
        sizes[flag] = model.refine.trunk[0].in_features
        inp = make_input(frame, cfg)
        with torch.no_grad():
            _, feat, _ = model.features(inp)
            x, geo = model.refine_features(feat, inp.gt_boxes, inp)
            assert (geo is None) == (flag == "false")
            if geo is None:
                with pytest.raises(ValueError, match="reads 6 geometry inputs per box .*got 0"):
                    TLNet(make_config("tiny", [THREE, "model.refine_geometry=true"], mode="stereo").model
                          ).eval().refine(x)
                continue
            # each column from the box and from its left-view RoI
            left = model.project_rois(inp.gt_boxes, inp)[0].numpy()
            np.testing.assert_allclose(geo.numpy(), np.column_stack([
                np.log(inp.gt_boxes[:, 3:6]), np.log(inp.gt_boxes[:, 2] / 20),
                np.log((left[:, 3] - left[:, 1]) / 64), np.log((left[:, 4] - left[:, 2]) / 64)]), atol=1e-5)
            cls, box, ori = model.run_refine(x, geo)
            longer = geo.clone()
            longer[:, 2] += math.log(2.0)  # the same crops, a box twice as long
            cls2, _, _ = model.run_refine(x, longer)
            # the geometry enters through the first layer's last 6 columns only
            model.refine.trunk[0].weight[:, -GEOMETRY_FEATURES:] = 0
            cls3, _, _ = model.run_refine(x, geo)
            cls4, _, _ = model.run_refine(x, longer)
            with pytest.raises(ValueError, match="got 5"):
                model.run_refine(x, geo[:, :5])
        assert cls.shape == (4, 4) and box.shape == (4, 18) and ori.shape == (4, 6)
        assert (cls2 - cls).abs().max() > 1e-4
        torch.testing.assert_close(cls3, cls4, rtol=0, atol=0)
    assert sizes["true"] == sizes["false"] + GEOMETRY_FEATURES
    # a head without the option refuses geometry rather than dropping it
    with pytest.raises(ValueError, match="reads 0 geometry inputs"):
        TLNet(make_config("tiny", [THREE], mode="stereo").model).refine(x, geo)
    # an older checkpoint (no such key) has the crops-only head
    d = make_config("cpu", [THREE]).to_dict()
    del d["model"]["refine_geometry"]
    assert config_from_dict(d).model.refine_geometry is False


@pytest.mark.parametrize("option", ["model.refine_geometry=true", "model.refine_context=2"])
def test_a_model_with_a_refinement_option_trains_and_detects(scene, tmp_path, option):
    out = tmp_path / "run"
    res = train(make_config("tiny", [THREE, option, "train.stage_iters=1,1,2,1"],
                            mode="stereo"), scene, "train", out, progress=False)
    assert np.isfinite(list(res["losses"].values())).all() and res["losses"]["refine_cls"] > 0
    from tlnet.inference import load_model

    model, cfg = load_model(out / "final.pt", "cpu", ["model.score_threshold=0.0"])
    key = option.split("=")[0].split(".")[1]
    assert getattr(cfg.model, key) == {"refine_geometry": True, "refine_context": 2.0}[key]
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
    d = model.predict(inp)
    assert len(d["boxes"]) and np.isfinite(d["boxes"]).all()
    # the refinement's loss reaches the first layer's weights that read what the option adds:
    # the geometry's 6 inputs (last), or the grown crops (the second half)
    model.train()
    losses = model.forward_train(inp, 3, np.random.default_rng(0))
    sum(v for k, v in losses.items() if k.startswith("refine")).backward()
    grad = model.refine.trunk[0].weight.grad
    added = grad[:, -6:] if key == "refine_geometry" else grad[:, grad.shape[1] // 2:]
    assert added.abs().sum() > 0 and torch.isfinite(grad).all()



def test_grow_rois_by_hand():
    from tlnet.model.detector import grow_rois

    rois = torch.tensor([[0.0, 10.0, 20.0, 30.0, 60.0], [1.0, -4.0, 0.0, 4.0, 2.0]])
    # centre (20, 40), 20 x 40 px -> 40 x 80 px; centre (0, 1), 8 x 2 -> 16 x 4
    torch.testing.assert_close(grow_rois(rois, 2.0), torch.tensor([[0.0, 0.0, 0.0, 40.0, 80.0],
                                                                  [1.0, -8.0, -1.0, 8.0, 3.0]]))
    torch.testing.assert_close(grow_rois(rois, 1.0), rois)
    # any leading shape, e.g. project_rois' (V, N, 5); the batch index is kept
    stacked = torch.stack([rois, rois])
    assert grow_rois(stacked, 3.0).shape == (2, 2, 5)
    torch.testing.assert_close(grow_rois(stacked, 3.0)[..., 0], stacked[..., 0])
    assert rois[0, 1] == 10.0  # the input is not changed


@pytest.mark.parametrize("mode", ["mono", "stereo"])
def test_the_refinement_reads_a_grown_crop_when_asked(scene, mode):
    """With model.refine_context=k the refinement's input is the tight fused crops' channels,
    then the fused crops of the same RoIs grown k times; the RPN's input is unchanged."""
    from tlnet.model.detector import grow_rois

    frame = KittiDataset(scene, "train", stereo=mode == "stereo")[0]
    feats, heads, rpn_in = {}, {}, {}
    for k in (0.0, 2.0):
        cfg = make_config("tiny", [THREE, f"model.refine_context={k}"], mode=mode).model
        torch.manual_seed(0)
        model = TLNet(cfg).eval()
        heads[k] = model.refine.trunk[0].in_features
        inp = make_input(frame, cfg)
        with torch.no_grad():
            _, feat, _ = model.features(inp)
            feats[k], _ = model.refine_features(feat, inp.gt_boxes, inp)
            rpn_map = model.rpn_map(feat)
            rpn_in[k] = model.roi_features(rpn_map, inp.gt_boxes, inp, "rpn")
            if k:
                rpn_tight = model.fuse_crops(*model.roi_crops(rpn_map, inp.gt_boxes, inp, "rpn"), "rpn")
                wide = model.fuse_crops(*model.roi_crops(feat, inp.gt_boxes, inp, "refine",
                                                         grow_rois(model.project_rois(inp.gt_boxes, inp), k)),
                                        "refine")
                cls, box, ori = model.run_refine(feats[k], None)
    c = feats[0.0].shape[1]
    assert feats[2.0].shape == (feats[0.0].shape[0], 2 * c, *feats[0.0].shape[2:])
    torch.testing.assert_close(feats[2.0][:, :c], feats[0.0], rtol=0, atol=0)  # same seed, same weights
    torch.testing.assert_close(feats[2.0][:, c:], wide, rtol=0, atol=0)
    # the grown crop sees something the tight one does not
    assert (feats[2.0][:, c:] - feats[2.0][:, :c]).abs().max() > 1e-4
    # the RPN reads its tight crops only
    assert rpn_in[2.0].shape == rpn_in[0.0].shape
    torch.testing.assert_close(rpn_in[2.0], rpn_tight, rtol=0, atol=0)
    assert heads[2.0] == 2 * heads[0.0]
    assert cls.shape == (feats[0.0].shape[0], 4) and torch.isfinite(cls).all()
    # a head without the option refuses the doubled input rather than reading part of it
    with pytest.raises(RuntimeError, match="shapes cannot be multiplied"):
        TLNet(make_config("tiny", [THREE], mode=mode).model).eval().refine(feats[2.0])


def test_refine_context_is_checked_and_old_checkpoints_have_it_off():
    for bad in ("0.5", "-1"):
        with pytest.raises(TLNetError, match=rf"model.refine_context must be 0 \(off\) or a number >= 1, got {bad}"):
            make_config("tiny", [f"model.refine_context={bad}"])
    assert make_config("tiny", ["model.refine_context=1.5"]).model.refine_context == 1.5
    d = make_config("cpu", [THREE]).to_dict()
    del d["model"]["refine_context"]
    assert config_from_dict(d).model.refine_context == 0.0
