"""Helpers of the benchmark scripts that their figures rest on."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tlnet.data.synth import make_calib
from tlnet.geometry import project_box3d_to_2d, stereo_baseline


def _load(name):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_depth_probe_slides_along_the_left_ray():
    slide = _load("depth_probe").slide
    c = make_calib()
    P2, P3 = c["P2"], c["P3"]
    box = np.array([[3.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.3]])
    for dz in (-4.0, 1.0, 3.0):
        moved = slide(box, P2, dz)
        assert moved[0, 2] == pytest.approx(20.0 + dz)
        assert np.allclose(moved[0, 3:], box[0, 3:])  # size and yaw unchanged

        def uv(b, P):
            p = P @ np.append(b[0, :3], 1.0)
            return p[:2] / p[2]

        # the centre stays on its left pixel; its right pixel moves by the change of f*b/z
        assert np.allclose(uv(moved, P2), uv(box, P2), atol=1e-9)
        f, b = P2[0, 0], stereo_baseline(P2, P3)
        shift = (uv(box, P2)[0] - uv(box, P3)[0]) - (uv(moved, P2)[0] - uv(moved, P3)[0])
        assert shift == pytest.approx(f * b * (1 / 20.0 - 1 / (20.0 + dz)), rel=1e-9)
        # and its 2D box shrinks with depth
        w0 = np.diff(project_box3d_to_2d(box, P2, (1242, 375))[0][0, [0, 2]])
        w1 = np.diff(project_box3d_to_2d(moved, P2, (1242, 375))[0][0, [0, 2]])
        assert (w1 < w0) == (dz > 0)


def test_experiments_class_table_reads_each_class_at_its_kitti_threshold():
    exp = _load("experiments")

    def entry(v):
        return {"R11": {"easy": v, "moderate": v, "hard": v}, "R40": {"easy": v + 1, "moderate": v + 1, "hard": v + 1}}

    res = {"Car": {"3d": {"0.7": entry(10.0), "0.5": entry(30.0)}, "bev": {"0.7": entry(20.0), "0.5": entry(40.0)}},
           "Pedestrian": {"3d": {"0.5": entry(5.0)}, "bev": {"0.5": entry(7.0)}},
           "meta": {"classes": {"Pedestrian": {"ground_truths": {"moderate": 461}}}}}
    lines = exp.class_table({"three": res}).splitlines()
    assert lines[2] == "| three | Car @ 0.7 |  | 10.00 / 11.00 | 20.00 / 21.00 |"
    assert lines[3] == "| three | Car @ 0.5 |  | 30.00 / 31.00 | 40.00 / 41.00 |"
    assert lines[4] == "| three | Pedestrian @ 0.5 | 461 | 5.00 / 6.00 | 7.00 / 8.00 |"
    assert len(lines) == 5  # no Cyclist in this result


def test_stereo_align_benchmark_heading_error_and_disturbance():
    bench = _load("stereo_align")
    # axes: 170 and -10 degrees are the same axis; 90 apart is the largest error
    assert bench.axis_error(np.radians(170), np.radians(-10)) == pytest.approx(0.0, abs=1e-9)
    assert bench.axis_error(np.radians(100), np.radians(10)) == pytest.approx(90.0)
    assert bench.axis_error(np.radians(30), np.radians(-15)) == pytest.approx(45.0)
    boxes = np.tile([1.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.3], (2000, 1))
    noisy = bench.disturb(boxes, 1.0, np.random.default_rng(0))
    assert np.std(noisy[:, 0]) == pytest.approx(0.3, rel=0.1) and np.std(noisy[:, 6]) == pytest.approx(0.2, rel=0.1)
    assert np.std(np.log(noisy[:, 5] / 3.9)) == pytest.approx(0.1, rel=0.1)
    assert np.array_equal(noisy[:, [1, 2]], boxes[:, [1, 2]])  # depth and height untouched


def test_experiments_run_a_derived_rows_source_first():
    exp = _load("experiments")
    assert exp.with_sources([("stereo_align", 0)]) == [("stereo", 0), ("stereo_align", 0)]
    assert exp.with_sources([("stereo_align", 0), ("mono", 0), ("stereo", 0)]) == \
        [("stereo", 0), ("stereo_align", 0), ("mono", 0)]
    assert exp.with_sources([("stereo", 1), ("stereo_align", 1), ("stereo_align", 2)]) == \
        [("stereo", 1), ("stereo_align", 1), ("stereo", 2), ("stereo_align", 2)]
    assert exp.with_sources([("mono", None)]) == [("mono", None)]


def test_error_breakdown_makes_each_field_true_on_its_own():
    # 50 frames, one car each (KITTI's R11 needs some 40 ground truths for its full recall
    # resolution), ten detections per kind of error, best-scored first: turned 90 degrees,
    # 1.5 m off sideways, 1.2 m too far (along its width), 1.5 m too high, three times as long; each
    # alone fails 3D IoU 0.5, and each stays within the 2 m that match a detection to its car
    import copy

    from tlnet.data.kitti import Objects
    from tlnet.evaluation import evaluate

    eb = _load("error_breakdown")
    P2 = make_calib()["P2"]
    errors = {"yaw": (6, np.pi / 2), "x": (0, 1.5), "z": (2, 1.2), "y": (1, -1.5), "size": (5, 7.8)}
    kinds = list(errors)
    gts, dets = [], []
    for k in range(50):
        box = np.array([[-2.0 + 0.08 * k, 1.6, 10.0 + 0.4 * k, 1.5, 1.6, 3.9, 0.2]])
        b2d = project_box3d_to_2d(box, P2)[0]
        one = dict(types=["Car"], truncated=np.zeros(1), occluded=np.zeros(1, np.int64), alpha=np.zeros(1), box2d=b2d)
        gts.append(Objects(boxes=box, **one))
        det = box.copy()
        col, delta = errors[kinds[k // 10]]
        det[0, col] += delta
        dets.append(Objects(boxes=det, score=np.array([0.9 - 0.01 * k]), **one))
    ap = eb.breakdown(gts, dets, "3d", "0.5")

    def made_true(*names):  # the frames of those errors given their cars, the others left wrong
        out = [copy.deepcopy(d) for d in dets]
        for k in range(50):
            if kinds[k // 10] in names:
                out[k].boxes = gts[k].boxes.copy()
        return evaluate(gts, out)["Car"]["3d"]["0.5"]["R11"]["moderate"]

    expected = {"as predicted": made_true(), "true yaw": made_true("yaw"), "true size": made_true("size"),
                "true depth": made_true("z"), "true lateral (x)": made_true("x"), "true height (y)": made_true("y"),
                "true yaw + size": made_true("yaw", "size"), "true yaw + depth": made_true("yaw", "z"),
                "true yaw + depth + size": made_true("yaw", "z", "size"),
                "true box (score and recall only)": made_true(*kinds)}
    assert ap == pytest.approx(expected)
    assert ap["as predicted"] == 0.0
    # KITTI's protocol: n true detections give n score thresholds, which fill its recall
    # samples 0/40 .. (n-1)/40. The ten turned cars, scored best, are found at precision 1:
    # recall 0.2, 3 of the 11 R11 points (0, 0.1, 0.2); the ten too-long ones, scored last,
    # at precision 10/50 at most; all 50 found: 11 of 11
    assert ap["true yaw"] == pytest.approx(100 * 3 / 11)
    assert ap["true size"] == pytest.approx(100 * 0.2 * 3 / 11)
    assert ap["true box (score and recall only)"] == pytest.approx(100.0)
    assert len(set(round(v, 6) for v in ap.values())) >= 7  # the variants really differ
    assert dets[0].boxes[0, 6] == pytest.approx(0.2 + np.pi / 2)  # the detections given are left as they were



def test_error_breakdown_of_another_class_leaves_the_cars_alone():
    # 50 frames, a car and a pedestrian each; the pedestrian's detection is 0.5 m too far
    # (BEV IoU (0.66 - 0.5) / (0.66 + 0.5) = 0.14 < 0.5), the car's is turned 90 degrees.
    # With --class Pedestrian only the pedestrians' depth is made true: their AP goes from 0
    # to that of perfect boxes, the cars keep their (wrong) yaw. A detection 1.5 m away is
    # matched only with a radius above 1.5 m (the small classes' default is 1 m)
    from tlnet.data.kitti import Objects
    from tlnet.evaluation import evaluate

    eb = _load("error_breakdown")
    P2 = make_calib()["P2"]
    gts, dets, far = [], [], []
    for k in range(50):
        boxes = np.array([[-4.0, 1.6, 12.0 + 0.5 * k, 1.5, 1.6, 3.9, 0.0],
                          [3.0, 1.6, 10.0 + 0.4 * k, 1.76, 0.66, 0.84, 0.0]])
        one = dict(types=["Car", "Pedestrian"], truncated=np.zeros(2), occluded=np.zeros(2, np.int64),
                   alpha=np.zeros(2), box2d=project_box3d_to_2d(boxes, P2)[0])
        gts.append(Objects(boxes=boxes, **one))
        det = boxes.copy()
        det[0, 6] += np.pi / 2
        det[1, 2] += 0.5
        dets.append(Objects(boxes=det, score=np.array([0.9, 0.9 - 0.01 * k]), **one))
        moved = boxes.copy()
        moved[1, 2] += 1.5
        far.append(Objects(boxes=moved, score=np.array([0.9, 0.9 - 0.01 * k]), **one))
    ap = eb.breakdown(gts, dets, "bev", "0.5", cls="Pedestrian")
    truths = [Objects(boxes=g.boxes.copy(), score=d.score, types=g.types, truncated=g.truncated,
                      occluded=g.occluded, alpha=g.alpha, box2d=g.box2d) for g, d in zip(gts, dets)]
    perfect = evaluate(gts, truths, ("Pedestrian",))
    assert ap["as predicted"] == 0.0
    assert ap["true depth"] == pytest.approx(perfect["Pedestrian"]["bev"]["0.5"]["R11"]["moderate"]) and ap["true depth"] > 90
    assert ap["true yaw"] == 0.0  # the pedestrians' yaw was right already
    fixed = eb.with_truth(gts, dets, ("yaw", "z"), "Pedestrian", 1.0)
    for f, d, g in zip(fixed, dets, gts):
        np.testing.assert_array_equal(f.boxes[0], d.boxes[0])  # the car: as detected
        np.testing.assert_array_equal(f.boxes[1], g.boxes[1])
    assert eb.default_radius("Pedestrian") == 1.0 and eb.default_radius("Car") == 2.0
    assert eb.breakdown(gts, far, "bev", "0.5", cls="Pedestrian")["true depth"] == 0.0
    assert eb.breakdown(gts, far, "bev", "0.5", cls="Pedestrian", radius=1.6)["true depth"] > 90

def test_refinement_mix_counts_the_truths_and_their_copies(scene):
    # two cars; every truth matches itself (IoU 1). Copies not moved (shift 0) differ in size
    # by at most 10 % on each axis: axis-aligned BEV IoU >= 0.9^2 = 0.81 (smaller) or
    # 1 / 1.1^2 = 0.83 (larger), above refine_pos_iou 0.6, so each is a positive: 1 + 3 a car
    import torch

    from tlnet.config import make_config
    from tlnet.data.dataset import KittiDataset
    from tlnet.model.detector import TLNet, make_input

    mix = _load("rpn_sample_mix")
    for copies, per_car in ((0, 1), (3, 4)):
        cfg = make_config("tiny", [f"model.refine_gt_copies={copies}", "model.refine_gt_shift=0",
                                   "model.refine_pos_iou=0.6", "model.refine_neg_iou=0.5"])
        torch.manual_seed(0)
        model = TLNet(cfg.model).eval()
        inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg.model)
        with torch.no_grad():
            _, feat, obj = model.features([inp])
            anchors, labels = model.select_anchors(torch.softmax(obj[0], 0)[1].numpy(), inp, with_classes=True)
            counts = mix.refine_counts(model, inp, anchors, labels, feat, np.random.default_rng(0))
            props = model.training_proposals(anchors, labels, model.project_rois(anchors, inp), model.rpn_map(feat), inp)
        objects, from_rpn, truths, batch_pos, near_miss, centred, batch_neg = counts[0]
        assert objects == 2 and truths == 2 * per_car
        assert batch_pos == min(from_rpn + truths, cfg.model.refine_batch * cfg.model.refine_pos_fraction)
        assert 0 < batch_neg <= cfg.model.refine_batch - batch_pos
        assert 0 <= near_miss <= from_rpn + truths + len(anchors)
        # centred negatives: the negatives (the copies, unshifted, are all positives) whose
        # BEV centre is within 0.3 m of either car
        boxes, _, neg, _ = model.match_refine(props, inp.gt_boxes, np.random.default_rng(0), inp.gt_labels)
        d = np.hypot(boxes[:, None, 0] - inp.gt_boxes[None, :, 0], boxes[:, None, 2] - inp.gt_boxes[None, :, 2])
        assert centred == (neg & (d.min(axis=1) <= 0.3)).sum()


def test_top_detections_tells_what_each_detection_lies_on():
    # one frame: a pedestrian at (3, 10) and a car at (-4, 12); pedestrian detections, best
    # first: on the pedestrian, on it again, 1 m from the car, 20 m from everything. A car
    # detection is not counted. The lower-scored one is the duplicate, whatever the order
    from tlnet.data.kitti import Objects

    eb = _load("error_breakdown")
    n = dict(truncated=np.zeros(2), occluded=np.zeros(2, np.int64), alpha=np.zeros(2), box2d=np.zeros((2, 4)))
    gt = Objects(types=["Pedestrian", "Car"], boxes=np.array([[3.0, 1.6, 10.0, 1.76, 0.66, 0.84, 0.0],
                                                             [-4.0, 1.6, 12.0, 1.5, 1.6, 3.9, 0.0]]), **n)
    boxes = np.array([[3.1, 1.6, 10.2, 1.7, 0.6, 0.8, 0.0], [-4.0, 1.6, 13.0, 1.7, 0.6, 0.8, 0.0],
                      [3.0, 1.6, 10.5, 1.7, 0.6, 0.8, 0.0], [20.0, 1.6, 30.0, 1.7, 0.6, 0.8, 0.0],
                      [-4.0, 1.6, 12.0, 1.5, 1.6, 3.9, 0.0]])
    m = dict(truncated=np.zeros(5), occluded=np.zeros(5, np.int64), alpha=np.zeros(5), box2d=np.zeros((5, 4)))
    det = Objects(types=["Pedestrian"] * 4 + ["Car"], boxes=boxes, score=np.array([0.9, 0.7, 0.8, 0.6, 0.95]), **m)
    out = eb.top_detections([gt], [det], "Pedestrian", 1.0, tops=(2, 3, 10))
    assert out == {2: {"object": 1, "duplicate": 1}, 3: {"object": 1, "duplicate": 1, "near Car": 1},
                   4: {"object": 1, "duplicate": 1, "near Car": 1, "nothing": 1}}


def test_post_align_applies_the_detector_s_nms_and_vote_by_hand():
    from tlnet.data.kitti import Objects
    from tlnet.inference import to_objects

    post_align = _load("post_align").post_align
    P2 = make_calib()["P2"]
    # two cars 0.4 m apart in depth (BEV IoU 0.814, yaw pi/2: the length along z), scores 0.2
    # and 0.6, and a pedestrian on the better car's spot
    boxes = np.array([[0.0, 1.6, 20.4, 1.7, 1.6, 3.9, np.pi / 2], [0.0, 1.6, 20.0, 1.5, 1.6, 3.9, np.pi / 2],
                      [0.0, 1.7, 20.0, 1.7, 0.6, 0.8, 0.0]])
    det = to_objects(boxes, np.array([0.2, 0.6, 0.9]), P2, (1242, 375), ["Car", "Car", "Pedestrian"])
    det.box2d[:] = np.arange(12.0).reshape(3, 4)  # as written: kept as they are without a vote
    every = post_align(det, P2, (1242, 375), 1.0, 0.0)
    assert every.types == ["Pedestrian", "Car", "Car"] and np.array_equal(every.box2d, det.box2d[[2, 1, 0]])
    nms = post_align(det, P2, (1242, 375), 0.5, 0.0)
    assert nms.types == ["Pedestrian", "Car"] and np.array_equal(nms.boxes, boxes[[2, 1]])
    voted = post_align(det, P2, (1242, 375), 0.5, 0.8)
    # z = (0.6 * 20 + 0.2 * 20.4) / 0.8 = 20.1, h = 1.55; the pedestrian votes alone
    np.testing.assert_allclose(voted.boxes[1], [0.0, 1.6, 20.1, 1.55, 1.6, 3.9, np.pi / 2])
    np.testing.assert_allclose(voted.boxes[0], boxes[2])
    np.testing.assert_allclose(voted.box2d, project_box3d_to_2d(voted.boxes, P2, (1242, 375))[0])
    assert list(voted.score) == [0.9, 0.6]
    assert len(post_align(Objects(score=np.zeros(0)), P2, (1242, 375), 0.5, 0.8)) == 0


def test_class_probe_table_by_hand():
    cp = _load("class_probe")
    assert cp.band_names([20.0, 35.0]) == ["0-20 m", "20-35 m", "35+ m"]
    # two cyclists near (one called a cyclist, one a pedestrian), one far, called background
    rows = {("Cyclist", 0): np.array([[0.1, 0.1, 0.2, 0.6], [0.1, 0.1, 0.5, 0.3]]),
            ("Cyclist", 2): np.array([[0.7, 0.1, 0.1, 0.1]])}
    lines = cp.table(rows, ["Car", "Pedestrian", "Cyclist"], [20.0, 35.0])
    assert lines[0] == "| true class, depth | boxes | p(bg) | p(Car) | p(Pedestrian) | p(Cyclist) | argmax right |"
    assert lines[2] == "| Cyclist, 0-20 m | 2 | 0.10 | 0.10 | 0.35 | 0.45 | 50 % |"
    assert lines[3] == "| Cyclist, 35+ m | 1 | 0.70 | 0.10 | 0.10 | 0.10 | 0 % |"
    # all bands: the three boxes' mean, one of three right; no Car row without cars
    assert lines[4] == "| Cyclist, all | 3 | 0.30 | 0.10 | 0.27 | 0.33 | 33 % |"
    assert len(lines) == 5


def test_class_probe_reads_each_true_box_once(scene):
    # the two-car scene: one softmax row per labelled car, each a distribution
    import torch

    from tlnet.config import make_config
    from tlnet.data.dataset import KittiDataset
    from tlnet.evaluation.kitti import objects_in_difficulty
    from tlnet.model.detector import TLNet

    cp = _load("class_probe")
    cfg = make_config("tiny", ["model.refine_geometry=true", "model.refine_context=2"])
    torch.manual_seed(0)
    model = TLNet(cfg.model).eval()
    ds = KittiDataset(scene, "train", stereo=True)
    rows = cp.probe(model, cfg, ds, 1, [20.0, 35.0])
    cars = ds[0].labels.of_type("Car")
    want = objects_in_difficulty(cars, "moderate").sum()
    assert want > 0 and sum(len(v) for v in rows.values()) == want
    for (c, band), p in rows.items():
        assert c == "Car" and p.shape[1] == 2 and np.allclose(p.sum(1), 1.0, atol=1e-5)
        z = cars.boxes[objects_in_difficulty(cars, "moderate"), 2]
        assert (np.searchsorted([20.0, 35.0], z, side="right") == band).sum() == len(p)
