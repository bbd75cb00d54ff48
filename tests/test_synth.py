"""Synthetic stereo scenes (tlnet synth): files, determinism, labels vs pixels, stereo."""

from __future__ import annotations

import numpy as np
import pytest

from tlnet.cli import main as cli_main
from tlnet.data.dataset import KittiDataset
from tlnet.data.kitti import read_calib, read_labels, read_plane
from tlnet.data.synth import (
    OCCLUSION_THRESHOLDS,
    generate_dataset,
    make_calib,
    make_scene,
    occlusion_level,
    render_frame,
    render_scene,
)
from tlnet.errors import TLNetError
from tlnet.geometry import DEFAULT_PLANE, plane_y, project_box3d_to_2d, stereo_baseline

W, H = 320, 96  # small frames keep the whole file fast


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "ds"
    stats = generate_dataset(root, 6, seed=3, width=W, height=H, workers=1, progress=False)
    return root, stats


# ---------------------------------------------------------------------- calibration

def test_calib_is_kitti_like():
    c = make_calib()
    P2, P3 = c["P2"], c["P3"]
    assert P2[0, 0] == pytest.approx(721.5377)
    assert (P2[0, 2], P2[1, 2]) == pytest.approx((609.5593, 172.854))
    assert P2[0, 3] == pytest.approx(44.857, abs=1e-3)
    assert P3[0, 3] == pytest.approx(-339.524, abs=1e-3)
    assert stereo_baseline(P2, P3) == pytest.approx(0.5327, abs=1e-3)
    small = make_calib(621, 375 // 2)
    assert small["P2"][0, 0] == pytest.approx(721.5377 / 2)
    assert small["P2"][1, 2] == pytest.approx(172.854 * (375 // 2) / 375)
    assert stereo_baseline(small["P2"], small["P3"]) == pytest.approx(stereo_baseline(P2, P3))
    # KITTI's velodyne -> camera axes: x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo
    R = c["Tr_velo_to_cam"][:, :3]
    assert np.allclose(R, [[0, -1, 0], [0, 0, -1], [1, 0, 0]])


# ------------------------------------------------------------------ files, determinism

def test_layout_and_read_back(dataset):
    root, stats = dataset
    for sub in ("image_2", "image_3", "calib", "label_2", "planes"):
        assert sorted(p.name for p in (root / "training" / sub).iterdir())[0].startswith("000000")
        assert len(list((root / "training" / sub).iterdir())) == 6
    assert (root / "contact_sheet.png").is_file() and (root / "stats.json").is_file()
    assert stats["frames"] == 6 and stats["train"] == 3 and stats["val"] == 3
    train = KittiDataset(root, "train", stereo=True)
    val = KittiDataset(root, "val", stereo=True)
    assert train.ids == ["000000", "000001", "000002"] and val.ids == ["000003", "000004", "000005"]
    assert len(KittiDataset(root, "trainval", stereo=True)) == 6
    for frame in list(train) + list(val):
        mem = render_frame(int(frame.frame_id), seed=3, width=W, height=H)
        assert frame.image_size == (W, H)
        assert np.array_equal(frame.left, mem.left.image) and np.array_equal(frame.right, mem.right.image)
        assert np.allclose(frame.P2, mem.P2) and np.allclose(frame.P3, mem.P3)
        assert np.allclose(frame.plane, mem.plane, atol=1e-6)
        lab = frame.labels
        assert lab.types == mem.labels.types
        assert np.allclose(lab.box2d, mem.labels.box2d, atol=0.0051)
        assert np.allclose(lab.boxes, mem.labels.boxes, atol=0.0051)
        assert np.array_equal(lab.occluded, mem.labels.occluded)
        assert np.allclose(lab.truncated, mem.labels.truncated, atol=0.0051)


def test_same_seed_same_bytes_any_workers(tmp_path, dataset):
    root, _ = dataset
    again = tmp_path / "again"
    generate_dataset(again, 6, seed=3, width=W, height=H, workers=2, progress=False)
    assert _files(root) == _files(again)


def test_different_seeds_differ(tmp_path):
    a = render_frame(0, seed=0, width=W, height=H)
    b = render_frame(0, seed=1, width=W, height=H)
    assert not np.array_equal(a.left.image, b.left.image)
    assert not np.array_equal(a.scene.boxes, b.scene.boxes) or a.labels.types != b.labels.types
    # frames of one seed differ from each other too
    assert not np.array_equal(a.left.image, render_frame(1, seed=0, width=W, height=H).left.image)


def test_refuses_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code = cli_main(["synth", "--out", str(out), "--frames", "1", "--width", "64", "--height", "32",
                     "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "not empty" in err and "--force" in err
    with pytest.raises(TLNetError):
        generate_dataset(out, 1, width=64, height=32, progress=False)
    # --force overwrites our files only
    code = cli_main(["synth", "--out", str(out), "--frames", "1", "--width", "64", "--height", "32",
                     "--no-progress", "--force", "--workers", "1"])
    assert code == 0 and (out / "keep.txt").read_text() == "mine"
    assert (out / "training" / "image_2" / "000000.png").is_file()


def test_bad_arguments():
    with pytest.raises(TLNetError):
        generate_dataset("/nonexistent/never", 0, progress=False)
    with pytest.raises(TLNetError):
        generate_dataset("/nonexistent/never", 1, val_fraction=1.5, progress=False)


# ------------------------------------------------------------------- labels vs pixels

def _labelled(frame):
    """(label row, scene index) of non-DontCare labels."""
    return [(r, i) for r, i in enumerate(frame.label_index) if frame.labels.types[r] != "DontCare"]


@pytest.mark.parametrize("index", range(8))
def test_boxes_cover_pixels_and_match_projection(index):
    frame = render_frame(index, seed=11, width=W, height=H)
    boxes = frame.scene.boxes
    # every object stands on this frame's road (the near plane, bent beyond the break)
    if len(boxes):
        assert np.allclose(boxes[:, 1], frame.scene.ground_y(boxes[:, 0], boxes[:, 2]))
    full, _ = project_box3d_to_2d(boxes, frame.P2)
    for view, P in ((frame.left, frame.P2), (frame.right, frame.P3)):
        unclipped, _ = project_box3d_to_2d(boxes, P)
        for i in range(len(boxes)):
            rows, cols = np.nonzero(view.ids == i)
            if not len(rows):
                continue
            x1, y1, x2, y2 = unclipped[i]
            assert cols.min() >= x1 - 1e-3 and cols.max() <= x2 + 1e-3
            assert rows.min() >= y1 - 1e-3 and rows.max() <= y2 + 1e-3
    box2d, trunc = project_box3d_to_2d(boxes, frame.P2, (W, H))
    for r, i in _labelled(frame):
        assert np.allclose(frame.labels.box2d[r], box2d[i], atol=1e-9)
        assert frame.labels.truncated[r] == pytest.approx(trunc[i])
        assert frame.labels.occluded[r] == occlusion_level(frame.visible_fraction[i])
        assert (frame.left.ids == i).any()
    # objects without a single visible pixel are never labelled
    for i in range(len(boxes)):
        if not (frame.left.ids == i).any():
            assert i not in frame.label_index


def test_dontcare_lines(tmp_path):
    for index in range(30):
        frame = render_frame(index, seed=5, width=W, height=H)
        if "DontCare" in frame.labels.types:
            break
    else:
        pytest.fail("no DontCare in 30 frames")
    from tlnet.data.synth import write_frame
    write_frame(tmp_path, "000000", frame)
    lines = (tmp_path / "training" / "label_2" / "000000.txt").read_text().splitlines()
    dc = [ln.split() for ln in lines if ln.startswith("DontCare")]
    assert dc
    for tok in dc:
        assert tok[1:4] == ["-1.00", "-1", "-10.00"]
        assert tok[8:] == ["-1.00", "-1.00", "-1.00", "-1000.00", "-1000.00", "-1000.00", "-10.00"]
    # DontCare lines come last, as in KITTI
    types = [ln.split()[0] for ln in lines]
    assert types == sorted(types, key=lambda t: t == "DontCare")
    read_labels(tmp_path / "training" / "label_2" / "000000.txt")
    read_calib(tmp_path / "training" / "calib" / "000000.txt")
    read_plane(tmp_path / "training" / "planes" / "000000.txt")


# -------------------------------------------------------------------- hand-built scenes

def _scene(types, boxes, **kw):
    return make_scene(types, np.array(boxes, dtype=float), place_on_plane=True, **kw)


def test_stereo_shift_is_f_b_over_z():
    # a fronto-parallel car (ry = 0: its side faces the camera at depth z - w/2)
    z, w = 12.0, 1.6
    scene = _scene(["Car"], [[1.0, 0, z, 1.5, w, 4.0, 0.0]])
    fr = render_scene(scene, W, H)
    f = fr.P2[0, 0]
    b = stereo_baseline(fr.P2, fr.P3)
    _, cl = np.nonzero(fr.left.ids == 0)
    _, cr = np.nonzero(fr.right.ids == 0)
    assert len(cl) > 500 and len(cr) > 500
    shift = cl.mean() - cr.mean()
    assert shift == pytest.approx(f * b / (z - w / 2), abs=0.5)
    # per pixel: a left pixel at depth d reappears d = f*b/depth columns left in the right view
    rows, cols = np.nonzero(fr.left.ids == 0)
    depth = fr.left.depth[rows, cols]
    target = np.round(cols - f * b / depth).astype(int)
    ok = (target >= 0) & (target < W)
    same = fr.right.ids[rows[ok], target[ok]] == 0
    assert same.mean() > 0.97


def test_stereo_consistency_random_frames():
    for index in range(4):
        fr = render_frame(index, seed=21, width=W, height=H)
        f, b = fr.P2[0, 0], stereo_baseline(fr.P2, fr.P3)
        obj = fr.left.ids >= 0
        if obj.sum() < 100:
            continue
        rows, cols = np.nonzero(obj)
        target = np.round(cols - f * b / fr.left.depth[rows, cols]).astype(int)
        ok = (target >= 0) & (target < W)
        agree = fr.right.ids[rows[ok], target[ok]] == fr.left.ids[rows[ok], cols[ok]]
        assert agree.mean() > 0.9  # the rest: pixels occluded in the other view


def test_fully_hidden_car_is_not_labelled():
    # a tall van right in front hides a car far behind it
    scene = _scene(["Van", "Car"], [[0.0, 0, 8.0, 2.6, 1.9, 5.5, 0.0], [0.2, 0, 25.0, 1.5, 1.6, 3.9, 0.3]])
    fr = render_scene(scene, W, H)
    assert fr.left.coverage[1] > 0  # it would be seen alone...
    assert not (fr.left.ids == 1).any()  # ...but no pixel survives
    assert list(fr.label_index) == [0] and fr.labels.types == ["Van"]
    assert fr.labels.occluded[0] == 0


def test_partial_occlusion_levels():
    far = [0.9, 0, 20.0, 1.5, 1.6, 4.0, 0.0]
    alone = render_scene(_scene(["Car"], [far]), W, H)
    alone_px = alone.left.coverage[0]
    assert abs((alone.left.ids == 0).sum() - alone_px) <= 0.02 * alone_px  # nothing hides it
    assert alone.labels.occluded[0] == 0
    levels, labelled = [], []
    for x_front in (-2.6, -1.2, -0.2, 0.1, 0.6, 0.9):
        scene = _scene(["Car", "Car"], [far, [x_front, 0, 9.0, 1.6, 1.7, 4.2, 0.0]])
        fr = render_scene(scene, W, H)
        # object 0 has the same model as when alone, so its coverage is the same
        assert fr.left.coverage[0] == alone_px
        frac = (fr.left.ids == 0).sum() / alone_px
        assert fr.visible_fraction[0] == pytest.approx(frac)
        if frac == 0:
            assert 0 not in fr.label_index
            levels.append(None)
            continue
        level = 0 if frac >= OCCLUSION_THRESHOLDS[0] else 1 if frac >= OCCLUSION_THRESHOLDS[1] else 2
        row = list(fr.label_index).index(0)
        if fr.labels.types[row] != "DontCare":
            assert fr.labels.occluded[row] == level
            labelled.append(level)
        levels.append(level)
    # fully visible, partly and largely occluded, barely visible (DontCare), hidden
    assert set(labelled) == {0, 1, 2} and None in levels, levels


def test_half_outside_image_is_truncated_half():
    calib = make_calib(W, H)
    P2 = calib["P2"]
    f, cx, tx = P2[0, 0], P2[0, 2], P2[0, 3]
    z = 10.0
    # fronto-parallel car whose 2D box centre sits on the left image border (u = 0)
    x = ((0.0 - cx) * (z - 0.8) - tx) / f
    for _ in range(5):  # perspective shifts the box centre a little: refine x
        box = np.array([[x, plane_y(DEFAULT_PLANE, x, z), z, 1.5, 1.6, 4.0, 0.0]])
        b, _ = project_box3d_to_2d(box, P2)
        x -= (b[0, 0] + b[0, 2]) / 2 * (z - 0.8) / f
    fr = render_scene(_scene(["Car"], [[x, 0, z, 1.5, 1.6, 4.0, 0.0]]), W, H, calib)
    assert fr.labels.types == ["Car"]
    assert fr.labels.truncated[0] == pytest.approx(0.5, abs=0.03)
    assert fr.labels.box2d[0, 0] == 0.0
    assert fr.labels.occluded[0] == 0  # truncation is not occlusion


# --------------------------------------------------------------------- bent roads

def test_bent_road_surface_is_hand_computable():
    scene = _scene([], np.zeros((0, 7)))
    scene.road_break, scene.road_grade = 20.0, 0.05
    # flat (plane y = 1.65) up to the break, then rising 5 cm per metre
    assert scene.ground_y(3.0, 15.0) == pytest.approx(1.65)
    assert scene.ground_y(-2.0, 30.0) == pytest.approx(1.65 - 0.05 * 10)
    assert scene.ground_y(0.0, 20.0) == pytest.approx(1.65)
    # the far plane meets the near one on the break line
    assert plane_y(scene.far_plane, 5.0, 20.0) == pytest.approx(plane_y(scene.plane, 5.0, 20.0))
    flat = _scene([], np.zeros((0, 7)))
    assert np.array_equal(flat.far_plane, flat.plane) and flat.ground_y(0.0, 50.0) == pytest.approx(1.65)


@pytest.mark.parametrize("grade", [0.05, -0.05])
def test_bent_road_depth_matches_two_plane_intersection(grade):
    import dataclasses

    from tlnet.data.synth.camera import camera_center, pixel_rays

    bg = dataclasses.replace(_scene([], np.zeros((0, 7))).background, walls=[], far_z=400.0)
    scene = _scene([], np.zeros((0, 7)), background=bg)
    scene.road_break, scene.road_grade = 15.0, grade
    fr = render_scene(scene, W, H)
    C = camera_center(fr.P2)
    d = pixel_rays(fr.P2, W, H)  # (H, W, 3), d_z = 1

    def hit_z(plane):
        n, off = np.asarray(plane[:3]), float(plane[3])
        nd = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(nd < -1e-9, -(C @ n + off) / nd, np.inf)
        return C[2] + t  # z of the hit (d_z = 1)

    z1, z2 = hit_z(scene.plane), hit_z(scene.far_plane)
    expect = np.where(z1 <= 15.0, z1, np.where(z2 > 15.0, z2, np.inf))
    road = np.isfinite(expect) & (expect < 300.0)  # nearer than the backdrop
    assert (road & (expect > 15.0)).sum() > 50 and (road & (expect <= 15.0)).sum() > 50
    assert np.allclose(fr.left.depth[road], expect[road], rtol=1e-3)
    # uphill, road shows above the flat road's horizon; downhill, the crest hides road
    # that a flat road would show
    flat_road = np.isfinite(z1) & (z1 < 300.0)
    if grade > 0:
        assert (road & ~flat_road).sum() > 0
    else:
        assert (flat_road & ~road).sum() > 0


def test_sampled_bent_roads_carry_their_objects():
    flat = render_frame(4, seed=13, width=W, height=H, road_grade=0.0)
    assert not np.isfinite(flat.scene.road_break) and flat.scene.road_grade == 0.0
    # road_grade=0 draws nothing more than a flat road needs: the images do not depend on the
    # plane estimate (its own random stream)
    same = render_frame(4, seed=13, width=W, height=H, road_grade=0.0, plane_error=0.0)
    assert np.array_equal(flat.left.image, same.left.image)
    grades = []
    for index in range(6):
        fr = render_frame(index, seed=13, width=W, height=H, road_grade=0.03)
        s = fr.scene
        assert 8.0 <= s.road_break <= 35.0 and abs(s.road_grade) <= 2.5 * 0.03
        grades.append(s.road_grade)
        if len(s.boxes):
            # every object stands on the bent road, not on the planes file's plane
            assert np.allclose(s.boxes[:, 1], s.ground_y(s.boxes[:, 0], s.boxes[:, 2]))
    assert len(set(grades)) == 6


def test_road_grade_is_checked_and_recorded(tmp_path):
    with pytest.raises(TLNetError, match="road-grade"):
        generate_dataset(tmp_path / "bad", 1, width=64, height=32, progress=False, road_grade=-0.1)
    stats = generate_dataset(tmp_path / "hills", 1, width=64, height=32, workers=1, progress=False,
                             contact_sheet=False, road_grade=0.02)
    assert stats["road_grade"] == 0.02


def test_wider_baseline_moves_the_right_camera_only(tmp_path):
    kitti = render_frame(3, seed=13, width=W, height=H)
    wide = render_frame(3, seed=13, width=W, height=H, baseline=1.6)
    # same scene, same left camera: left image and labels are identical
    assert np.array_equal(kitti.left.image, wide.left.image)
    assert np.array_equal(kitti.labels.boxes, wide.labels.boxes)
    assert np.array_equal(kitti.calib["P2"], wide.calib["P2"])
    assert stereo_baseline(kitti.calib["P2"], kitti.calib["P3"]) == pytest.approx(0.5327, abs=1e-4)
    assert stereo_baseline(wide.calib["P2"], wide.calib["P3"]) == pytest.approx(1.6, abs=1e-9)
    assert not np.array_equal(kitti.right.image, wide.right.image)
    with pytest.raises(TLNetError, match="baseline"):
        generate_dataset(tmp_path / "bad", 1, width=64, height=32, progress=False, baseline=0.0)
    stats = generate_dataset(tmp_path / "wide", 1, width=64, height=32, workers=1, progress=False,
                             contact_sheet=False, baseline=1.6)
    assert stats["baseline"] == 1.6
    calib = read_calib(tmp_path / "wide" / "training" / "calib" / "000000.txt")
    # the written calib carries the baseline to the loader (disparity = f * b / z)
    assert stereo_baseline(calib.P2, calib.P3) == pytest.approx(1.6, abs=1e-6)


def test_default_roads_bend_and_planes_are_estimates_with_kitti_like_error(tmp_path):
    from tlnet.data.synth.scene import KITTI_PLANE_ERROR, KITTI_ROAD_GRADE, estimate_plane

    fr = render_frame(2, seed=13, width=W, height=H)
    assert 8.0 <= fr.scene.road_break <= 35.0 and 0 < abs(fr.scene.road_grade) <= 2.5 * KITTI_ROAD_GRADE
    exact = render_frame(2, seed=13, width=W, height=H, plane_error=0.0)
    # the estimate has a stream of its own: images and labels are those of the exact plane
    assert np.array_equal(fr.left.image, exact.left.image) and np.array_equal(fr.labels.boxes, exact.labels.boxes)
    np.testing.assert_array_equal(exact.plane, fr.scene.plane)
    # only the height is off (no tilt by default), by at most 3 sigma
    np.testing.assert_allclose(fr.plane[:3], fr.scene.plane[:3], atol=1e-12)
    assert 0 < abs(fr.plane[3] - fr.scene.plane[3]) <= 3 * KITTI_PLANE_ERROR
    # the drawn errors have the asked spread
    rng = np.random.default_rng(0)
    d = np.array([estimate_plane(DEFAULT_PLANE, rng, 0.1)[3] - 1.65 for _ in range(4000)])
    assert abs(d.mean()) < 0.01 and d.std() == pytest.approx(0.1, rel=0.05) and np.abs(d).max() <= 0.3 + 1e-12
    tilted = np.array([estimate_plane(DEFAULT_PLANE, rng, 0.0, 1.0) for _ in range(2000)])
    assert np.degrees(np.arctan(tilted[:, 2] / -tilted[:, 1])).std() == pytest.approx(1.0, rel=0.1)
    np.testing.assert_allclose(tilted[:, 3], 1.65 / np.linalg.norm([tilted[:, 0] / tilted[:, 1], np.ones(2000),
                                                                    tilted[:, 2] / tilted[:, 1]], axis=0), rtol=1e-9)
    # what is written is the estimate, and the run records its settings
    stats = generate_dataset(tmp_path / "kl", 1, seed=13, width=64, height=32, workers=1, progress=False,
                             contact_sheet=False, plane_error=0.05, plane_tilt_error=0.2)
    assert stats["plane_error"] == 0.05 and stats["plane_tilt_error"] == 0.2
    written = read_plane(tmp_path / "kl" / "training" / "planes" / "000000.txt")
    truth = render_frame(0, seed=13, width=64, height=32, plane_error=0.0, road_grade=KITTI_ROAD_GRADE).plane
    assert not np.allclose(written, truth, atol=1e-4)
    for bad in ({"plane_error": -0.1}, {"plane_error": 0.9}, {"plane_tilt_error": 9.0}):
        with pytest.raises(TLNetError, match="plane"):
            generate_dataset(tmp_path / "bad", 1, width=64, height=32, progress=False, **bad)


def test_object_counts_replace_the_kitti_like_means():
    from tlnet.data.synth.generate import frame_rng
    from tlnet.data.synth.scene import COUNT_MEAN, sample_scene

    P2 = make_calib(1242, 375)["P2"]

    def scenes(counts, n=60):
        return [sample_scene(frame_rng(7, i), P2, 1242, 375, counts=counts) for i in range(n)]

    def tally(ss, typ):
        return sum(o.type == typ for s in ss for o in s.objects)

    plain = scenes(None)
    # the defaults given again draw exactly the same scenes (same order of Poisson draws)
    same = scenes({"Pedestrian": COUNT_MEAN["Pedestrian"]})
    assert all(np.array_equal(np.stack([o.box for o in a.objects] or [np.zeros(7)]),
                              np.stack([o.box for o in b.objects] or [np.zeros(7)])) for a, b in zip(plain, same))
    more = scenes({"Pedestrian": 3.0, "Car": 0.0})
    # Poisson means 0.7 -> 3.0 over 60 frames (some land on no free ground, 3 % empty frames)
    assert tally(more, "Pedestrian") > 2.5 * tally(plain, "Pedestrian") and tally(plain, "Pedestrian") > 10
    assert tally(more, "Car") == 0 and tally(plain, "Car") > 100
    assert tally(more, "Cyclist") > 0  # the types not named keep their means


def test_object_counts_are_checked_and_recorded(tmp_path, capsys):
    for bad, msg in (({"Truck": 1}, "unknown object type 'Truck'"), ({"Pedestrian": -1}, r"in \[0, 20\]"),
                     ({"Cyclist": "many"}, "must be a number"), ({"Cyclist": float("nan")}, r"in \[0, 20\]")):
        with pytest.raises(TLNetError, match=msg):
            generate_dataset(tmp_path / "bad", 1, width=64, height=32, progress=False, counts=bad)
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    stats = generate_dataset(tmp_path / "peds", 1, width=64, height=32, workers=1, progress=False,
                             contact_sheet=False, counts={"Pedestrian": 2.1})
    assert stats["count_mean"]["Pedestrian"] == 2.1 and stats["count_mean"]["Car"] == 5.0
    # the command line: TYPE=MEAN, repeatable; a malformed one is one line naming it
    assert cli_main(["synth", "--out", str(tmp_path / "cli"), "--frames", "1", "--width", "64", "--height", "32",
                     "--workers", "1", "--no-progress", "--count", "Pedestrian=2.1", "--count", "Cyclist=0.9"]) == 0
    assert "mean objects per frame Pedestrian 2.1, Cyclist 0.9" in capsys.readouterr().out
    assert cli_main(["synth", "--out", str(tmp_path / "cli2"), "--frames", "1", "--count", "Pedestrian"]) != 0
    assert "--count takes TYPE=MEAN" in capsys.readouterr().err


def test_scenes_render_through_a_users_rig(tmp_path, capsys):
    from tlnet.data.kitti import format_calib

    # a narrower rig than KITTI's: another focal length, image size, baseline and camera height
    f, w, h, baseline = 300.0, 320, 180, 0.12
    P2 = np.array([[f, 0, 160.0, 0], [0, f, 90.0, 0], [0, 0, 1, 0]])
    P3 = P2.copy()
    P3[0, 3] = -f * baseline
    (tmp_path / "rig.txt").write_text(format_calib({"P0": P2, "P1": P3, "P2": P2, "P3": P3}))
    out = tmp_path / "ds"
    # without a recorded size the rig's image size must be given
    assert cli_main(["synth", "--out", str(out), "--frames", "3", "--calib", str(tmp_path / "rig.txt")]) == 2
    assert "pass --width and --height" in capsys.readouterr().err and not out.exists()
    assert cli_main(["synth", "--out", str(out), "--frames", "3", "--calib", str(tmp_path / "rig.txt"),
                     "--width", str(w), "--height", str(h), "--camera-height", "1.2", "--workers", "1",
                     "--no-progress"]) == 0
    capsys.readouterr()
    ds = KittiDataset(out, "trainval", stereo=True)
    heights = []
    for i in range(len(ds)):
        fr = ds[i]
        assert fr.left.shape == (h, w, 3)
        np.testing.assert_allclose(fr.P2, P2)
        np.testing.assert_allclose(fr.P3, P3)
        heights.append(fr.plane[3])
        objects = fr.labels.select(np.array([t != "DontCare" for t in fr.labels.types], bool))
        if len(objects):  # the labels are the rig's projections of the boxes (the files' cm and 0.01 px)
            box2d, _ = project_box3d_to_2d(objects.boxes, P2, (w, h))
            np.testing.assert_allclose(objects.box2d, box2d, atol=1.0)
    # the rig's 1.2 m, with the generator's spread (0.04 m) and the planes' KITTI-like error (0.095 m)
    assert abs(np.mean(heights) - 1.2) < 0.25
    import json

    stats = json.loads((out / "stats.json").read_text())
    assert stats["rig"]["camera_height"] == 1.2 and stats["baseline"] == pytest.approx(baseline)
    with pytest.raises(TLNetError, match="not to the right"):
        generate_dataset(tmp_path / "bad", 1, width=w, height=h, progress=False,
                         rig={"P2": P3, "P3": P2, "camera_height": 1.2})


# ----------------------------------------------------------------- scene styles (v1, v2)

# v1 frames must stay what they were before scene styles existed. Per (seed, index): the left
# and right images' mean grey level, the left image's mean horizontal gradient, the object
# count and the sum of the labels' (x, y, z) at 2 decimals, of 320x96 frames rendered by the
# c719c56 code (git archive c719c56 src; byte-identical to today's v1 on the EPYC). Numpy's
# vectorised exp, log and sin may differ in their last bit between CPUs and move a pixel by
# one grey level, so the images are compared within 0.02 grey levels, far below what any
# change to the scene draws or the renderer moves (a whole frame's worth).
V1_REFERENCE = {
    (3, 0): (78.211, 81.837, 6.754, 3, 80.71),
    (5, 7): (95.717, 97.453, 5.263, 6, -2782.53),
    (11, 2): (71.147, 71.838, 6.754, 7, 243.07),
}


def _fingerprint(frame) -> tuple:
    left, right = frame.left.image.astype(np.float64), frame.right.image.astype(np.float64)
    lab = frame.labels
    return (left.mean(), right.mean(), np.abs(np.diff(left, axis=1)).mean(), len(lab.types),
            float(np.round(lab.boxes[:, :3], 2).sum()))


@pytest.mark.parametrize("seed,index", sorted(V1_REFERENCE))
def test_v1_scenes_are_those_of_before(seed, index):
    default = render_frame(index, seed=seed, width=W, height=H)
    got, ref = _fingerprint(default), V1_REFERENCE[(seed, index)]
    np.testing.assert_allclose(got[:3], ref[:3], rtol=0, atol=0.02)
    assert got[3] == ref[3]
    assert got[4] == pytest.approx(ref[4], abs=0.05)
    named = render_frame(index, seed=seed, width=W, height=H, scenes="v1")
    assert np.array_equal(named.left.image, default.left.image) and named.scene.style == "v1"


def test_scenes_style_is_checked_plumbed_and_recorded(tmp_path, capsys):
    import json

    with pytest.raises(TLNetError, match="--scenes"):
        render_frame(0, width=W, height=H, scenes="v3")
    with pytest.raises(TLNetError, match="--scenes"):
        generate_dataset(tmp_path / "bad", 1, width=64, height=32, progress=False, scenes="v3")
    assert not (tmp_path / "bad").exists()
    stats = generate_dataset(tmp_path / "v1", 1, width=64, height=32, workers=1, progress=False,
                             contact_sheet=False)
    assert stats["scenes"] == "v1"
    out = tmp_path / "v2"
    assert cli_main(["synth", "--out", str(out), "--frames", "2", "--width", str(W), "--height", str(H),
                     "--workers", "1", "--no-progress", "--scenes", "v2"]) == 0
    assert "scenes v2" in capsys.readouterr().out
    assert json.loads((out / "stats.json").read_text())["scenes"] == "v2"
    fr = KittiDataset(out, "trainval", stereo=True)[1]
    mem = render_frame(1, seed=0, width=W, height=H, scenes="v2")
    assert np.array_equal(fr.left, mem.left.image) and np.array_equal(fr.right, mem.right.image)
    with pytest.raises(SystemExit):  # argparse refuses a style it does not know
        cli_main(["synth", "--out", str(tmp_path / "x"), "--frames", "1", "--scenes", "v9"])
    assert "invalid choice: 'v9'" in capsys.readouterr().err


def test_v2_is_deterministic_per_seed_and_index(tmp_path):
    a = render_frame(2, seed=9, width=W, height=H, scenes="v2")
    b = render_frame(2, seed=9, width=W, height=H, scenes="v2")
    assert np.array_equal(a.left.image, b.left.image) and np.array_equal(a.right.image, b.right.image)
    assert a.labels.types == b.labels.types and np.array_equal(a.labels.boxes, b.labels.boxes)
    assert not np.array_equal(a.left.image, render_frame(3, seed=9, width=W, height=H, scenes="v2").left.image)
    assert not np.array_equal(a.left.image, render_frame(2, seed=10, width=W, height=H, scenes="v2").left.image)
    # and v2 draws other scenes than v1 from the same (seed, index)
    assert not np.array_equal(a.left.image, render_frame(2, seed=9, width=W, height=H).left.image)
    one, two = tmp_path / "one", tmp_path / "two"
    generate_dataset(one, 3, seed=9, width=W, height=H, workers=1, progress=False, scenes="v2")
    generate_dataset(two, 3, seed=9, width=W, height=H, workers=2, progress=False, scenes="v2")
    assert _files(one) == _files(two)


def _rows(scene, tol_deg=3.0):
    """Longest run of cars parked in a row along a kerb: heading along the road within
    ``tol_deg``, centre within 2 m of the kerb, 0.2-2 m between bumpers."""
    bg = scene.background
    best = 0
    for side in (-1, 1):
        kerb = bg.road_x + side * bg.road_half
        cars = sorted((o.box for o in scene.objects if o.type == "Car" and abs(o.box[0] - kerb) < 2.0
                       and abs(np.cos(o.box[6])) < np.sin(np.radians(tol_deg))), key=lambda b: b[2])
        run = 1
        for a, b in zip(cars, cars[1:]):
            gap = (b[2] - b[5] / 2) - (a[2] + a[5] / 2)
            run = run + 1 if 0.2 < gap < 2.0 else 1
            best = max(best, run)
    return best


def test_v2_parks_cars_in_rows_along_the_kerbs():
    from tlnet.data.synth.generate import frame_rng
    from tlnet.data.synth.scene import sample_scene
    from tlnet.data.synth.street import sample_street_scene

    P2 = make_calib(W, H)["P2"]
    v2 = [_rows(sample_street_scene(frame_rng(4, i), P2, W, H)) for i in range(30)]
    v1 = [_rows(sample_scene(frame_rng(4, i), P2, W, H)) for i in range(30)]
    # a row of three or more in about a third of the frames; v1's random yaws make none
    assert sum(r >= 3 for r in v2) >= 5 and max(v2) >= 4, v2
    assert max(v1) < 3


def _car_labels(scenes, n, seed=31, size=(414, 125)):
    """(z, truncated, occluded) of the labelled cars of ``n`` frames, and the frames."""
    rows, frames = [], []
    for i in range(n):
        fr = render_frame(i, seed=seed, width=size[0], height=size[1], scenes=scenes)
        frames.append(fr)
        for r, t in enumerate(fr.labels.types):
            if t == "Car":
                rows.append((fr.labels.boxes[r, 2], fr.labels.truncated[r], fr.labels.occluded[r]))
    return np.array(rows), frames


def test_v2_has_more_near_and_border_cut_cars_and_occlusion():
    v1, _ = _car_labels("v1", 16)
    v2, frames = _car_labels("v2", 16)
    assert len(v2) > 2 * 16  # KITTI-like: a few cars per frame
    near = lambda r: (r[:, 0] < 10).mean()  # noqa: E731
    cut = lambda r: (r[:, 1] > 0.3).mean()  # noqa: E731
    assert near(v2) > max(near(v1), 0.12) and cut(v2) > max(cut(v1), 0.08)
    assert (v2[:, 2] >= 1).mean() > 0.2  # partly hidden: by rows, traffic and the occluders
    # unlabelled occluders stand in every v2 street, and never get a label
    assert sum(len(f.scene.occluders) for f in frames) > 3 * len(frames)
    for f in frames:
        assert all(t in ("Car", "Van", "Pedestrian", "Cyclist", "Misc", "DontCare") for t in f.labels.types)
        assert set(f.label_index) <= set(range(len(f.scene.objects)))


def test_v2_occluders_hide_labelled_cars_and_are_background():
    from tlnet.data.synth.street import make_street_scene

    car = [1.5, 0, 16.0, 1.5, 1.7, 4.2, -np.pi / 2]
    alone = render_scene(make_street_scene(["Car"], [car]), W, H)
    assert alone.labels.types == ["Car"] and alone.labels.occluded[0] == 0
    # a hedge between the camera and the car, across the line of sight to its lower half
    hedge = ("hedge", [0.9, 0, 8.0, 1.35, 0.8, 3.0, 0.0])
    hidden = render_scene(make_street_scene(["Car"], [car], occluders=[hedge]), W, H)
    assert hidden.left.coverage[0] == alone.left.coverage[0]  # same car, same pixels alone
    assert 0.1 < hidden.visible_fraction[0] < 0.8 and hidden.labels.occluded[0] >= 1
    # the hedge's pixels are background (-1) in the id buffers, nearer than the car behind
    covered = (alone.left.ids == 0) & (hidden.left.ids == -1)
    assert covered.sum() > 20 and (hidden.left.depth[covered] < 12.0).all()
    with pytest.raises(ValueError, match="occluder kind"):
        make_street_scene([], np.zeros((0, 7)), occluders=[("wall", [0, 0, 5, 1, 1, 1, 0])])


@pytest.mark.parametrize("index", range(4))
def test_v2_boxes_cover_pixels_and_the_pair_is_consistent(index):
    fr = render_frame(index, seed=17, width=W, height=H, scenes="v2")
    boxes = fr.scene.boxes
    assert fr.scene.style == "v2" and len(boxes)
    assert np.allclose(boxes[:, 1], fr.scene.ground_y(boxes[:, 0], boxes[:, 2]))
    for view, P in ((fr.left, fr.P2), (fr.right, fr.P3)):
        unclipped, _ = project_box3d_to_2d(boxes, P)
        for i in range(len(boxes)):
            rows, cols = np.nonzero(view.ids == i)
            if len(rows):  # every pixel of an object lies in its projected 3D box
                x1, y1, x2, y2 = unclipped[i]
                assert cols.min() >= x1 - 1e-3 and cols.max() <= x2 + 1e-3
                assert rows.min() >= y1 - 1e-3 and rows.max() <= y2 + 1e-3
    # each labelled car's box, projected into the right camera, holds that car's pixels there
    right, _ = project_box3d_to_2d(boxes, fr.P3, (W, H))
    for r, i in _labelled(fr):
        rows, cols = np.nonzero(fr.right.ids == i)
        assert len(rows) > 0
        x1, y1, x2, y2 = right[i]
        assert ((cols >= x1 - 1) & (cols <= x2 + 1) & (rows >= y1 - 1) & (rows <= y2 + 1)).all()
        assert fr.labels.truncated[r] == pytest.approx(project_box3d_to_2d(boxes[i:i + 1], fr.P2, (W, H))[1][0])
        assert fr.labels.occluded[r] == occlusion_level(fr.visible_fraction[i])
    # per pixel: what the left view sees at depth z, the right view sees f b / z columns left,
    # with the same colour (one photometric camera for both views; only noise and a 2 % gain differ)
    f, b = fr.P2[0, 0], stereo_baseline(fr.P2, fr.P3)
    rows, cols = np.nonzero(np.isfinite(fr.left.depth) & (fr.left.depth < 60))
    target = np.round(cols - f * b / fr.left.depth[rows, cols]).astype(int)
    ok = (target >= 0) & (target < W)
    rows, cols, target = rows[ok], cols[ok], target[ok]
    agree = fr.right.ids[rows, target] == fr.left.ids[rows, cols]
    assert agree.mean() > 0.9
    depth_ok = np.abs(fr.right.depth[rows, target] - fr.left.depth[rows, cols]) < 0.05 * fr.left.depth[rows, cols]
    same = agree & depth_ok
    lum = lambda im: im.astype(float) @ [0.299, 0.587, 0.114]  # noqa: E731
    diff = np.abs(lum(fr.left.image)[rows[same], cols[same]] - lum(fr.right.image)[rows[same], target[same]])
    assert np.median(diff) < 8.0


def test_v2_clips_highlights_as_real_cameras_do():
    def clipped(scenes):
        return np.mean([(render_frame(i, seed=23, width=W, height=H, scenes=scenes).left.image.max(axis=2) >= 254)
                        .mean() for i in range(8)])

    v1, v2 = clipped("v1"), clipped("v2")
    assert v2 > max(3 * v1, 0.03), (v1, v2)


def test_v2_label_files_are_valid_kitti_lines(tmp_path):
    from tlnet.data.synth import write_frame
    from tlnet.evaluation.kitti import in_difficulty

    seen = set()
    for index in range(6):
        fr = render_frame(index, seed=29, width=W, height=H, scenes="v2")
        write_frame(tmp_path, f"{index:06d}", fr)
        lines = (tmp_path / "training" / "label_2" / f"{index:06d}.txt").read_text().splitlines()
        assert len(lines) == len(fr.labels.types)
        types = [ln.split()[0] for ln in lines]
        assert types == sorted(types, key=lambda t: t == "DontCare")  # DontCare last, as KITTI
        for ln in lines:
            tok = ln.split()
            assert len(tok) == 15
            typ, trunc, occ, alpha = tok[0], float(tok[1]), int(tok[2]), float(tok[3])
            x1, y1, x2, y2, h, w, l, x, y, z, ry = map(float, tok[4:])
            seen.add(typ)
            assert 0 <= x1 <= x2 <= W - 1 and 0 <= y1 <= y2 <= H - 1
            if typ == "DontCare":
                assert (trunc, occ, alpha) == (-1.0, -1, -10.0) and tok[8:] == DONTCARE_TAIL
                continue
            assert typ in ("Car", "Van", "Pedestrian", "Cyclist", "Misc")
            assert 0.0 <= trunc <= 1.0 and occ in (0, 1, 2) and -np.pi <= alpha <= np.pi + 0.01
            assert min(h, w, l) > 0 and z > 0 and -np.pi - 0.01 <= ry <= np.pi + 0.01
            # KITTI's difficulty rules apply as they are
            assert in_difficulty(y2 - y1, occ, trunc, "hard") == (y2 - y1 > 25 and occ <= 2 and trunc <= 0.5)
        back = read_labels(tmp_path / "training" / "label_2" / f"{index:06d}.txt")
        assert back.types == fr.labels.types
    assert "Car" in seen


DONTCARE_TAIL = ["-1.00", "-1.00", "-1.00", "-1000.00", "-1000.00", "-1000.00", "-10.00"]


def test_v2_curved_parts_intersect_analytically():
    from tlnet.data.synth.shapes_v2 import cylinder_part, ellipsoid_part, intersect_quadric

    # rays from (0, 0, -10) along +z, offset in x: a sphere of radius 2 at the origin
    xs = np.array([0.0, 1.0, 1.9, 2.1])
    dl = np.stack([np.zeros(4), np.zeros(4), np.ones(4)]).astype(np.float32)
    sphere = ellipsoid_part((0, 0, 0), (2, 2, 2), "foliage")
    for x, t_expect, hit_expect in zip(xs, 10 - np.sqrt(np.maximum(4 - xs ** 2, 0)), [1, 1, 1, 0]):
        t, n, hit = intersect_quadric(sphere, np.array([x, 0.0, -10.0]), dl[:, :1])
        assert bool(hit[0]) == bool(hit_expect)
        if hit_expect:
            assert t[0] == pytest.approx(t_expect, abs=1e-4)
            np.testing.assert_allclose(n[0], [x / 2, 0, -np.sqrt(4 - x ** 2) / 2], atol=1e-5)
    # a wheel: cylinder along b (axis 2) of radius 0.3 about (a, y) = (0, -0.3), b in [0.7, 0.9]
    wheel = cylinder_part(2, (0.0, -0.3), 0.3, (0.7, 0.9), "tire")
    assert np.allclose(wheel.lo, [-0.3, -0.6, 0.7]) and np.allclose(wheel.hi, [0.3, 0.0, 0.9])
    t, n, hit = intersect_quadric(wheel, np.array([0.1, -0.3, 5.0]), np.array([[0.0], [0.0], [-1.0]], np.float32))
    assert hit[0] and t[0] == pytest.approx(4.1, abs=1e-5) and np.allclose(n[0], [0, 0, 1])  # the cap
    t, n, hit = intersect_quadric(wheel, np.array([-5.0, -0.3, 0.8]), np.array([[1.0], [0.0], [0.0]], np.float32))
    assert hit[0] and t[0] == pytest.approx(4.7, abs=1e-5) and np.allclose(n[0], [-1, 0, 0])  # the tread
    t, n, hit = intersect_quadric(wheel, np.array([-5.0, -0.3, 1.0]), np.array([[1.0], [0.0], [0.0]], np.float32))
    assert not hit[0]  # beside the wheel


def test_v2_camera_response_is_one_for_both_views():
    from tlnet.data.synth.photo import blur3, develop, response_lut

    lut = response_lut(2.2, 0.6)
    assert lut[0] == 0 and lut[-1] == 255 and (np.diff(lut.astype(int)) >= 0).all()
    flat = np.full((4, 5, 3), 0.3, np.float32)
    assert np.allclose(blur3(flat.copy(), 0.2), 0.3)  # a blur keeps flat regions flat
    cam = dict(exposure=1.0, gamma=2.0, contrast=0.5, saturation=1.2, white=np.ones(3), blur=0.1, read=0.0,
               shot=0.0, vignette=0.0)
    rad = np.random.default_rng(0).uniform(0, 2, (6 * 8, 3)).astype(np.float32)
    zero = np.zeros(6 * 8 * 3, np.float32)
    a, b = develop(rad.copy(), cam, 1.0, zero, 6, 8), develop(rad.copy(), cam, 1.0, zero, 6, 8)
    assert np.array_equal(a, b)
    white = develop(np.full((6 * 8, 3), 5.0, np.float32), cam, 1.0, zero, 6, 8)
    assert (white == 255).all()  # over-exposed radiance clips at 255


def test_synth_vs_real_prints_v1_and_v2_side_by_side(dataset, tmp_path, capsys):
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))  # the script imports benchmarks/common.py, as when run
    try:
        spec = importlib.util.spec_from_file_location("synth_vs_real", bench / "synth_vs_real.py")
        svr = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(svr)
    finally:
        sys.path.remove(str(bench))
    root, _ = dataset
    v2 = tmp_path / "v2"
    generate_dataset(v2, 2, seed=3, width=W, height=H, workers=1, progress=False, contact_sheet=False, scenes="v2")
    # a synthetic folder stands in for the real frames: only the layout matters here
    svr.main(["stats", "--data", str(root), "--also", str(v2), "--split", "trainval", "--real", str(root)])
    out = capsys.readouterr().out.splitlines()
    assert "| statistic | v1 | v2 | real | real / v1 | real / v2 |" in out
    assert "| statistic | v1 | v2 | KITTI |" in out
    cars = next(line for line in out if line.startswith("| cars per frame |")).split("|")
    assert len(cars) == 6 and cars[4].strip() == "3.84"


def test_v2_object_counts_scale_the_street_s_draws():
    from tlnet.data.synth.generate import frame_rng
    from tlnet.data.synth.street import sample_street_scene

    P2 = make_calib(W, H)["P2"]

    def tally(counts, typ):
        return sum(o.type == typ for i in range(30)
                   for o in sample_street_scene(frame_rng(7, i), P2, W, H, counts=counts).objects)

    assert tally({"Car": 0.0}, "Car") == 0 < tally(None, "Car") < tally({"Car": 10.0}, "Car")
    assert tally({"Pedestrian": 2.1}, "Pedestrian") > 2 * tally(None, "Pedestrian") > 0
