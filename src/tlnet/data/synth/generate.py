"""Frames in memory, KITTI files on disk, whole datasets in parallel, summaries.

Label rules (KITTI's, applied to exact synthetic ground truth):

* ``truncated``: fraction of the projected 3D box outside the image,
  ``project_box3d_to_2d(box, P2, (W, H))`` (its second output).
* ``occluded``: from the *visible fraction* ``v`` of the object in the left image =
  pixels of the object in the final id buffer / pixels it covers when rendered
  alone (inside the image, so truncation does not count as occlusion):
  ``v >= 0.8 -> 0`` (fully visible), ``v >= 0.4 -> 1`` (partly occluded), else 2.
* 2D box: ``project_box3d_to_2d`` of the 3D box, clipped to the image (as KITTI's
  2D boxes relate to its 3D boxes).
* Objects with no visible pixel in the left image are not labelled.
* DontCare (KITTI's "too far / too small / unrecognisable" regions): depth z > 65 m,
  or clipped 2D box height < 18 px (at 375 px image height; scaled with the
  height), or visible fraction < 0.1. Line: ``DontCare -1 -1 -10 x1 y1 x2 y2 -1 -1
  -1 -1000 -1000 -1000 -10``; DontCare lines come after the labelled objects.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...atomic import atomic_path, atomic_write_text
from ...errors import TLNetError
from ...evaluation.kitti import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, in_difficulty
from ...geometry import alpha_from_ry, project_box3d_to_2d
from ..kitti import Objects, format_calib, format_plane, write_labels
from .camera import KITTI_BASELINE, KITTI_HEIGHT, make_calib
from .render import View, render_view
from .scene import (COUNT_MEAN, KITTI_PLANE_ERROR, KITTI_ROAD_GRADE, PLANE_ERROR_STREAM, SCENE_STYLES, Scene,
                    estimate_plane, sample_scene)
from .street import sample_street_scene

OCCLUSION_THRESHOLDS = (0.8, 0.4)  # visible fraction >= 0.8 -> 0, >= 0.4 -> 1, else 2
DONTCARE_MAX_DEPTH = 65.0
DONTCARE_MIN_HEIGHT = 18.0  # px at KITTI_HEIGHT rows
DONTCARE_MIN_VISIBLE = 0.1
PNG_COMPRESS_LEVEL = 1  # fastest zlib level: images are 30% larger, written 4x faster
SUBFOLDERS = ("image_2", "image_3", "calib", "label_2", "planes")
# KITTI difficulty: (2D height must exceed, max occluded, max truncated), the evaluator's
# rule (height > 40/25/25 px, as the AVOD/TLNet devkit)
DIFFICULTY = {name: (MIN_HEIGHT[k], MAX_OCCLUSION[k], MAX_TRUNCATION[k]) for k, name in enumerate(DIFFICULTIES)}
DEPTH_BINS = np.arange(0.0, 90.0, 10.0)


@dataclass
class SynthFrame:
    """One rendered frame (both views) and its KITTI labels.

    Attributes:
        scene: the :class:`Scene` rendered.
        calib: :func:`make_calib` dict (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo).
        left, right: :class:`~tlnet.data.synth.render.View` of camera 2 / camera 3.
        labels: :class:`~tlnet.data.kitti.Objects` exactly as written to label_2.
        label_index: (M,) index into ``scene.objects`` of each label row.
        visible_fraction: (N,) per scene object (0 when it covers no pixel).
    """

    scene: Scene
    calib: dict
    left: View
    right: View
    labels: Objects
    label_index: np.ndarray
    visible_fraction: np.ndarray

    @property
    def P2(self) -> np.ndarray:
        return self.calib["P2"]

    @property
    def P3(self) -> np.ndarray:
        return self.calib["P3"]

    @property
    def plane(self) -> np.ndarray:
        """The plane written to ``planes/`` (an estimate; ``scene.plane`` is the true near road)."""
        return self.scene.written_plane


def occlusion_level(visible_fraction) -> np.ndarray:
    """KITTI occluded (0, 1, 2) from visible fractions (see module docstring)."""
    v = np.asarray(visible_fraction, dtype=np.float64)
    return np.where(v >= OCCLUSION_THRESHOLDS[0], 0, np.where(v >= OCCLUSION_THRESHOLDS[1], 1, 2)).astype(np.int64)


def make_labels(scene: Scene, left: View, P2, width: int, height: int):
    """KITTI labels of a rendered scene.

    Returns:
        (Objects, label_index (M,), visible_fraction (N,)).
    """
    n = len(scene.objects)
    ids = left.ids
    visible = np.bincount(ids[ids >= 0].astype(np.int64), minlength=n)[:n] if n else np.zeros(0, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(left.coverage > 0, visible / np.maximum(left.coverage, 1), 0.0)
    frac = np.minimum(frac, 1.0)
    boxes = scene.boxes
    box2d, trunc = project_box3d_to_2d(boxes, P2, (width, height))
    min_h = DONTCARE_MIN_HEIGHT * height / KITTI_HEIGHT
    keep, care = [], []
    for i in range(n):
        if visible[i] == 0 or not np.isfinite(box2d[i]).all():
            continue
        too_small = (box2d[i, 3] - box2d[i, 1]) < min_h
        dont = boxes[i, 2] > DONTCARE_MAX_DEPTH or too_small or frac[i] < DONTCARE_MIN_VISIBLE
        (care if dont else keep).append(i)
    order = np.array(keep + care, dtype=np.int64)
    m = len(order)
    types = [scene.objects[i].type for i in keep] + ["DontCare"] * len(care)
    labels = Objects(
        types=types,
        truncated=trunc[order].copy() if m else np.zeros(0),
        occluded=occlusion_level(frac[order]) if m else np.zeros(0, np.int64),
        alpha=alpha_from_ry(boxes[order, 6], boxes[order, 0], boxes[order, 2]) if m else np.zeros(0),
        box2d=box2d[order].copy() if m else np.zeros((0, 4)),
        boxes=boxes[order].copy() if m else np.zeros((0, 7)),
    )
    dc = np.arange(len(keep), m)
    labels.truncated[dc] = -1
    labels.occluded[dc] = -1
    labels.alpha[dc] = -10
    labels.boxes[dc] = [-1000, -1000, -1000, -1, -1, -1, -10]  # (x, y, z, h, w, l, ry)
    return labels, order, frac


def render_scene(scene: Scene, width: int = 1242, height: int = 375, calib: dict | None = None) -> SynthFrame:
    """Render both views of ``scene`` and label it (the in-memory frame, for tests)."""
    calib = make_calib(width, height) if calib is None else calib
    left = render_view(scene, calib["P2"], width, height, view=0)
    right = render_view(scene, calib["P3"], width, height, view=1)
    labels, index, frac = make_labels(scene, left, calib["P2"], width, height)
    return SynthFrame(scene, calib, left, right, labels, index, frac)


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame ``index``: depends on (seed, index) only, not on workers."""
    return np.random.default_rng([int(seed), int(index)])


def render_frame(index: int, seed: int = 0, width: int = 1242, height: int = 375,
                 road_grade: float = KITTI_ROAD_GRADE, baseline: float = KITTI_BASELINE,
                 plane_error: float = KITTI_PLANE_ERROR, plane_tilt_error: float = 0.0,
                 counts: dict | None = None, rig: dict | None = None, scenes: str = "v1") -> SynthFrame:
    """Random frame ``index`` of the dataset with ``seed`` (same as ``tlnet synth`` writes).

    The scene depends on (seed, index, road_grade, counts, scenes) only (``counts``: mean
    objects per frame of some types, replacing ``COUNT_MEAN``'s; see :func:`sample_scene`):
    ``baseline`` moves the right camera, so the left image and the labels are the same
    for every baseline, and the
    plane estimate (``plane_error`` metres, ``plane_tilt_error`` degrees) is drawn from
    a stream of its own, so it changes only ``planes/``. ``scenes``: the scene style,
    "v1" (:func:`sample_scene`, the default, unchanged) or "v2"
    (:func:`.street.sample_street_scene`).
    """
    if scenes not in SCENE_STYLES:
        raise TLNetError(f"--scenes must be one of {', '.join(SCENE_STYLES)}, got {scenes!r}")
    calib = make_calib(width, height, baseline) if rig is None else rig_calib(rig, width, height)
    sampler = sample_scene if scenes == "v1" else sample_street_scene
    scene = sampler(frame_rng(seed, index), calib["P2"], width, height, road_grade=road_grade, counts=counts,
                    camera_height=1.65 if rig is None else rig["camera_height"])
    if plane_error > 0 or plane_tilt_error > 0:
        rng = np.random.default_rng([int(seed), int(index), PLANE_ERROR_STREAM])
        scene.plane_estimate = estimate_plane(scene.plane, rng, plane_error, plane_tilt_error)
    return render_scene(scene, width, height, calib)


def rig_calib(rig: dict, width: int, height: int) -> dict:
    """:func:`make_calib`'s dict for a user's rectified rig: ``rig`` holds its "P2" and "P3"
    (3 x 4, for a ``width`` x ``height`` image) and "camera_height" (metres). P0 and P1 are
    set to P2 and P3 (the rig has no grey cameras); the LiDAR and IMU poses stay KITTI's."""
    calib = make_calib(width, height)
    P2, P3 = (np.asarray(rig[k], dtype=np.float64).reshape(3, 4) for k in ("P2", "P3"))
    calib.update(P0=P2.copy(), P1=P3.copy(), P2=P2, P3=P3)
    return calib


def _save_png(path: Path, image: np.ndarray, compress_level: int) -> None:
    from PIL import Image

    # a worker killed mid-write leaves the earlier file (or none), never a truncated PNG
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG", compress_level=compress_level)


def write_frame(root, frame_id: str, frame: SynthFrame, compress_level: int = PNG_COMPRESS_LEVEL) -> None:
    """Write one frame under ``root/training/`` in the KITTI object layout."""
    base = Path(root) / "training"
    _save_png(base / "image_2" / f"{frame_id}.png", frame.left.image, compress_level)
    _save_png(base / "image_3" / f"{frame_id}.png", frame.right.image, compress_level)
    c = frame.calib
    atomic_write_text(base / "calib" / f"{frame_id}.txt",
                      format_calib({k: c[k] for k in ("P0", "P1", "P2", "P3")}, c["R0_rect"],
                                   c["Tr_velo_to_cam"], c["Tr_imu_to_velo"]))
    write_labels(base / "label_2" / f"{frame_id}.txt", frame.labels)
    atomic_write_text(base / "planes" / f"{frame_id}.txt", format_plane(frame.plane))


def _label_summary(labels: Objects) -> list:
    """Per-label tuples (type, height, occluded, truncated, z) rounded as in the file."""
    out = []
    for i, typ in enumerate(labels.types):
        b = np.round(labels.box2d[i], 2)
        out.append((typ, float(b[3] - b[1]), int(labels.occluded[i]), round(float(labels.truncated[i]), 2),
                    round(float(labels.boxes[i, 2]), 2)))
    return out


def _work(job):
    root, index, seed, width, height, road_grade, baseline, plane_error, plane_tilt_error, counts, rig, scenes = job
    frame = render_frame(index, seed, width, height, road_grade, baseline, plane_error, plane_tilt_error, counts,
                         rig, scenes)
    write_frame(root, f"{index:06d}", frame)
    return index, _label_summary(frame.labels)


def difficulty_of(height, occluded, truncated) -> list:
    """Names of the KITTI difficulties (nested) an object with these values counts in."""
    return [name for name in DIFFICULTY if in_difficulty(height, occluded, truncated, name)]


def summarise(per_frame: list, width: int, height: int, seed: int, n_train: int) -> dict:
    """Dataset statistics from per-frame label summaries (see ``_label_summary``)."""
    classes: dict = {}
    diff = {k: 0 for k in DIFFICULTY}
    occ = {"0": 0, "1": 0, "2": 0}
    depth = np.zeros(len(DEPTH_BINS) - 1, dtype=np.int64)
    no_cars = 0
    for labels in per_frame:
        cars = 0
        for typ, h, o, t, z in labels:
            classes[typ] = classes.get(typ, 0) + 1
            if typ != "Car":
                continue
            cars += 1
            occ[str(o)] += 1
            for d in difficulty_of(h, o, t):
                diff[d] += 1
            depth += np.histogram([z], DEPTH_BINS)[0]
        no_cars += cars == 0
    return {
        "frames": len(per_frame), "train": n_train, "val": len(per_frame) - n_train,
        "width": width, "height": height, "seed": seed,
        "objects": dict(sorted(classes.items())),
        "car_difficulty": diff,
        "car_occluded": occ,
        "car_depth_histogram": {f"{int(a)}-{int(b)}": int(c) for a, b, c in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:], depth)},
        "frames_without_cars": int(no_cars),
        "cars_per_frame": round(classes.get("Car", 0) / max(len(per_frame), 1), 3),
    }


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise TLNetError("output path exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise TLNetError("output folder is not empty; pass --force to overwrite it", out)
        # remove only what this generator writes, never the whole folder
        for sub in SUBFOLDERS:
            shutil.rmtree(out / "training" / sub, ignore_errors=True)
        # with the temporary files (tlnet.atomic) a killed earlier run may have left
        ours = [out / "ImageSets" / f"{n}.txt" for n in ("train", "val", "trainval")]
        for path in ours + [out / "stats.json", out / "contact_sheet.png"]:
            path.unlink(missing_ok=True)
            for stale in path.parent.glob(f".{path.name}.tmp*"):
                stale.unlink(missing_ok=True)
    for sub in SUBFOLDERS:
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


MAX_COUNT_MEAN = 20.0  # objects of one type per frame; a street holds few more


def check_counts(counts) -> dict | None:
    """``counts`` ({type: mean objects per frame}) checked: known types, means in [0, 20]
    (a :class:`TLNetError` naming the bad one); None or {} stays None (the defaults)."""
    if not counts:
        return None
    out = {}
    for typ, mean in dict(counts).items():
        if typ not in COUNT_MEAN:
            raise TLNetError(f"--count: unknown object type {typ!r} (one of {', '.join(COUNT_MEAN)})")
        try:
            value = float(mean)
        except (TypeError, ValueError):
            raise TLNetError(f"--count {typ}: the mean must be a number, got {mean!r}") from None
        if not 0.0 <= value <= MAX_COUNT_MEAN:  # NaN fails too
            raise TLNetError(f"--count {typ}: the mean must be in [0, {MAX_COUNT_MEAN:g}] objects per frame, got {mean}")
        out[typ] = value
    return out


def generate_dataset(out, frames: int, seed: int = 0, val_fraction: float = 0.5, width: int = 1242,
                     height: int = 375, workers: int | None = None, force: bool = False,
                     progress: bool = True, contact_sheet: bool = True, road_grade: float = KITTI_ROAD_GRADE,
                     baseline: float = KITTI_BASELINE, plane_error: float = KITTI_PLANE_ERROR,
                     plane_tilt_error: float = 0.0, counts: dict | None = None, rig: dict | None = None,
                     scenes: str = "v1") -> dict:
    """Write a synthetic stereo dataset in the KITTI object layout.

    Writes ``out/training/{image_2,image_3,calib,label_2,planes}/%06d.*``,
    ``out/ImageSets/{train,val,trainval}.txt`` (train = the first
    ``frames - round(frames * val_fraction)`` ids, val = the rest), ``out/stats.json``
    and ``out/contact_sheet.png``. Frame i depends only on (seed, i): the output is
    byte-identical for any ``workers``.

    Args:
        workers: processes (default ``os.cpu_count()``); 1 renders in this process.
        force: overwrite a non-empty ``out`` (only this generator's files are removed).
        road_grade: std of the grade change where the road bends (rise per metre;
            default KITTI-like 0.0035); 0 keeps every road flat (see :func:`sample_scene`).
        plane_error, plane_tilt_error: std of the error of the written plane's height
            (metres, default KITTI-like 0.095) and tilt (degrees, default 0); both 0:
            ``planes/`` holds the exact near road (see :func:`estimate_plane`).
        baseline: stereo baseline in metres (default KITTI's 0.5327); only P3 and
            the right images depend on it (see :func:`make_calib`).
        counts: {type: mean objects per frame} for some of ``COUNT_MEAN``'s types (Car,
            Van, Pedestrian, Cyclist, Misc), replacing their KITTI-like means; the
            others keep theirs. More of a class than the street holds are not placed.
        rig: render through a user's rectified cameras instead of KITTI's: {"P2", "P3"
            (3 x 4 for this width and height), "camera_height" (metres)} (see
            :func:`rig_calib`); ``baseline`` is then the rig's own.
        scenes: scene style, "v1" (default: the original scenes, unchanged) or "v2"
            (:mod:`.street`: parked rows, occluders, HDR light and a camera response);
            recorded in stats.json.

    Returns:
        The statistics of :func:`summarise` plus ``seconds`` and ``frames_per_second``.

    Raises:
        TLNetError: bad arguments, or a non-empty ``out`` without ``force``.
    """
    workers = _check_arguments(frames, val_fraction, width, height, workers, road_grade, baseline, plane_error,
                               plane_tilt_error)
    if scenes not in SCENE_STYLES:
        raise TLNetError(f"--scenes must be one of {', '.join(SCENE_STYLES)}, got {scenes!r}")
    counts = check_counts(counts)
    rig = _check_rig(rig, width, height)
    if rig is not None:
        baseline = float((rig["P2"][0][3] - rig["P3"][0][3]) / rig["P3"][0][0])
    out = Path(out)
    _prepare_out(out, force)
    frames = int(frames)
    jobs = [(str(out), i, int(seed), int(width), int(height), float(road_grade), float(baseline),
             float(plane_error), float(plane_tilt_error), counts, rig, scenes) for i in range(frames)]
    start = time.perf_counter()
    per_frame = _render_frames(jobs, workers, progress)
    seconds = time.perf_counter() - start
    ids, n_train = _write_splits(out, frames, val_fraction)
    stats = _write_stats(out, per_frame, width, height, int(seed), n_train, road_grade, baseline, plane_error,
                         plane_tilt_error, counts, scenes)
    if rig is not None:
        stats["rig"] = rig
        atomic_write_text(out / "stats.json", json.dumps(stats, indent=2) + "\n")
    if contact_sheet:
        make_contact_sheet(out, [ids[i] for i in _busy_frames(per_frame)], out / "contact_sheet.png")
    return dict(stats, seconds=round(seconds, 3), frames_per_second=round(frames / max(seconds, 1e-9), 3))


def _check_rig(rig, width: int, height: int):
    """A plain-list copy of a ``rig`` dict, checked: a horizontal rectified pair (the right
    camera to the right, the same rows), its principal point inside the image, a camera height
    in (0.3, 5) metres; None for None."""
    if rig is None:
        return None
    P2, P3 = (np.asarray(rig[k], dtype=np.float64).reshape(3, 4) for k in ("P2", "P3"))
    h = float(rig.get("camera_height", 1.65))
    if not np.allclose(P2[:, :3], P3[:, :3]) or abs(P3[1, 3] - P2[1, 3]) > 1e-6 * abs(P3[0, 3]):
        raise TLNetError("--calib: P2 and P3 are not a rectified horizontal pair (same intrinsics, same rows)")
    if P3[0, 3] >= P2[0, 3]:
        raise TLNetError("--calib: camera 3 is not to the right of camera 2 (P3[0,3] must be below P2[0,3])")
    if not (0 < P2[0, 2] < width and 0 < P2[1, 2] < height):
        raise TLNetError(f"--calib: the principal point ({P2[0, 2]:.0f}, {P2[1, 2]:.0f}) lies outside a "
                         f"{width}x{height} image: pass the rig's image size (--width, --height)")
    if not 0.3 < h < 5.0:
        raise TLNetError(f"--camera-height must be in (0.3, 5) metres, got {h}")
    return {"P2": P2.tolist(), "P3": P3.tolist(), "camera_height": h}


def _check_arguments(frames, val_fraction, width, height, workers, road_grade, baseline, plane_error,
                     plane_tilt_error) -> int:
    """Refuse bad arguments of :func:`generate_dataset` (a :class:`TLNetError` naming the
    option); returns the number of worker processes (``os.cpu_count()`` for None)."""
    if int(frames) < 1:
        raise TLNetError(f"--frames must be at least 1, got {frames}")
    if not 0.0 <= float(val_fraction) <= 1.0:
        raise TLNetError(f"--val-fraction must be in [0, 1], got {val_fraction}")
    if width < 32 or height < 16:
        raise TLNetError(f"image size {width}x{height} is too small (at least 32x16)")
    workers = os.cpu_count() or 1 if workers is None else int(workers)
    if workers < 1:
        raise TLNetError(f"--workers must be at least 1, got {workers}")
    if not 0.0 <= float(road_grade) <= 0.2:
        raise TLNetError(f"--road-grade must be in [0, 0.2] (rise per metre), got {road_grade}")
    if not 0.05 <= float(baseline) <= 5.0:
        raise TLNetError(f"--baseline must be in [0.05, 5] metres, got {baseline}")
    if not 0.0 <= float(plane_error) <= 0.5:
        raise TLNetError(f"--plane-error must be in [0, 0.5] metres, got {plane_error}")
    if not 0.0 <= float(plane_tilt_error) <= 5.0:
        raise TLNetError(f"--plane-tilt-error must be in [0, 5] degrees, got {plane_tilt_error}")
    return workers


def _render_frames(jobs: list, workers: int, progress: bool) -> list:
    """Render and write the frames of ``jobs`` (see :func:`_work`), in this process or a
    pool; returns each frame's label summary, in frame order whatever order they finish in."""
    frames = len(jobs)
    per_frame: list = [None] * frames
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=frames, desc="synth", unit="frame")
    try:
        if workers == 1 or frames == 1:
            results = map(_work, jobs)
            pool = None
        else:
            import multiprocessing as mp
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
            pool = ctx.Pool(min(workers, frames))
            results = pool.imap_unordered(_work, jobs, chunksize=max(1, min(8, frames // (8 * workers))))
        for index, summary in results:
            per_frame[index] = summary
            if bar is not None:
                bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        if bar is not None:
            bar.close()
    return per_frame


def _write_splits(out: Path, frames: int, val_fraction: float) -> tuple:
    """Write ImageSets/{train,val,trainval}.txt (val = the last ``round(frames *
    val_fraction)`` frames); returns (all frame ids, number of training frames)."""
    n_val = int(round(frames * float(val_fraction)))
    n_train = frames - n_val
    ids = [f"{i:06d}" for i in range(frames)]
    atomic_write_text(out / "ImageSets" / "train.txt", "".join(i + "\n" for i in ids[:n_train]))
    atomic_write_text(out / "ImageSets" / "val.txt", "".join(i + "\n" for i in ids[n_train:]))
    atomic_write_text(out / "ImageSets" / "trainval.txt", "".join(i + "\n" for i in ids))
    return ids, n_train


def _write_stats(out: Path, per_frame: list, width, height, seed: int, n_train: int, road_grade, baseline,
                 plane_error, plane_tilt_error, counts, scenes: str = "v1") -> dict:
    """Write stats.json: :func:`summarise` plus the generator's settings; returns it."""
    stats = summarise(per_frame, width, height, seed, n_train)
    stats["scenes"] = scenes
    stats["road_grade"] = float(road_grade)
    stats["baseline"] = round(float(baseline), 5)
    stats["plane_error"] = float(plane_error)
    stats["plane_tilt_error"] = float(plane_tilt_error)
    stats["count_mean"] = {**COUNT_MEAN, **(counts or {})}
    atomic_write_text(out / "stats.json", json.dumps(stats, indent=2) + "\n")
    return stats


def _busy_frames(per_frame: list) -> list:
    """Sorted indices of the (up to) four frames for the contact sheet."""
    # show busy frames: the first four with at least two labelled cars
    busy = [i for i, lab in enumerate(per_frame) if sum(t == "Car" for t, *_ in lab) >= 2][:4]
    busy += [i for i in range(len(per_frame)) if i not in busy][: 4 - len(busy)]
    return sorted(busy)


_CLASS_COLOURS = {"Car": (0, 255, 0), "Van": (0, 200, 255), "Pedestrian": (255, 60, 60),
                  "Cyclist": (255, 200, 0), "Misc": (200, 0, 255), "DontCare": (150, 150, 150)}


def _draw_boxes(draw, labels: Objects, P, scale: float, with_2d: bool) -> None:
    from ...geometry import box3d_corners
    from ...geometry.camera import BOX_EDGES

    for i, typ in enumerate(labels.types):
        colour = _CLASS_COLOURS.get(typ, (255, 255, 255))
        if with_2d:
            x1, y1, x2, y2 = (float(v) * scale for v in labels.box2d[i])
            draw.rectangle([x1, y1, x2, y2], outline=colour if typ == "DontCare" else (255, 255, 255))
        if typ == "DontCare":
            continue
        corners = box3d_corners(labels.boxes[i:i + 1])[0]
        if (corners[:, 2] < 0.5).any():
            continue
        uv = (corners @ P[:, :3].T + P[:, 3])
        uv = uv[:, :2] / uv[:, 2:3] * scale
        for e0, e1 in BOX_EDGES:
            draw.line([tuple(uv[e0]), tuple(uv[e1])], fill=colour, width=1)
        # front face marker: corners 0, 1, 5, 4 are at +l/2 (the heading)
        draw.line([tuple(uv[0]), tuple(uv[5])], fill=colour, width=1)
        draw.line([tuple(uv[1]), tuple(uv[4])], fill=colour, width=1)


def make_contact_sheet(root, frame_ids, path, scale: float = 0.5) -> None:
    """A PNG of left/right pairs (rows) with labels drawn, read back from the files.

    Left: 2D label boxes (white) and 3D boxes (class colour, crossed front face);
    right: the same 3D boxes projected with P3. Reading the written files (not the
    in-memory frame) makes the sheet a check of the whole file round trip.
    """
    from PIL import Image, ImageDraw

    from ..kitti import load_image, read_calib, read_labels

    base = Path(root) / "training"
    rows = []
    for fid in frame_ids:
        calib = read_calib(base / "calib" / f"{fid}.txt")
        labels = read_labels(base / "label_2" / f"{fid}.txt")
        pair = []
        for folder, P, with_2d in (("image_2", calib.P2, True), ("image_3", calib.P3, False)):
            img = Image.fromarray(load_image(base / folder / f"{fid}.png"))
            img = img.resize((max(1, int(img.width * scale)), max(1, int(img.height * scale))), Image.BILINEAR)
            draw = ImageDraw.Draw(img)
            _draw_boxes(draw, labels, P, scale, with_2d)
            draw.text((4, 2), f"{fid} {'left' if with_2d else 'right'}", fill=(255, 255, 0))
            pair.append(img)
        rows.append(pair)
    if not rows:
        return
    w, h = rows[0][0].width, rows[0][0].height
    sheet = Image.new("RGB", (2 * w + 4, len(rows) * (h + 4)), (0, 0, 0))
    for r, (left, right) in enumerate(rows):
        sheet.paste(left, (0, r * (h + 4)))
        sheet.paste(right, (w + 4, r * (h + 4)))
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG", compress_level=6)


def format_stats(stats: dict) -> str:
    """Human-readable summary lines of :func:`generate_dataset`'s result."""
    lines = [f"frames: {stats['frames']} (train {stats['train']}, val {stats['val']}), "
             f"{stats['width']}x{stats['height']}, seed {stats['seed']}, scenes {stats.get('scenes', 'v1')}"
             + (f", road grade sigma {stats['road_grade']}" if stats.get("road_grade") else ", flat roads")
             + (f", plane error {stats['plane_error']} m" if stats.get("plane_error") else ", exact planes")
             + (f" / {stats['plane_tilt_error']} deg" if stats.get("plane_tilt_error") else "")
             + (f", baseline {stats['baseline']} m"
                if abs(stats.get("baseline", KITTI_BASELINE) - KITTI_BASELINE) > 1e-4 else "")]
    changed = {k: v for k, v in stats.get("count_mean", {}).items() if COUNT_MEAN.get(k) != v}
    if changed:
        lines[0] += ", mean objects per frame " + ", ".join(f"{k} {v:g}" for k, v in changed.items())
    if "seconds" in stats:
        lines[0] += f", {stats['seconds']:.1f} s ({stats['frames_per_second']:.2f} frames/s)"
    lines.append("objects: " + (", ".join(f"{k} {v}" for k, v in stats["objects"].items()) or "none"))
    d = stats["car_difficulty"]
    lines.append(f"Car difficulty (nested): easy {d['easy']}, moderate {d['moderate']}, hard {d['hard']}")
    o = stats["car_occluded"]
    lines.append(f"Car occluded: 0: {o['0']}, 1: {o['1']}, 2: {o['2']}; "
                 f"frames without cars: {stats['frames_without_cars']}; cars/frame {stats['cars_per_frame']}")
    lines.append("Car depth (m): " + ", ".join(f"{k} {v}" for k, v in stats["car_depth_histogram"].items()))
    return "\n".join(lines)
