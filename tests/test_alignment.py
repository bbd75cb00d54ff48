"""Stereo depth alignment (tlnet.model.alignment): ray-box depths by hand, a textured wall at
a known disparity, rendered synthetic cars, and the detector's use of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.synth import make_scene, render_scene
from tlnet.errors import TLNetError
from tlnet.geometry import project_points, slide_along_ray
from tlnet.model.alignment import align_depth, input_projection, ray_box_depth
from tlnet.model.detector import TLNet, make_input
from tlnet.model.inputs import preprocess


# ---------------------------------------------------------------------- geometry by hand

def test_ray_box_depth_by_hand():
    # box: bottom centre (0, 1, 10), h = 2 (y from -1 to 1), w = 2, l = 4; ry = 0 puts the length
    # along x (x in [-2, 2]) and the width along z (z in [9, 11])
    box = np.array([[0.0, 1.0, 10.0, 2.0, 2.0, 4.0, 0.0]])
    dirs = np.array([[[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 1.0, 1.0], [-0.3, 0.05, 1.0]]])
    t = ray_box_depth(np.zeros(3), dirs, box)
    assert t[0, 0] == pytest.approx(9.0)  # straight ahead: the near face z = 9
    assert t[0, 1] == pytest.approx(9.0)  # x = 0.9 at z = 9: still the near face
    assert np.isnan(t[0, 2])  # y = 9 at z = 9: far below the box (y points down), a miss
    # x = -0.3 t reaches -2 (the side face) at t = 6.67 < 9, so the ray enters through z = 9 at
    # x = -2.7: outside; it misses
    assert np.isnan(t[0, 3])
    # turned by 90 degrees the length lies along z: z in [8, 12]
    turned = box.copy()
    turned[0, 6] = np.pi / 2
    assert ray_box_depth(np.zeros(3), dirs[:, :1], turned)[0, 0] == pytest.approx(8.0)
    # a ray from inside the box leaves it: its first hit is behind the origin -> no hit
    assert np.isnan(ray_box_depth(np.array([0.0, 0.0, 10.0]), dirs[:, :1], box)[0, 0])
    # (N, S, 7) boxes broadcast against the rays: two depths of the same box
    two = np.stack([box, box + [[0, 0, 5.0, 0, 0, 0, 0]]], axis=1)
    assert ray_box_depth(np.zeros(3), dirs[:, :1], two)[0, :, 0] == pytest.approx([9.0, 14.0])


def test_input_projection_matches_the_resize_of_the_images():
    # an image whose colours are its own pixel coordinates, resized as the network's inputs are:
    # sampled at a point's input projection it gives back the point's original pixel
    size, inp = (1242, 375), (832, 256)
    u, v = np.meshgrid(np.arange(size[0], dtype=np.float32), np.arange(size[1], dtype=np.float32))
    ramp = torch.from_numpy(np.stack([u, v, u * 0]))[None]
    small = torch.nn.functional.interpolate(ramp, size=(inp[1], inp[0]), mode="bilinear", align_corners=False,
                                            antialias=True)[0]
    P = np.array([[700.0, 0, 600, 40], [0, 700, 180, 0.2], [0, 0, 1, 0.003]])
    pts = np.array([[1.0, 1.5, 12.0], [-4.0, 0.5, 30.0], [6.0, -0.5, 20.0]])
    from tlnet.model.alignment import _sample

    got = _sample(small, project_points(pts, input_projection(P, size, inp)))[:2].T.numpy()
    assert np.allclose(got, project_points(pts, P), atol=0.05)


def test_input_projection_keeps_pixel_centres():
    P = np.array([[700.0, 0, 600, 40], [0, 700, 180, 0.2], [0, 0, 1, 0.003]])
    pts = np.array([[1.0, 1.5, 12.0], [-4.0, 0.5, 30.0]])
    uv = project_points(pts, P)
    size, inp = (1242, 375), (832, 256)
    sx, sy = inp[0] / size[0], inp[1] / size[1]
    expect = np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)
    assert np.allclose(project_points(pts, input_projection(P, size, inp)), expect)


# ---------------------------------------------------------------------- a wall at a known disparity

F, B, W, H = 500.0, 0.5, 320, 160
P2 = np.array([[F, 0, W / 2, 0], [0, F, H / 2, 0], [0, 0, 1, 0]])
P3 = np.array([[F, 0, W / 2, -F * B], [0, F, H / 2, 0], [0, 0, 1, 0]])


def _wall_pair(depth: float, seed: int = 0):
    """A textured fronto-parallel wall filling the view at ``depth``: the right image is the left
    one moved f b / depth columns left (an integer here)."""
    d = F * B / depth
    assert d == int(d)
    d = int(d)
    rng = np.random.default_rng(seed)
    tex = torch.from_numpy(rng.normal(0, 40, (3, H // 4, (W + d) // 4 + 1))).float()
    tex = torch.nn.functional.interpolate(tex[None], scale_factor=4, mode="bilinear", align_corners=False)[0]
    left = tex[:, :H, :W].contiguous()
    right = tex[:, :H, d: d + W].contiguous()  # right(u) = left(u + d): the wall point of left column u
    return left, right


@pytest.mark.parametrize("shift", [-1.5, -1.0, 0.0, 0.7, 1.5, 3.0])
def test_a_box_slid_off_a_wall_comes_back(shift):
    # the box's near face (ry = 0: the width along z, so the face z - w/2) lies on the wall
    wall = 12.5  # disparity 20 px
    left, right = _wall_pair(wall)
    truth = np.array([[0.3, 1.0, wall + 0.8, 1.5, 1.6, 4.0, 0.0]])
    box = slide_along_ray(truth, P2, shift)
    res = align_depth(box, left, right, P2, P3, (W, H))
    assert res.moved[0]
    assert res.boxes[0, 2] == pytest.approx(truth[0, 2], abs=0.05)
    assert res.dz[0] == pytest.approx(-shift, abs=0.05)
    # only the depth along the left ray changed: the bottom centre projects to the same pixel
    assert np.allclose(project_points(res.boxes[:, :3], P2), project_points(box[:, :3], P2), atol=1e-6)
    assert np.array_equal(res.boxes[:, 3:], box[:, 3:])
    # the cost curve has its minimum at the true depth (3 m is beyond the first span of +-2 m:
    # its minimum lies at the end, and the search goes on around there)
    k = int(np.argmin(res.cost[0]))
    assert abs(res.shifts[0, k] + shift) <= res.shifts[0, 1] - res.shifts[0, 0] + 1e-9
    assert 0 < k < res.cost.shape[1] - 1


@pytest.mark.parametrize("shift", [-1.0, 0.0, 1.0])
def test_a_shrunk_surface_puts_the_centre_behind_its_own_face(shift):
    # the rays meet the box shrunk to half its width (along z at ry = 0): the face that lies on
    # the wall is z - 0.5 * 1.6 / 2, so the centre is found 0.4 m behind the wall, not 0.8 m;
    # the box keeps its own size
    wall = 12.5
    left, right = _wall_pair(wall)
    truth = np.array([[0.3, 1.0, wall + 0.4, 1.5, 1.6, 4.0, 0.0]])
    box = slide_along_ray(truth, P2, shift)
    res = align_depth(box, left, right, P2, P3, (W, H), surface=[[0.5, 1.0]])
    assert res.moved[0] and res.boxes[0, 2] == pytest.approx(wall + 0.4, abs=0.05)
    assert np.array_equal(res.boxes[:, 3:], box[:, 3:])
    whole = align_depth(box, left, right, P2, P3, (W, H))  # the whole box: its near face on the wall
    assert whole.boxes[0, 2] == pytest.approx(wall + 0.8, abs=0.05)
    same = align_depth(box, left, right, P2, P3, (W, H), surface=[[1.0, 1.0]])
    assert np.array_equal(same.boxes, whole.boxes)


def test_surface_fractions_by_type_and_the_detector_passes_each_class(monkeypatch):
    from tlnet.model import detector
    from tlnet.model.alignment import SURFACE, surface_fractions

    got = surface_fractions(["Car", "Pedestrian", "Cyclist", "Van"])
    assert got.tolist() == [[1.0, 1.0], list(SURFACE["Pedestrian"]), list(SURFACE["Cyclist"]), [1.0, 1.0]]
    assert surface_fractions([]).shape == (0, 2)
    seen = {}

    def spy(boxes, *args, surface=None, **kw):
        seen["surface"] = surface
        return "result"

    model = TLNet(make_config("tiny", ["model.classes=Car,Pedestrian,Cyclist", "model.anchor_size=1.5,1.6,3.9,"
                                       "1.8,0.7,0.8,1.7,0.6,1.8"], mode="stereo").model)
    inp = type("Inp", (), {"images": torch.zeros(2, 3, 8, 8), "P2": P2, "P3": P3, "image_size": (W, H)})()
    monkeypatch.setattr(detector, "align_depth", spy)
    boxes = np.zeros((3, 7))
    assert model.align(boxes, inp, np.array([2, 0, 1])) == "result"
    assert seen["surface"].tolist() == [list(SURFACE["Cyclist"]), [1.0, 1.0], list(SURFACE["Pedestrian"])]
    model.align(boxes, inp)  # no labels: the first class's (Car)
    assert seen["surface"].tolist() == [[1.0, 1.0]] * 3
    model.cfg.align.surface = False
    model.align(boxes, inp, np.array([1, 1, 1]))
    assert seen["surface"] is None


def test_no_texture_no_move():
    left = torch.full((3, H, W), 10.0)
    box = np.array([[0.3, 1.0, 13.3, 1.5, 1.6, 4.0, 0.0]])
    res = align_depth(box, left, left.clone(), P2, P3, (W, H))
    assert not res.moved[0] and res.dz[0] == 0.0
    assert np.array_equal(res.boxes, box)


def test_boxes_off_the_image_or_none():
    left, right = _wall_pair(12.5)
    behind = np.array([[0.0, 1.0, -5.0, 1.5, 1.6, 4.0, 0.0], [40.0, 1.0, 10.0, 1.5, 1.6, 4.0, 0.0]])
    res = align_depth(behind, left, right, P2, P3, (W, H))
    assert not res.moved.any() and np.array_equal(res.boxes, behind)
    assert np.isnan(res.cost).all()
    none = align_depth(np.zeros((0, 7)), left, right, P2, P3, (W, H))
    assert none.boxes.shape == (0, 7) and none.moved.shape == (0,)


# ---------------------------------------------------------------------- rendered synthetic cars

def test_rendered_cars_slid_1m_come_back_within_a_few_decimetres():
    cfg = make_config("cpu").model  # 832x256 inputs
    boxes = np.array([[-3.0, 0, 12.0, 1.5, 1.6, 3.9, 0.4], [2.5, 0, 20.0, 1.55, 1.7, 4.2, -1.3],
                      [5.0, 0, 28.0, 1.45, 1.6, 3.8, 1.0]])
    scene = make_scene(["Car"] * 3, boxes, place_on_plane=True, seed=4)
    fr = render_scene(scene, 1242, 375)
    left, right = preprocess(fr.left.image, cfg), preprocess(fr.right.image, cfg)
    truth = np.stack([o.box for o in scene.objects])
    size = (1242, 375)
    errs = []
    for shift in (-1.0, 1.0):
        res = align_depth(slide_along_ray(truth, fr.calib["P2"], shift), left, right, fr.calib["P2"],
                          fr.calib["P3"], size)
        errs.append(np.abs(res.boxes[:, 2] - truth[:, 2]))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.3 and errs.max() < 0.8  # from 1.0 m


def test_a_rendered_car_given_the_wrong_heading_turns_back():
    cfg = make_config("cpu").model
    boxes = np.array([[-2.5, 0, 9.0, 1.5, 1.6, 3.9, 0.5], [3.0, 0, 12.0, 1.5, 1.7, 4.2, -1.0]])
    scene = make_scene(["Car"] * 2, boxes, place_on_plane=True, seed=5)
    fr = render_scene(scene, 1242, 375)
    left, right = preprocess(fr.left.image, cfg), preprocess(fr.right.image, cfg)
    truth = np.stack([o.box for o in scene.objects])
    wrong = truth.copy()
    wrong[:, 6] += np.pi / 2  # the length axis where the width is
    wrong = slide_along_ray(wrong, fr.calib["P2"], 0.7)

    def axis_error(a, b):  # degrees between heading axes (a box turned by 180 looks the same)
        return np.degrees(np.abs((a - b + np.pi / 2) % np.pi - np.pi / 2))

    kept = align_depth(wrong, left, right, fr.calib["P2"], fr.calib["P3"], (1242, 375))
    assert np.array_equal(kept.boxes[:, 6], wrong[:, 6])  # yaws=0: the heading is never touched
    res = align_depth(wrong, left, right, fr.calib["P2"], fr.calib["P3"], (1242, 375), yaws=8, yaw_gain=0.1)
    assert (axis_error(res.boxes[:, 6], truth[:, 6]) < 15).all()  # from 90 degrees
    assert np.abs(res.boxes[:, 2] - truth[:, 2]).max() < 0.4
    assert (res.boxes[:, 6] >= -np.pi).all() and (res.boxes[:, 6] < np.pi).all()
    # a heading that is right stays
    same = align_depth(truth, left, right, fr.calib["P2"], fr.calib["P3"], (1242, 375), yaws=8, yaw_gain=0.1)
    assert np.array_equal(same.boxes[:, 6], truth[:, 6])


# ---------------------------------------------------------------------- in the detector

def test_detector_aligns_only_in_stereo_with_the_flag(scene, monkeypatch):
    from tlnet.data.dataset import KittiDataset

    frame = KittiDataset(scene, "train", stereo=True)[0]
    calls = []

    def fake_align(self, boxes, inp, labels=None):  # a known move: 1 m deeper along the left ray, every box fully confirmed
        calls.append(len(boxes))
        return type("R", (), {"boxes": slide_along_ray(boxes, inp.P2, 1.0), "contrast": np.ones(len(boxes))})()

    monkeypatch.setattr(TLNet, "align", fake_align)
    for mode in ("stereo", "mono"):
        torch.manual_seed(0)
        cfg = make_config("tiny", ["model.score_threshold=0.0"], mode=mode)  # align.rescore on: score^(1 - w) * 1^w
        model = TLNet(cfg.model).eval()
        inp = make_input(frame, cfg.model)
        plain = model.predict(inp)
        model.cfg.stereo_align = True
        # no second NMS and no vote (tested below): they could merge the untrained model's moved
        # boxes, and the vote recomputes each box as (s * b) / s, not always b to the last bit
        model.cfg.align.nms_iou, model.cfg.align.vote_iou = 1.0, 0.0
        aligned = model.predict(inp)
        assert len(plain["boxes"]) > 0
        if mode == "mono":  # nothing to align with
            assert np.array_equal(plain["scores"], aligned["scores"])
            assert np.array_equal(plain["boxes"], aligned["boxes"])
            continue
        assert np.allclose(aligned["scores"], plain["scores"] ** (1 - cfg.model.align.rescore_weight))
        assert calls == [len(plain["boxes"])]
        assert np.allclose(aligned["boxes"], slide_along_ray(plain["boxes"], frame.P2, 1.0), equal_nan=True)
    assert len(calls) == 1


def _tiny_stereo_detections(scene):
    """An untrained tiny stereo model (seed 0, no score threshold) in eval mode, the input of
    the scene's first frame, and the model's detections on it without the alignment."""
    from tlnet.data.dataset import KittiDataset

    torch.manual_seed(0)
    model = TLNet(make_config("tiny", ["model.score_threshold=0.0"], mode="stereo").model).eval()
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], model.cfg)
    return model, inp, model.predict(inp)


def test_rescoring_by_a_weighted_geometric_mean_with_the_contrast_reorders(scene, monkeypatch):
    model, inp, plain = _tiny_stereo_detections(scene)
    n = len(plain["boxes"])
    assert n >= 3
    contrast = np.linspace(0.0, 0.5, n)  # the best box gets none: it ends last (times 1e-3)
    monkeypatch.setattr(TLNet, "align", lambda self, boxes, inp, labels=None: type("R", (), {"boxes": boxes.copy(),
                                                                               "contrast": contrast})())
    model.cfg.stereo_align = True
    # no second NMS and no vote here (tested below): the vote recomputes even a box that no
    # other overlaps, as (s * b) / s, which need not give b back to the last bit, and the
    # untrained model's scores differ in their last bits from one CPU to another
    model.cfg.align.nms_iou, model.cfg.align.vote_iou = 1.0, 0.0
    out = model.predict(inp)
    w = model.cfg.align.rescore_weight
    expect = plain["scores"] ** (1 - w) * np.maximum(contrast, 1e-3) ** w  # by hand
    order = np.argsort(-expect, kind="stable")
    assert np.allclose(out["scores"], expect[order])
    assert np.array_equal(out["boxes"], plain["boxes"][order])
    assert np.array_equal(out["boxes"][-1], plain["boxes"][0])
    # the weight 0.5 is the plain geometric mean, sqrt(score * contrast)
    model.cfg.align.rescore_weight = 0.5
    expect = np.sqrt(plain["scores"] * np.maximum(contrast, 1e-3))
    assert np.allclose(model.predict(inp)["scores"], np.sort(expect)[::-1])
    model.cfg.align.rescore = False
    assert np.array_equal(model.predict(inp)["scores"], plain["scores"])


def test_detector_align_uses_the_input_pair_and_config():
    cfg = make_config("cpu", ["model.align.steps=21", "model.align.range=1.5"], mode="stereo").model
    boxes = np.array([[-3.0, 0, 12.0, 1.5, 1.6, 3.9, 0.4], [2.5, 0, 20.0, 1.55, 1.7, 4.2, -1.3]])
    scene = make_scene(["Car"] * 2, boxes, place_on_plane=True, seed=4)
    fr = render_scene(scene, 1242, 375)
    truth = np.stack([o.box for o in scene.objects])
    images = torch.stack([preprocess(fr.left.image, cfg), preprocess(fr.right.image, cfg)])
    from tlnet.model.inputs import FrameInput

    inp = FrameInput(images, fr.calib["P2"], fr.calib["P3"], (1242, 375), scene.plane, truth, np.zeros((2, 4)))
    model = TLNet(cfg)
    res = model.align(slide_along_ray(truth, fr.calib["P2"], 0.8), inp)
    assert res.shifts.shape == (2, 21)
    assert res.shifts[0, -1] == pytest.approx(1.5)  # max(1.5, 0.1 * 12.8)
    assert res.shifts[1, -1] == pytest.approx(0.1 * 20.8)
    assert np.abs(res.boxes[:, 2] - truth[:, 2]).max() < 0.4


def test_config_keys():
    cfg = make_config("cpu", ["model.stereo_align=true", "model.align.steps=21"])
    assert cfg.model.stereo_align is True and cfg.model.align.steps == 21
    assert make_config("paper").model.stereo_align is False
    with pytest.raises(TLNetError, match="model.align.steps"):
        make_config("cpu", ["model.align.steps=2"])
    # the old flat keys still set the same fields
    old = make_config("cpu", ["model.align_steps=11", "model.align_vote_iou=0.3"])
    assert (old.model.align.steps, old.model.align.vote_iou) == (11, 0.3)
    from tlnet.config import check_inference_overrides

    check_inference_overrides(["model.stereo_align=false", "model.align.range=3", "model.align_range=3"])  # no error


def test_boxes_that_meet_after_the_alignment_are_suppressed(scene, monkeypatch):
    from tlnet.model.postprocess import class_nms

    # by hand: two cars on one spot (BEV IoU 1) and one 10 m away; per class
    car = [0.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.0]
    boxes = np.array([car, car, [10.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.0], car])
    scores, labels = np.array([0.5, 0.9, 0.7, 0.8]), np.array([0, 0, 0, 1])
    assert list(class_nms(boxes, scores, labels, 0.5)) == [1, 3, 2]  # box 0 under box 1; box 3 is another class
    assert list(class_nms(boxes, scores, labels, 1.0)) == [1, 3, 2, 0]
    # in the detector: every detection moved onto the first one's place
    model, inp, plain = _tiny_stereo_detections(scene)
    assert len(plain["boxes"]) >= 2
    monkeypatch.setattr(TLNet, "align", lambda self, b, inp, labels=None: type("R", (), {
        "boxes": np.repeat(b[:1], len(b), axis=0), "contrast": np.ones(len(b))})())
    model.cfg.stereo_align = True
    out = model.predict(inp)
    w = model.cfg.align.rescore_weight  # contrast 1: score^(1 - w)
    assert len(out["boxes"]) == 1 and out["scores"][0] == pytest.approx(plain["scores"][0] ** (1 - w))
    model.cfg.align.nms_iou = 1.0
    assert len(model.predict(inp)["boxes"]) == len(plain["boxes"])


def test_the_flag_on_a_mono_checkpoint_says_it_does_nothing(scene, tmp_path, capsys):
    from tlnet.inference import load_model
    from tlnet.training import train

    train(make_config("tiny", mode="mono"), scene, "train", tmp_path / "mono", progress=False)
    capsys.readouterr()
    model, cfg = load_model(tmp_path / "mono" / "final.pt", "cpu", ["model.stereo_align=true"])
    assert "no effect on a mono checkpoint" in capsys.readouterr().err and not model.stereo


def test_voting_after_the_alignment_by_hand(scene, monkeypatch):
    from tlnet.model.postprocess import class_vote

    # by hand: two cars 0.4 m apart in depth (BEV IoU (3.9 - 0.4) / (3.9 + 0.4) = 0.814 at yaw
    # pi/2, the length along z), scores 0.6 and 0.2, and a third of another class on the
    # first's spot: z = (0.6 * 20 + 0.2 * 20.4) / 0.8 = 20.1; the other class does not vote
    car = [0.0, 1.6, 20.0, 1.5, 1.6, 3.9, np.pi / 2]
    boxes = np.array([car, [0.0, 1.6, 20.4, 1.7, 1.6, 3.9, np.pi / 2], car])
    scores, labels = np.array([0.6, 0.2, 0.9]), np.array([0, 0, 1])
    out = class_vote(boxes[[0, 2]], labels[[0, 2]], boxes, scores, labels, 0.8)
    np.testing.assert_allclose(out[0], [0.0, 1.6, 20.1, 1.55, 1.6, 3.9, np.pi / 2])
    np.testing.assert_allclose(out[1], boxes[2])
    np.testing.assert_allclose(class_vote(boxes[[0]], labels[[0]], boxes, scores, labels, 0.85)[0], boxes[0])
    # in the detector: every aligned box is moved to the first one's spot plus 0.1 m per rank
    # in depth; the NMS keeps the first, the vote moves it to the contrast-weighted mean depth
    model, inp, plain = _tiny_stereo_detections(scene)
    n = len(plain["boxes"])
    assert n >= 2

    def met(self, b, inp, labels=None):
        moved = np.repeat(b[:1], len(b), axis=0)
        moved[:, 2] += 0.1 * np.arange(len(b))
        return type("R", (), {"boxes": moved, "contrast": np.ones(len(b))})()

    monkeypatch.setattr(TLNet, "align", met)
    model.cfg.stereo_align = True
    model.cfg.align.nms_iou, model.cfg.align.vote_iou = 0.01, 0.0
    alone = model.predict(inp)
    assert len(alone["boxes"]) == 1 and alone["boxes"][0, 2] == pytest.approx(plain["boxes"][0, 2])
    model.cfg.align.vote_iou = 0.01  # every box of the class overlaps the kept one
    voted = model.predict(inp)
    # the boxes of the top one's class all lie within 0.1 * (n - 1) m: all overlap it
    same = plain["labels"] == plain["labels"][0]
    w = plain["scores"][same] ** (1 - model.cfg.align.rescore_weight)  # the aligned scores, contrast 1
    expect = plain["boxes"][0, 2] + (w * 0.1 * np.flatnonzero(same)).sum() / w.sum()
    assert voted["boxes"][0, 2] == pytest.approx(expect)
    assert voted["scores"][0] == alone["scores"][0] and voted["boxes"][0, 6] == alone["boxes"][0, 6]
    np.testing.assert_allclose(voted["boxes"][0, [0, 1, 3, 4, 5]], alone["boxes"][0, [0, 1, 3, 4, 5]])
