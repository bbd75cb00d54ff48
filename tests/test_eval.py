"""KITTI evaluator: hand-computed scenes, the protocol's quirks, files and the CLI.

Most scenes use one score for every detection, so that all 41 thresholds see the
same detections and the AP is a single precision value computable by hand.
"""

import json
import math

import numpy as np
import pytest

from tlnet.cli import main
from tlnet.data.kitti import Objects, format_label_line
from tlnet.errors import TLNetError
from tlnet.evaluation import evaluate, evaluate_folders, evaluate_with_curves, format_table, score_thresholds, threshold_key
from tlnet.geometry import gravity_center, iou_2d, iou_3d, iou_bev

DIFFS = ("easy", "moderate", "hard")


# ----------------------------------------------------------------------------- scene builders


def objs(types, boxes, box2d, score=None, occluded=None, truncated=None, alpha=None):
    n = len(types)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(n, 7)
    return Objects(types=list(types),
                   truncated=np.zeros(n) if truncated is None else np.asarray(truncated, dtype=np.float64),
                   occluded=np.zeros(n, dtype=np.int64) if occluded is None else np.asarray(occluded, dtype=np.int64),
                   alpha=boxes[:, 6].copy() if alpha is None else np.asarray(alpha, dtype=np.float64),
                   box2d=np.asarray(box2d, dtype=np.float64).reshape(n, 4), boxes=boxes,
                   score=None if score is None else np.broadcast_to(np.asarray(score, dtype=np.float64), (n,)).copy())


def car_box(i):
    """Well separated cars: 3D box i and a 60 px tall 2D box i."""
    x = -12.0 + 6.0 * (i % 5)
    z = 15.0 + 10.0 * (i // 5)
    return [x, 1.6, z, 1.5, 1.6, 3.9, 0.3 * (i % 7) - 1.0], [10.0 + 100.0 * i, 100.0, 70.0 + 100.0 * i, 160.0]


def frames(n_cars, per_frame=5, typ="Car"):
    """Ground truth: n_cars easy cars spread over frames of up to per_frame cars."""
    out = []
    for start in range(0, n_cars, per_frame):
        idx = range(start, min(start + per_frame, n_cars))
        b3, b2 = zip(*(car_box(i % per_frame) for i in idx))
        out.append(objs([typ] * len(b3), b3, b2))
    return out


def perfect(gt, score=0.9, types=("Car",)):
    """Detections equal to the ground truth of the given types."""
    dets = []
    for g in gt:
        keep = np.array([t in types for t in g.types], dtype=bool)
        s = g.select(keep)
        dets.append(objs(["Car"] * len(s), s.boxes, s.box2d, score=score, alpha=s.alpha))
    return dets


def add(o: Objects, other: Objects) -> Objects:
    score = None
    if o.score is not None or other.score is not None:
        score = np.concatenate([o.score if o.score is not None else np.zeros(0),
                                other.score if other.score is not None else np.zeros(0)])
    return Objects(types=o.types + other.types, truncated=np.r_[o.truncated, other.truncated],
                   occluded=np.r_[o.occluded, other.occluded], alpha=np.r_[o.alpha, other.alpha],
                   box2d=np.r_[o.box2d, other.box2d].reshape(-1, 4), boxes=np.r_[o.boxes, other.boxes].reshape(-1, 7),
                   score=score)


def aps(result, cls="Car"):
    """Flat {(metric, key, rule, difficulty): ap}."""
    return {(m, k, r, d): v for m, per in result[cls].items() for k, rr in per.items()
            for r, dd in rr.items() for d, v in dd.items()}


FAR_FP_3D = [40.0, 1.6, 60.0, 1.5, 1.6, 3.9, 0.0]   # overlaps no GT in 3D
FAR_FP_2D = [2000.0, 300.0, 2060.0, 360.0]          # overlaps no GT in 2D


# ----------------------------------------------------------------------------- thresholds / keys


def test_threshold_key_keeps_needed_digits():
    assert [threshold_key(v) for v in (0.7, 2, 0.25, 0.5, 1.0)] == ["0.7", "2.0", "0.25", "0.5", "1.0"]


def test_score_thresholds_sample_recall_by_fortieths():
    # 80 GT, 80 distinct TP scores: every second score is kept, 41 in all, recall ~ k/40
    s = np.linspace(1.0, 0.01, 80)
    t = score_thresholds(s, 80)
    assert len(t) == 41
    assert t[0] == s[0] and t[-1] == s[-1]
    # n <= 40: every TP score is kept (the source of the small-n quirk)
    assert len(score_thresholds(s[:10], 10)) == 10
    assert len(score_thresholds([], 10)) == 0


# ----------------------------------------------------------------------------- perfect and small n


def test_perfect_predictions_give_100_everywhere():
    gt = frames(45)
    res = evaluate(gt, perfect(gt), classes=("Car",))
    vals = aps(res)
    assert {m for m, *_ in vals} == {"bbox", "aos", "bev", "3d", "loc"}
    assert set(res["Car"]["3d"]) == {"0.7", "0.5", "0.3"} and set(res["Car"]["loc"]) == {"2.0", "1.0", "0.5"}
    assert all(v == pytest.approx(100.0, abs=1e-9) for v in vals.values()), vals
    assert res["meta"]["classes"]["Car"]["ground_truths"] == {"easy": 45, "moderate": 45, "hard": 45}


@pytest.mark.parametrize("n, r11, r40", [(10, 27.27, 22.50), (34, 81.82, 82.50), (39, 90.91, 95.00),
                                         (40, 90.91, 97.50), (41, 100.0, 100.0)])
def test_small_n_quirk(n, r11, r40):
    gt = frames(n)
    res = evaluate(gt, perfect(gt))
    for m in ("bbox", "bev", "3d", "loc"):
        for key, rr in res["Car"][m].items():
            for d in DIFFS:
                assert rr["R11"][d] == pytest.approx(r11, abs=0.005)
                assert rr["R40"][d] == pytest.approx(r40, abs=0.005)
    if n <= 40:
        assert res["Car"]["3d"]["0.7"]["R40"]["easy"] == pytest.approx(100.0 * (n - 1) / 40)
        assert res["Car"]["3d"]["0.7"]["R11"]["easy"] == pytest.approx(100.0 * ((n - 1) // 4 + 1) / 11)


def test_distinct_scores_perfect_is_still_100():
    gt = frames(60)
    dets = perfect(gt)
    s = iter(np.linspace(0.99, 0.01, 60))
    for d in dets:
        d.score = np.array([next(s) for _ in range(len(d))])
    assert all(v == pytest.approx(100.0) for v in aps(evaluate(gt, dets)).values())


# ----------------------------------------------------------------------------- classes, DontCare, min height


def test_van_is_ignored_for_car_and_truck_detection_is_a_false_positive():
    n = 45
    gt = frames(n)
    van3, van2 = [0.0, 1.6, 8.0, 2.0, 1.9, 5.0, 0.0], [900.0, 50.0, 990.0, 200.0]
    tr3, tr2 = [14.0, 1.6, 8.0, 3.0, 2.5, 8.0, 0.0], [1000.0, 50.0, 1100.0, 200.0]
    gt[0] = add(gt[0], objs(["Van", "Van"], [van3, [-14.0, 1.6, 8.0, 2.0, 1.9, 5.0, 0.0]],
                            [van2, [1200.0, 50.0, 1290.0, 200.0]]))
    gt[1] = add(gt[1], objs(["Truck"], [tr3], [tr2]))
    dets = perfect(gt)
    # a Car detection on the first Van (higher score than every TP): neither TP nor FP;
    # the second Van is never detected: not a FN
    dets[0] = add(dets[0], objs(["Car"], [van3], [van2], score=0.95))
    res = evaluate(gt, dets)
    assert all(v == pytest.approx(100.0) for v in aps(res).values())
    # a Car detection on the Truck is a FP in every metric: precision n / (n + 1) at every threshold
    dets[1] = add(dets[1], objs(["Car"], [tr3], [tr2], score=0.95))
    res = evaluate(gt, dets)
    assert all(v == pytest.approx(100.0 * n / (n + 1)) for v in aps(res).values())


def test_other_class_detections_are_not_evaluated():
    gt = frames(45)
    dets = perfect(gt)
    dets[0] = add(dets[0], objs(["Pedestrian", "Van"], [FAR_FP_3D, FAR_FP_3D], [FAR_FP_2D, FAR_FP_2D], score=0.99))
    assert all(v == pytest.approx(100.0) for v in aps(evaluate(gt, dets)).values())


def test_dontcare_forgives_2d_false_positives_only():
    n = 45
    gt = frames(n)
    gt[0] = add(gt[0], objs(["DontCare"], [[-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0]],
                            [[1500.0, 100.0, 1700.0, 200.0]]))
    dets = perfect(gt, types=("Car",))
    # FP inside the DontCare region in the image (intersection / own area = 1 > 0.7), nowhere in 3D
    dets[0] = add(dets[0], objs(["Car"], [FAR_FP_3D], [[1520.0, 110.0, 1600.0, 180.0]], score=0.95))
    vals = aps(evaluate(gt, dets))
    for (m, *_), v in vals.items():
        expected = 100.0 if m in ("bbox", "aos") else 100.0 * n / (n + 1)
        assert v == pytest.approx(expected), (m, v)
    # mostly outside the region (overlap / own area = 0.5 < 0.7): a 2D FP again
    dets[0].box2d[-1] = [1600.0, 110.0, 1800.0, 180.0]
    assert aps(evaluate(gt, dets))[("bbox", "0.7", "R40", "easy")] == pytest.approx(100.0 * n / (n + 1))


def test_detections_below_min_height_are_ignored():
    n = 45
    gt = frames(n)
    dets = perfect(gt)
    # 20 px tall: below 25 and 40, ignored at every level, in every metric
    dets[0] = add(dets[0], objs(["Car"], [FAR_FP_3D], [[2000.0, 300.0, 2060.0, 320.0]], score=0.95))
    assert all(v == pytest.approx(100.0) for v in aps(evaluate(gt, dets)).values())
    # 30 px tall: ignored for easy (< 40), a FP for moderate and hard (>= 25)
    dets[0].box2d[-1] = [2000.0, 300.0, 2060.0, 330.0]
    vals = aps(evaluate(gt, dets))
    for (m, k, r, d), v in vals.items():
        assert v == pytest.approx(100.0 if d == "easy" else 100.0 * n / (n + 1)), (m, k, r, d)


def test_small_detection_on_a_gt_is_neither_tp_nor_fp():
    # the only detection of one GT is 35 px tall: too small for easy, valid for moderate
    gt = frames(50)
    dets = perfect(gt)
    dets[0].box2d[0, 3] = dets[0].box2d[0, 1] + 35.0  # 2D IoU 35/60 > 0.5
    res, cur = evaluate_with_curves(gt, dets, iou_2d=[0.5])
    assert res["Car"]["bbox"]["0.5"]["R40"]["moderate"] == pytest.approx(100.0)
    # easy: the GT still counts in n_gt (49 TP of 50: R40 = 39/40), but it is no FN and
    # the small detection no FP: precision 1 throughout
    easy = cur["Car"]["bbox"]["0.5"]["easy"]
    assert res["Car"]["bbox"]["0.5"]["R40"]["easy"] == pytest.approx(97.5)
    assert np.nanmax(easy["fn"]) == 0 and np.nanmax(easy["fp"]) == 0
    dets[0] = dets[0].select(np.arange(1, len(dets[0])))  # the detection missing instead: a FN
    _, cur = evaluate_with_curves(gt, dets, iou_2d=[0.5])
    assert np.nanmin(cur["Car"]["bbox"]["0.5"]["easy"]["fn"]) == 1


def test_small_detection_of_another_class_absorbs_a_match_as_in_the_devkit():
    # the devkit (C++ and python port) tests the height before the class: a too-small
    # detection of ANY type is "ignored", not "unused", so it can absorb a GT
    gt = frames(50)
    dets = perfect(gt)
    dets[0].types[0] = "Pedestrian"
    dets[0].box2d[0, 3] = dets[0].box2d[0, 1] + 20.0
    _, cur = evaluate_with_curves(gt, dets)
    for d in DIFFS:
        c = cur["Car"]["3d"]["0.7"][d]
        assert np.nanmax(c["fn"]) == 0 and np.nanmax(c["fp"]) == 0 and np.nanmax(c["tp"]) == 49


def test_difficulty_filters_height_occlusion_truncation():
    base = frames(45)
    # extra cars: (2D height, occlusion, truncation) -> levels it is valid for
    extra = [((60, 0, 0.0), "emh"), ((40, 0, 0.0), "mh"), ((41, 0, 0.0), "emh"), ((30, 0, 0.0), "mh"),
             ((25, 0, 0.0), ""), ((26, 0, 0.0), "mh"), ((60, 1, 0.0), "mh"), ((60, 2, 0.0), "h"),
             ((60, 3, 0.0), ""), ((60, 0, 0.15), "emh"), ((60, 0, 0.16), "mh"), ((60, 0, 0.30), "mh"),
             ((60, 0, 0.31), "h"), ((60, 0, 0.50), "h"), ((60, 0, 0.51), "")]
    gt = []
    for i, ((h, occ, tr), _) in enumerate(extra):
        b3, b2 = car_box(0)
        b2 = [b2[0], 100.0, b2[2], 100.0 + h]
        gt.append(objs(["Car"], [b3], [b2], occluded=[occ], truncated=[tr]))
    res = evaluate(base + gt, perfect(base) + [Objects() for _ in gt])
    counts = res["meta"]["classes"]["Car"]["ground_truths"]
    expect = {d: 45 + sum(d[0] in lv for _, lv in extra) for d in DIFFS}
    assert counts == expect
    # detecting them all perfectly: 100 at every level (ignored GT absorb their detections)
    res = evaluate(base + gt, perfect(base) + perfect(gt))
    assert all(v == pytest.approx(100.0) for v in aps(res).values())
    # the public rule (used by the synthetic generator and benchmarks) agrees case by case
    from tlnet.evaluation import in_difficulty

    h, occ, tr = (np.array(v) for v in zip(*[c for c, _ in extra]))
    for k, d in enumerate(DIFFS):
        want = np.array([d[0] in lv for _, lv in extra])
        np.testing.assert_array_equal(in_difficulty(h, occ, tr, k), want)
        np.testing.assert_array_equal(in_difficulty(h, occ, tr, d), want)


# ----------------------------------------------------------------------------- AOS and AP_LOC


def test_aos_halved_by_flipped_headings_while_bev_3d_stay():
    gt = frames(80)
    dets = perfect(gt)
    k = 0
    for d in dets:
        for j in range(len(d)):
            if k % 2:
                d.boxes[j, 6] = d.boxes[j, 6] + math.pi
                d.alpha[j] = d.alpha[j] + math.pi
            k += 1
    res = evaluate(gt, dets)
    for d in DIFFS:
        for r in ("R11", "R40"):
            assert res["Car"]["aos"]["0.7"][r][d] == pytest.approx(50.0)
            assert res["Car"]["bbox"]["0.7"][r][d] == pytest.approx(100.0)
            for m in ("bev", "3d", "loc"):
                assert all(v[r][d] == pytest.approx(100.0) for v in res["Car"][m].values())


def test_aos_skipped_when_alpha_unknown():
    gt = frames(45)
    dets = perfect(gt)
    dets[0].alpha[0] = -10.0
    res = evaluate(gt, dets)
    assert "aos" not in res["Car"] and res["meta"]["aos"].startswith("skipped")


@pytest.mark.parametrize("shift, matched", [(0.3, {"2.0", "1.0", "0.5"}), (0.8, {"2.0", "1.0"}),
                                            (1.5, {"2.0"}), (1.0, {"2.0"}), (2.5, set())])
def test_ap_loc_at_each_distance_on_shifted_predictions(shift, matched):
    gt = frames(45)
    dets = perfect(gt)
    for d in dets:
        d.boxes[:, 2] += shift  # along the depth; shift 1.0 exactly: d < tau is strict
    res = evaluate(gt, dets)
    for key, rr in res["Car"]["loc"].items():
        for r in ("R11", "R40"):
            for d in DIFFS:
                assert rr[r][d] == pytest.approx(100.0 if key in matched else 0.0), (key, r, d)


def test_ap_loc_uses_the_box_centre_not_the_bottom():
    gt = frames(45)
    dets = perfect(gt)
    for d in dets:
        d.boxes[:, 3] += 1.2  # same bottom, 1.2 m taller: centres 0.6 m apart
    res = evaluate(gt, dets)
    assert res["Car"]["loc"]["1.0"]["R40"]["moderate"] == pytest.approx(100.0)
    assert res["Car"]["loc"]["0.5"]["R40"]["moderate"] == pytest.approx(0.0)


def test_threshold_overrides_and_keys():
    gt = frames(45)
    res = evaluate(gt, perfect(gt), iou_bev=[0.25], iou_3d={"Car": [0.6, 0.1]}, loc_dist=[3])
    assert set(res["Car"]["bev"]) == {"0.25"} and set(res["Car"]["3d"]) == {"0.6", "0.1"}
    assert set(res["Car"]["loc"]) == {"3.0"}
    with pytest.raises(TLNetError):
        evaluate(gt, perfect(gt), iou_3d=[1.5])
    with pytest.raises(TLNetError):
        evaluate(gt, perfect(gt), classes=("Truck",))


def test_pedestrian_defaults_and_person_sitting_ignored():
    gt = frames(45, typ="Pedestrian")
    gt[0] = add(gt[0], objs(["Person_sitting"], [[0.0, 1.6, 8.0, 1.2, 0.6, 0.8, 0.0]], [[900.0, 50.0, 950.0, 150.0]]))
    dets = perfect(gt, types=("Pedestrian", "Person_sitting"))
    for d in dets:
        d.types = ["Pedestrian"] * len(d)
    res = evaluate(gt, dets, classes=("pedestrian",))
    assert set(res) == {"Pedestrian", "meta"}
    assert set(res["Pedestrian"]["3d"]) == {"0.5", "0.25"} and set(res["Pedestrian"]["bbox"]) == {"0.5"}
    assert all(v == pytest.approx(100.0) for v in aps(res, "Pedestrian").values())


# ----------------------------------------------------------------------------- oracle cross-check


def _oracle(gts, dets, metric, thr, level):
    """The devkit's per-frame loops, transcribed literally (slow): interpolated precision (41,)."""
    minh, maxo, maxt = (40, 25, 25)[level], (0, 1, 2)[level], (0.15, 0.3, 0.5)[level]

    def clean(gt, det):
        ig, idt = [], []
        for i, t in enumerate(gt.types):
            vc = 1 if t == "Car" else (0 if t == "Van" else -1)
            bad = gt.occluded[i] > maxo or gt.truncated[i] > maxt or gt.box2d[i, 3] - gt.box2d[i, 1] <= minh
            ig.append(0 if vc == 1 and not bad else (1 if vc == 0 or vc == 1 else -1))
        for j, t in enumerate(det.types):
            idt.append(1 if abs(det.box2d[j, 3] - det.box2d[j, 1]) < minh else (0 if t == "Car" else -1))
        return ig, idt

    def overlaps(gt, det):
        if metric == "bbox":
            return iou_2d(det.box2d, gt.box2d)
        if metric == "3d":
            return iou_3d(det.boxes, gt.boxes)
        if metric == "bev":
            return iou_bev(det.boxes, gt.boxes)
        return np.linalg.norm(gravity_center(det.boxes)[:, None] - gravity_center(gt.boxes)[None], axis=2)

    ok = (lambda o: o < thr) if metric == "loc" else (lambda o: o > thr)
    qual = (lambda o: -o) if metric == "loc" else (lambda o: o)

    def stats(gt, det, ig, idt, ov, fp_mode, t):
        assigned = [False] * len(det)
        tp = fp = 0
        v = []
        for i in range(len(gt)):
            if ig[i] == -1:
                continue
            best, val, maxq, small = -1, None, -np.inf, False
            for j in range(len(det)):
                if idt[j] == -1 or assigned[j] or (fp_mode and det.score[j] < t) or not ok(ov[j, i]):
                    continue
                if not fp_mode:
                    if val is None or det.score[j] > val:
                        best, val = j, det.score[j]
                elif idt[j] == 0 and (qual(ov[j, i]) > maxq or small):
                    best, val, maxq, small = j, 1, qual(ov[j, i]), False
                elif idt[j] == 1 and val is None:
                    best, val, small = j, 1, True
            if best < 0:
                continue
            assigned[best] = True
            if ig[i] == 0 and idt[best] == 0:
                tp += 1
                v.append(det.score[best])
        if fp_mode:
            fp = sum(1 for j in range(len(det)) if not assigned[j] and idt[j] == 0 and det.score[j] >= t)
            if metric == "bbox":
                for c in [i for i, tt in enumerate(gt.types) if tt == "DontCare"]:
                    for j in range(len(det)):
                        if assigned[j] or idt[j] != 0 or det.score[j] < t:
                            continue
                        a, b = det.box2d[j], gt.box2d[c]
                        iw, ih = min(a[2], b[2]) - max(a[0], b[0]), min(a[3], b[3]) - max(a[1], b[1])
                        if iw > 0 and ih > 0 and iw * ih / ((a[2] - a[0]) * (a[3] - a[1])) > thr:
                            assigned[j] = True
                            fp -= 1
        return tp, fp, v

    cache, scores, n_gt = [], [], 0
    for gt, det in zip(gts, dets):
        ig, idt = clean(gt, det)
        n_gt += ig.count(0)
        ov = overlaps(gt, det) if len(gt) and len(det) else np.zeros((len(det), len(gt)))
        cache.append((gt, det, ig, idt, ov))
        scores += stats(gt, det, ig, idt, ov, False, 0)[2]
    scores.sort(reverse=True)
    ths, cur = [], 0.0
    for i in range(len(scores)):
        lo = (i + 1) / n_gt
        hi = (i + 2) / n_gt if i < len(scores) - 1 else lo
        if (hi - cur) < (cur - lo) and i < len(scores) - 1:
            continue
        ths.append(scores[i])
        cur += 1 / 40.0
    prec = np.zeros(41)
    for k, t in enumerate(ths):
        tp = fp = 0
        for gt, det, ig, idt, ov in cache:
            a, b, _ = stats(gt, det, ig, idt, ov, True, t)
            tp, fp = tp + a, fp + b
        prec[k] = tp / (tp + fp) if tp + fp else 0.0
    return np.maximum.accumulate(prec[::-1])[::-1]


def _crowded_scene(rng, n, det):
    """Overlapping boxes, repeated scores, small and other-class boxes: every tie-break matters."""
    types = list(rng.choice(["Car", "Car", "Car", "Pedestrian", "Van"] if det else
                            ["Car", "Car", "Car", "Van", "Pedestrian", "DontCare", "Truck"], n))
    boxes = np.c_[rng.uniform(-3, 3, n), rng.uniform(1.5, 1.8, n), rng.uniform(8, 14, n), rng.uniform(1.3, 1.7, n),
                  rng.uniform(1.4, 1.8, n), rng.uniform(3, 4.5, n), rng.choice([0, np.pi / 2, 0.3, -1.0], n)]
    x1 = rng.choice([100, 110, 120, 300], n) + rng.integers(0, 3, n) * 5.0
    y1 = rng.choice([100.0, 105.0], n)
    box2d = np.c_[x1, y1, x1 + rng.choice([40, 60, 80], n), y1 + rng.choice([20, 25, 30, 40, 41, 60], n)]
    return objs(types, boxes, box2d, score=rng.choice([0.1, 0.3, 0.5, 0.5, 0.7, 0.9], n) if det else None,
                occluded=rng.choice([0, 1, 2, 3], n), truncated=rng.choice([0, 0.1, 0.2, 0.4, 0.6], n),
                alpha=rng.uniform(-3, 3, n))


@pytest.mark.parametrize("seed", range(12))
def test_matches_a_literal_transcription_of_the_devkit(seed):
    rng = np.random.default_rng(seed)
    gts = [_crowded_scene(rng, int(rng.integers(0, 7)), False) for _ in range(int(rng.integers(2, 6)))]
    dets = []
    for g in gts:
        d = _crowded_scene(rng, int(rng.integers(0, 8)), True)
        k = min(len(g), len(d))
        d.boxes[:k] = g.boxes[:k] + rng.normal(0, 0.2, (k, 7)) * [1, 0.1, 1, 0.05, 0.05, 0.1, 0.1]
        d.boxes[:k, 3:6] = np.abs(d.boxes[:k, 3:6])
        d.box2d[:k] = g.box2d[:k] + rng.choice([0.0, 0.0, 3.0, 10.0], (k, 1))
        dets.append(d)
    th = {"bbox": [0.5, 0.7], "bev": [0.5, 0.1], "3d": [0.3], "loc": [1.0, 0.3]}
    _, curves = evaluate_with_curves(gts, dets, iou_2d=th["bbox"], iou_bev=th["bev"], iou_3d=th["3d"],
                                     loc_dist=th["loc"])
    for metric, values in th.items():
        for thr in values:
            for level, d in enumerate(DIFFS):
                want = _oracle(gts, dets, metric, thr, level)
                got = curves["Car"][metric][threshold_key(thr)][d]["precision"]
                np.testing.assert_allclose(got, want, atol=1e-12, err_msg=f"{metric} {thr} {d}")


# ----------------------------------------------------------------------------- files and CLI


def write_frames(folder, frames_, with_score):
    folder.mkdir(parents=True, exist_ok=True)
    for i, o in enumerate(frames_):
        lines = [format_label_line(o.types[j], o.truncated[j], o.occluded[j], o.alpha[j], o.box2d[j], o.boxes[j],
                                   o.score[j] if with_score else None) for j in range(len(o))]
        (folder / f"{i:06d}.txt").write_text("".join(s + "\n" for s in lines))


@pytest.fixture
def folders(tmp_path):
    gt = frames(45)
    write_frames(tmp_path / "label", gt, False)
    write_frames(tmp_path / "res", perfect(gt), True)
    return tmp_path, gt


def test_folders_match_memory_and_missing_results_count_as_empty(folders):
    tmp, gt = folders
    res = evaluate_folders(tmp / "label", tmp / "res")
    assert res["meta"]["missing_result_files"] == 0 and res["meta"]["frames"] == len(gt)
    assert all(v == pytest.approx(100.0) for v in aps(res).values())
    (tmp / "res" / "000002.txt").unlink()
    res = evaluate_folders(tmp / "label", tmp / "res")
    assert res["meta"]["missing_result_files"] == 1 and res["meta"]["missing_result_ids"] == ["000002"]
    dets = perfect(gt)
    dets[2] = Objects()
    assert aps(res) == pytest.approx(aps(evaluate(gt, dets)))
    with pytest.raises(TLNetError, match="strict"):
        evaluate_folders(tmp / "label", tmp / "res", strict=True)


def test_split_frame_without_label_is_an_error(folders):
    tmp, _ = folders
    (tmp / "split.txt").write_text("000000\n000001\n009999\n")
    with pytest.raises(TLNetError, match="009999"):
        evaluate_folders(tmp / "label", tmp / "res", split=tmp / "split.txt")
    (tmp / "split.txt").write_text("000000\n000001\n")
    assert evaluate_folders(tmp / "label", tmp / "res", split=tmp / "split.txt")["meta"]["frames"] == 2


def test_ground_truth_with_16_columns_is_tolerated(folders):
    tmp, gt = folders
    write_frames(tmp / "label16", perfect(gt), True)  # labels that carry a score column
    res = evaluate_folders(tmp / "label16", tmp / "res")
    assert all(v == pytest.approx(100.0) for v in aps(res).values())


GOOD = "Car -1 -1 0.30 10.00 100.00 70.00 160.00 1.50 1.60 3.90 -12.00 1.60 15.00 -1.00 0.9000"


@pytest.mark.parametrize("line, message", [
    (GOOD.rsplit(" ", 1)[0], "expected 16 fields"),
    (GOOD + " 1.0", "expected 16 fields"),
    (GOOD.replace("1.60 3.90", "1.60 abc"), "not a number"),
    (GOOD.replace("0.9000", "nan"), "NaN or infinite"),
    (GOOD.replace("15.00", "inf"), "NaN or infinite"),
    (GOOD.replace("1.50 1.60", "-1.50 1.60"), "negative"),
])
def test_bad_result_lines_name_file_and_line(folders, line, message):
    tmp, _ = folders
    path = tmp / "res" / "000003.txt"
    path.write_text(GOOD + "\n" + line + "\n")
    with pytest.raises(TLNetError, match=message) as err:
        evaluate_folders(tmp / "label", tmp / "res")
    assert f"{path}:2" in str(err.value)


def test_cli_writes_documented_json_and_plots(folders, capsys):
    tmp, _ = folders
    out = tmp / "out" / "eval.json"
    code = main(["eval", "--label-dir", str(tmp / "label"), "--result-dir", str(tmp / "res"), "--json", str(out),
                 "--plots", str(tmp / "plots"), "--iou-bev", "0.7,0.25"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "AP_3D" in printed and "IoU=0.7" in printed and "<0.5m" in printed and "Moderate" in printed
    data = json.loads(out.read_text())
    assert set(data) == {"Car", "meta"}
    assert set(data["Car"]) == {"bbox", "aos", "bev", "3d", "loc"}
    assert set(data["Car"]["bev"]) == {"0.7", "0.25"} and set(data["Car"]["aos"]) == {"0.7"}
    assert set(data["Car"]["loc"]) == {"2.0", "1.0", "0.5"}
    for per in data["Car"].values():
        for rr in per.values():
            assert set(rr) == {"R11", "R40"} and all(set(v) == set(DIFFS) for v in rr.values())
    for key in ("frames", "ground_truths", "detections", "missing_result_files", "wall_time_s"):
        assert key in data["meta"]
    assert not list(out.parent.glob(".*tmp*"))
    assert (tmp / "plots" / "car_3d.png").stat().st_size > 1000
    csv = (tmp / "plots" / "car_3d_0.7.csv").read_text().splitlines()
    assert len(csv) == 42 and csv[0].startswith("k,recall_grid,easy_precision")


def test_cli_bad_input_exits_2_with_one_line(folders, capsys):
    tmp, _ = folders
    (tmp / "res" / "000001.txt").write_text(GOOD.replace("0.9000", "inf") + "\n")
    code = main(["eval", "--label-dir", str(tmp / "label"), "--result-dir", str(tmp / "res")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "000001.txt:1" in err[0]
    (tmp / "res" / "000001.txt").unlink()
    code = main(["eval", "--label-dir", str(tmp / "label"), "--result-dir", str(tmp / "res"), "--strict"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "000001" in err[0]
    code = main(["eval", "--label-dir", str(tmp / "label"), "--result-dir", str(tmp / "nowhere")])
    assert code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_cli_warns_about_missing_result_files(folders, capsys):
    tmp, _ = folders
    (tmp / "res" / "000004.txt").unlink()
    assert main(["eval", "--label-dir", str(tmp / "label"), "--result-dir", str(tmp / "res"), "--r40"]) == 0
    cap = capsys.readouterr()
    assert "warning" in cap.err and "1 of 9 frames" in cap.err and "AP|R40" in cap.out


def test_format_table_layout():
    gt = frames(45)
    text = format_table(evaluate(gt, perfect(gt)))
    assert "AP|R11" in text and "100.00" in text and "not part of the official" in text
    block = text[text.index("AP_3D"):]
    assert block.index("IoU=0.3") < block.index("IoU=0.5") < block.index("IoU=0.7")  # loosest first, as the paper


def test_objects_in_difficulty_reads_height_occlusion_and_truncation():
    from tlnet.data.kitti import Objects
    from tlnet.evaluation.kitti import objects_in_difficulty

    # heights 30 / 30 / 20 px; occlusion 0 / 2 / 0 -> moderate: yes, no (occluded), no (too small)
    o = Objects(types=["Car"] * 3, truncated=np.zeros(3), occluded=np.array([0, 2, 0]), alpha=np.zeros(3),
                box2d=np.array([[0, 10, 50, 40], [0, 10, 50, 40], [0, 10, 50, 30]], float), boxes=np.zeros((3, 7)))
    assert objects_in_difficulty(o, "moderate").tolist() == [True, False, False]
    assert objects_in_difficulty(o, "hard").tolist() == [True, True, False]


def test_probe_frames_keeps_near_moderate_objects_of_one_type():
    from types import SimpleNamespace

    from tlnet.data.kitti import Objects
    from tlnet.evaluation.kitti import probe_frames

    def frame(types, depths, occluded):
        n = len(types)
        boxes = np.zeros((n, 7))
        boxes[:, 2] = depths
        o = Objects(types=types, truncated=np.zeros(n), occluded=np.array(occluded), alpha=np.zeros(n),
                    box2d=np.tile([0.0, 10, 50, 40], (n, 1)), boxes=boxes)
        return SimpleNamespace(labels=o)

    ds = [frame(["Car", "Car", "Pedestrian"], [10.0, 35.0, 5.0], [0, 0, 0]),  # second car too far
          frame(["Car"], [12.0], [2]),                                        # occluded: not moderate
          frame(["Pedestrian"], [8.0], [0]),                                  # no car
          frame(["Car", "Car"], [20.0, 29.0], [0, 1])]
    got = list(probe_frames(ds, frames=10, max_depth=30.0))
    assert [i for i, _, _ in got] == [0, 3]
    assert got[0][2][:, 2].tolist() == [10.0] and got[1][2][:, 2].tolist() == [20.0, 29.0]
    assert [i for i, _, _ in probe_frames(ds, frames=3, max_depth=30.0)] == [0]  # only the first 3 frames
    assert [i for i, _, _ in probe_frames(ds, 10, 30.0, type_="Pedestrian")] == [0, 2]
