"""KITTI object evaluation: AP_2D, AOS, AP_BEV, AP_3D (official protocol) and AP_LOC.

The protocol is the one of the official KITTI 3D object devkit (the C++ evaluator
shipped with AVOD/TLNet), re-implemented from its description; see
``docs/evaluation.md`` for every rule. In short, per class, difficulty, metric and
overlap threshold:

* ground truth (GT) of the class is *valid* when it passes the difficulty filter
  (2D height > 40/25/25 px, occlusion <= 0/1/2, truncation <= 0.15/0.30/0.50), else
  *ignored*; neighbour classes (Van for Car, Person_sitting for Pedestrian) are
  always ignored; other types are not used; DontCare boxes only forgive 2D FPs;
* detections of the class are *valid*; any detection whose 2D height is below the
  level's minimum (40/25/25 px) is *ignored* (it may absorb a match, never counts);
* pass 1 (for every GT in file order, the highest-scoring unassigned candidate)
  gives the TP scores, from which up to 41 score thresholds are chosen so that the
  recall steps by about 1/40;
* pass 2, per threshold (the unassigned candidate with the largest overlap, valid
  detections preferred over ignored ones) gives TP / FP / FN and the orientation
  similarity; precision is max-interpolated; AP|R11 is the mean of the entries at
  recall 0, 0.1, ..., 1 and AP|R40 the mean of the 40 entries at recall 1/40 .. 1.

AP_LOC (TLNet's "Average Location Precision", NOT part of the official devkit) is
the 3D metric with the overlap test replaced by the distance between the box
centres ``(x, y - h/2, z)``: a pair matches when ``d < tau`` (strict), pass 1 takes
the highest-scoring detection within tau, pass 2 the nearest.

Speed: every overlap is computed once per class for all same-frame GT/detection
pairs of all frames (one vectorised call per metric), and the greedy matching runs
"round by round": round r handles the r-th GT of every frame at once (frames share
no detections, so their GTs never compete), vectorised over all score thresholds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..data.kitti import Objects
from ..errors import TLNetError
# as a module: the public API's threshold arguments are named iou_2d / iou_bev / iou_3d
from .. import geometry as geo

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40.0, 25.0, 25.0)  # px, 2D box height y2 - y1
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)
N_SAMPLE_PTS = 41


def in_difficulty(height, occluded, truncated, level) -> np.ndarray:
    """Whether ground truth counts at a KITTI difficulty (``level`` 0/1/2 or its name):
    2D box height above MIN_HEIGHT (px), occlusion and truncation at most the level's.
    Arrays broadcast; returns a bool array."""
    if isinstance(level, str) and level not in DIFFICULTIES:
        raise ValueError(f"unknown difficulty {level!r} (valid: {', '.join(DIFFICULTIES)})")
    k = DIFFICULTIES.index(level) if isinstance(level, str) else int(level)
    return ((np.asarray(occluded) <= MAX_OCCLUSION[k]) & (np.asarray(truncated) <= MAX_TRUNCATION[k])
            & (np.asarray(height) > MIN_HEIGHT[k]))

def objects_in_difficulty(objects, level) -> np.ndarray:
    """:func:`in_difficulty` of each object of an :class:`tlnet.data.kitti.Objects` (its 2D
    box height, occlusion and truncation)."""
    return in_difficulty(objects.box2d[:, 3] - objects.box2d[:, 1], objects.occluded, objects.truncated, level)


def probe_frames(dataset, frames: int, max_depth: float, type_: str = "Car", level="moderate"):
    """The frames a probe benchmark looks at: for each of the first ``frames`` frames of
    ``dataset`` that holds a ``type_`` object at ``level`` nearer than ``max_depth`` m (camera z),
    yields ``(index, frame, boxes)`` with those objects' (N, 7) KITTI boxes."""
    for i in range(min(frames, len(dataset))):
        frame = dataset[i]
        objs = frame.labels.of_type(type_)
        keep = objects_in_difficulty(objs, level) & (objs.boxes[:, 2] < max_depth)
        if keep.any():
            yield i, frame, objs.boxes[keep]


CLASSES = ("Car", "Pedestrian", "Cyclist")
# GT types that are ignored (neither TP nor FN nor FP when detected) for a class.
NEIGHBOURS = {"car": ("van",), "pedestrian": ("person_sitting",), "cyclist": ()}

METRICS = ("bbox", "aos", "bev", "3d", "loc")
# Default thresholds per class and metric: IoU for bbox/bev/3d, metres for loc. The
# "aos" entries are those of "bbox" (AOS is computed on the 2D matching).
DEFAULT_THRESHOLDS = {
    "Car": {"bbox": (0.7,), "bev": (0.7, 0.5, 0.3), "3d": (0.7, 0.5, 0.3), "loc": (2.0, 1.0, 0.5)},
    "Pedestrian": {"bbox": (0.5,), "bev": (0.5, 0.25), "3d": (0.5, 0.25), "loc": (2.0, 1.0, 0.5)},
    "Cyclist": {"bbox": (0.5,), "bev": (0.5, 0.25), "3d": (0.5, 0.25), "loc": (2.0, 1.0, 0.5)},
}

AOS_INVALID_ALPHA = -10.0
LOC_NOTE = ("AP_LOC is TLNet's Average Location Precision, not part of the official KITTI devkit: "
            "the 3D metric with the IoU test replaced by centre distance d < tau, "
            "centres (x, y - h/2, z)")


# ----------------------------------------------------------------------------- helpers


def threshold_key(value: float) -> str:
    """JSON key of a threshold: one decimal at least, more only when needed (0.7 -> "0.7",
    2 -> "2.0", 0.25 -> "0.25")."""
    value = float(value)
    short = f"{value:.1f}"
    if float(short) == value:
        return short
    return repr(value)


def canonical_class(name: str) -> str:
    """"car" / "CAR" -> "Car"; unknown names raise TLNetError."""
    for c in CLASSES:
        if c.lower() == str(name).strip().lower():
            return c
    raise TLNetError(f"unknown class {name!r}; choose from {', '.join(CLASSES)}")


def _ap(curve: np.ndarray) -> dict:
    """R11 and R40 (percent) of one interpolated 41-point curve."""
    return {"R11": float(curve[0::4].sum() / 11.0 * 100.0), "R40": float(curve[1:].sum() / 40.0 * 100.0)}


def score_thresholds(tp_scores: np.ndarray, n_gt: int, n_points: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds sampling the recall at about k / (n_points - 1), KITTI's rule.

    Walking the TP scores in descending order with recall ``l = (i+1)/n_gt`` and the
    next one ``r = (i+2)/n_gt``, score i is skipped while ``r - target < target - l``
    (and i is not the last); each kept score advances the target by 1/40. The target
    is accumulated by repeated addition, as in the devkit, so ties fall the same way.

    Args:
        tp_scores: (K,) scores of the pass-1 true positives.
        n_gt: number of valid GT.

    Returns:
        (T,) thresholds, descending, T <= n_points.
    """
    s = np.sort(np.asarray(tp_scores, dtype=np.float64))[::-1]
    n = len(s)
    if n == 0 or n_gt <= 0:
        return np.zeros(0)
    idx = np.arange(n, dtype=np.float64)
    left = (idx + 1.0) / n_gt
    right = (idx + 2.0) / n_gt
    right[-1] = left[-1]
    out = []
    current = 0.0
    step = 1.0 / (n_points - 1.0)
    i = 0
    # r - target grows and target - l shrinks with i, so the skipped scores form a
    # prefix: find its end with one vector test per kept threshold (<= 41 of them).
    while i < n and len(out) < n_points:
        skip = (right[i:] - current) < (current - left[i:])
        skip[-1] = False
        j = i + int(np.argmin(skip))
        out.append(s[j])
        current += step
        i = j + 1
    return np.array(out)


def _same_frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray, n_frames: int):
    """All (a, b) index pairs within the same frame, a-major then b in order.

    Args:
        frame_a: (A,) non-decreasing frame index of each a.
        frame_b: (B,) non-decreasing frame index of each b.

    Returns:
        ``(ia, ib)``, (P,) int64 each.
    """
    cb = np.bincount(frame_b, minlength=n_frames)
    sb = np.concatenate([[0], np.cumsum(cb)[:-1]])
    per_a = cb[frame_a]
    total = int(per_a.sum())
    ia = np.repeat(np.arange(len(frame_a)), per_a)
    first = np.repeat(np.cumsum(per_a) - per_a, per_a)
    ib = np.repeat(sb[frame_a], per_a) + (np.arange(total) - first)
    return ia.astype(np.int64), ib.astype(np.int64)


def _blockwise(fn, a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray,
               frame_a: np.ndarray, n_frames: int, block: int = 256) -> np.ndarray:
    """``fn(a, b)[ia, ib]`` for same-frame pairs, without the full (A, B) matrix.

    ``fn`` is an all-pairs function (here :func:`tlnet.geometry.iou_2d`). Consecutive frames are
    grouped until about ``block`` rows, and ``fn`` is called once per group on the
    group's rows x columns: a few dozen calls instead of one per frame, each only a
    little larger than the block diagonal it serves.
    """
    out = np.zeros(len(ia))
    if len(ia) == 0:
        return out
    counts = np.bincount(frame_a, minlength=n_frames)
    first_row = np.cumsum(counts) - counts
    # a frame's pairs all take the group of the frame's first row, so no frame is split
    group = first_row[frame_a[ia]] // block
    cuts = np.flatnonzero(np.diff(group)) + 1
    for s, e in zip(np.r_[0, cuts], np.r_[cuts, len(ia)]):
        a0, a1 = ia[s:e].min(), ia[s:e].max() + 1
        b0, b1 = ib[s:e].min(), ib[s:e].max() + 1
        m = fn(a[a0:a1], b[b0:b1])
        out[s:e] = m[ia[s:e] - a0, ib[s:e] - b0]
    return out


def _intersection_over_first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise intersection area / area of ``a`` for pixel boxes (P, 4) and (P, 4).

    KITTI's "criterion 0" overlap, used only to test detections against DontCare
    regions (an IoU would penalise a small detection inside a large region).
    """
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(area > 0, inter / area, 0.0)


# ----------------------------------------------------------------------------- data


@dataclass
class _Pool:
    """All frames' objects concatenated in frame order (file order within a frame)."""

    n_frames: int
    frame: np.ndarray      # (N,) frame index
    types: np.ndarray      # (N,) lower-case type strings
    truncated: np.ndarray  # (N,)
    occluded: np.ndarray   # (N,)
    alpha: np.ndarray      # (N,)
    box2d: np.ndarray      # (N, 4)
    boxes: np.ndarray      # (N, 7)
    score: np.ndarray      # (N,) zeros for ground truth

    def take(self, idx: np.ndarray) -> "_Pool":
        return _Pool(self.n_frames, self.frame[idx], self.types[idx], self.truncated[idx], self.occluded[idx],
                     self.alpha[idx], self.box2d[idx], self.boxes[idx], self.score[idx])

    def __len__(self) -> int:
        return len(self.frame)


def _pool(frames: Sequence[Objects], what: str) -> _Pool:
    counts = np.array([len(o) for o in frames], dtype=np.int64)
    n = int(counts.sum())
    frame = np.repeat(np.arange(len(frames)), counts)
    if n == 0:
        z = np.zeros(0)
        return _Pool(len(frames), frame, np.array([], dtype=object), z, z.astype(np.int64), z,
                     np.zeros((0, 4)), np.zeros((0, 7)), z)
    nonempty = [o for o in frames if len(o)]
    types = np.array([t.lower() for o in nonempty for t in o.types], dtype=object)
    cat = lambda name: np.concatenate([np.asarray(getattr(o, name), dtype=np.float64) for o in nonempty])
    if what == "det":
        missing = [i for i, o in enumerate(frames) if len(o) and o.score is None]
        if missing:
            raise TLNetError(f"detections of frame {missing[0]} have no scores")
        score = cat("score")
    else:
        score = np.zeros(n)
    return _Pool(len(frames), frame, types, cat("truncated"), cat("occluded").astype(np.int64), cat("alpha"),
                 cat("box2d").reshape(-1, 4), cat("boxes").reshape(-1, 7), score)


def _resolve_thresholds(cls: str, overrides: Mapping) -> dict:
    """Thresholds of one class: defaults, replaced by per-metric overrides.

    ``overrides[metric]`` is None (default), a sequence (all classes) or a mapping
    class -> sequence.
    """
    th = {}
    for metric in ("bbox", "bev", "3d", "loc"):
        value = overrides.get(metric)
        if isinstance(value, Mapping):
            value = {canonical_class(k): v for k, v in value.items()}.get(cls)
        if value is None:
            value = DEFAULT_THRESHOLDS[cls][metric]
        vals = tuple(float(v) for v in np.atleast_1d(value))
        for v in vals:
            if not math.isfinite(v) or v <= 0 or (metric != "loc" and v > 1):
                rng = "a distance > 0 m" if metric == "loc" else "an IoU in (0, 1]"
                raise TLNetError(f"{metric} threshold {v} is not {rng}")
        th[metric] = tuple(dict.fromkeys(vals))  # drop duplicates, keep order
    return th


# ----------------------------------------------------------------------------- matching


def _rounds(rank: np.ndarray):
    """Slices of a rank-sorted pair list, one per GT rank present."""
    if len(rank) == 0:
        return []
    cuts = np.flatnonzero(np.diff(rank)) + 1
    return list(zip(np.r_[0, cuts], np.r_[cuts, len(rank)]))


def _pass1(g, d, rank, score, gt_ign, det_ign, n_det):
    """Pass 1: each GT (file order) takes the highest-scoring unassigned candidate.

    Args:
        g, d: (P,) candidate pairs (GT index, detection index), overlap test passed,
            detections with ignored_det == -1 already removed.
        rank: (G,) position of each GT among its frame's used GT.
        score: (D,) detection scores.
        gt_ign, det_ign: (G,), (D,) 0 valid / 1 ignored.

    Returns:
        (K,) scores of the true positives (valid GT matched to a valid detection).
    """
    # ties on score: the earlier detection, as the devkit's strict ">" keeps the first
    order = np.lexsort((d, -score[d], g, rank[g]))
    g, d = g[order], d[order]
    assigned = np.zeros(n_det, dtype=bool)
    tp_scores = []
    for s, e in _rounds(rank[g]):
        gg, dd = g[s:e], d[s:e]
        free = ~assigned[dd]
        gg, dd = gg[free], dd[free]
        if len(gg) == 0:
            continue
        first = np.r_[True, gg[1:] != gg[:-1]]
        gg, dd = gg[first], dd[first]
        assigned[dd] = True
        tp = (gt_ign[gg] == 0) & (det_ign[dd] == 0)
        tp_scores.append(score[dd[tp]])
    return np.concatenate(tp_scores) if tp_scores else np.zeros(0)


def _pass2(g, d, quality, rank, score, gt_ign, det_ign, thresholds, n_gt, n_det,
           delta_alpha=None, dontcare=None):
    """Pass 2 at every score threshold at once: TP, FP, FN (and orientation similarity).

    Each GT (file order) among the unassigned candidates with score >= t takes the
    valid detection of highest ``quality`` (IoU, or minus the distance); an ignored
    (too small) detection only when no valid one is a candidate, the first in file
    order. That is the devkit's rule ("any later valid candidate replaces it").

    Args:
        g, d, rank, score, gt_ign, det_ign: as :func:`_pass1`.
        quality: (P,) higher is better.
        thresholds: (T,) score thresholds.
        n_gt: number of valid GT.
        n_det: number of detections D.
        delta_alpha: (P,) alpha_gt - alpha_det of each pair, or None (no AOS).
        dontcare: (D,) bool, valid detections inside a DontCare region (2D only), or None.

    Returns:
        dict of (T,) arrays ``tp``, ``fp``, ``fn`` and ``similarity`` (zeros without AOS).
    """
    T = len(thresholds)
    small = det_ign[d] == 1
    order = np.lexsort((d, np.where(small, 0.0, -quality), small, g, rank[g]))
    g, d = g[order], d[order]
    if delta_alpha is not None:
        sim_pair = (1.0 + np.cos(delta_alpha[order])) / 2.0
    assigned = np.zeros((T, n_det), dtype=bool)
    tp = np.zeros(T)
    sim = np.zeros(T)
    absorbed = np.zeros(T)  # valid GT matched to a too-small detection: neither TP nor FN
    stride = int(g.max()) + 1 if len(g) else 1
    for s, e in _rounds(rank[g]):
        gg, dd = g[s:e], d[s:e]
        alive = (score[dd][None, :] >= thresholds[:, None]) & ~assigned[:, dd]
        ti, pj = np.nonzero(alive)  # row-major: by threshold, then pair order
        if len(ti) == 0:
            continue
        key = ti * stride + gg[pj]
        first = np.r_[True, key[1:] != key[:-1]]
        ti, pj = ti[first], pj[first]
        assigned[ti, dd[pj]] = True
        gi, di = gt_ign[gg[pj]], det_ign[dd[pj]]
        is_tp = (gi == 0) & (di == 0)
        tp += np.bincount(ti[is_tp], minlength=T)
        absorbed += np.bincount(ti[(gi == 0) & (di == 1)], minlength=T)
        if delta_alpha is not None:
            sim += np.bincount(ti[is_tp], weights=sim_pair[s:e][pj[is_tp]], minlength=T)
    valid = det_ign == 0
    open_ = (score[valid][None, :] >= thresholds[:, None]) & ~assigned[:, valid]
    fp = open_.sum(axis=1).astype(np.float64)
    if dontcare is not None:
        fp -= (open_ & dontcare[valid][None, :]).sum(axis=1)
    fn = n_gt - tp - absorbed
    return {"tp": tp, "fp": fp, "fn": fn, "similarity": sim}


def _curves(stats: dict, thresholds: np.ndarray, aos: bool) -> dict:
    """41-point curves from per-threshold counts (precision max-interpolated)."""
    T = len(thresholds)
    tp, fp, fn = stats["tp"], stats["fp"], stats["fn"]
    with np.errstate(divide="ignore", invalid="ignore"):
        prec_t = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        rec_t = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
        aos_t = np.where(tp + fp > 0, stats["similarity"] / (tp + fp), 0.0)

    def pad(x, fill=0.0):
        out = np.full(N_SAMPLE_PTS, fill)
        out[:T] = x[:N_SAMPLE_PTS]
        return out

    raw = pad(prec_t)
    out = {
        "precision": np.maximum.accumulate(raw[::-1])[::-1],
        "precision_raw": raw,
        "recall": pad(rec_t, np.nan),
        "score": pad(thresholds, np.nan),
        "tp": pad(tp, np.nan), "fp": pad(fp, np.nan), "fn": pad(fn, np.nan),
    }
    if aos:
        raw_aos = pad(aos_t)
        out["aos"] = np.maximum.accumulate(raw_aos[::-1])[::-1]
    return out


# ----------------------------------------------------------------------------- per class


def _labels(gt: _Pool, det: _Pool, cls: str, level: int):
    """ignored_gt (0/1) of the used GT and ignored_det (-1/0/1) of the detections."""
    lc = cls.lower()
    height = gt.box2d[:, 3] - gt.box2d[:, 1]
    # the AVOD/TLNet devkit (and the python port) ignore GT with height <= min
    passes = in_difficulty(height, gt.occluded, gt.truncated, level)
    gt_ign = np.where((gt.types == lc) & passes, 0, 1)
    det_h = np.abs(det.box2d[:, 3] - det.box2d[:, 1])
    # small detections of ANY type are "ignored" (not "unused"): the devkit tests the
    # height before the class, so they may absorb a match
    det_ign = np.where(det_h < MIN_HEIGHT[level], 1, np.where(det.types == lc, 0, -1))
    return gt_ign.astype(np.int64), det_ign.astype(np.int64)


def _evaluate_class(gt_all: _Pool, det_all: _Pool, cls: str, thresholds: dict, aos: bool):
    """Curves of one class: {metric: {key: {difficulty: curve dict}}} and GT counts."""
    lc = cls.lower()
    used = np.isin(gt_all.types, (lc,) + NEIGHBOURS[lc])
    gt = gt_all.take(np.flatnonzero(used))
    dc = gt_all.take(np.flatnonzero(gt_all.types == "dontcare"))
    det_h = np.abs(det_all.box2d[:, 3] - det_all.box2d[:, 1])
    # other-class detections matter only while "too small" for some level (see _labels)
    det = det_all.take(np.flatnonzero((det_all.types == lc) | (det_h < max(MIN_HEIGHT))))
    n_frames = gt_all.n_frames

    # rank of each used GT among its frame's used GT (file order)
    counts = np.bincount(gt.frame, minlength=n_frames)
    rank = np.arange(len(gt)) - np.repeat(np.cumsum(counts) - counts, counts)

    pg, pd = _same_frame_pairs(gt.frame, det.frame, n_frames)
    overlaps = {}
    if len(pg):
        overlaps["bbox"] = _blockwise(geo.iou_2d, gt.box2d, det.box2d, pg, pd, gt.frame, n_frames)
        # only pairs whose footprints' bounding circles meet can overlap: gather those
        # alone (a result set with many low-score boxes has millions of pairs)
        radius_g = 0.5 * np.hypot(gt.boxes[:, 4], gt.boxes[:, 5])
        radius_d = 0.5 * np.hypot(det.boxes[:, 4], det.boxes[:, 5])
        near = np.flatnonzero(np.hypot(gt.boxes[pg, 0] - det.boxes[pd, 0], gt.boxes[pg, 2] - det.boxes[pd, 2])
                              <= radius_g[pg] + radius_d[pd] + 1e-6)
        for metric, fn in (("bev", geo.iou_bev), ("3d", geo.iou_3d)):
            if thresholds[metric]:
                overlaps[metric] = np.zeros(len(pg))
                overlaps[metric][near] = fn(gt.boxes[pg[near]], det.boxes[pd[near]], aligned=True)
        if thresholds["loc"]:
            overlaps["loc"] = np.linalg.norm(geo.gravity_center(gt.boxes)[pg] - geo.gravity_center(det.boxes)[pd], axis=1)
        delta_alpha = gt.alpha[pg] - det.alpha[pd]
    else:
        overlaps = {m: np.zeros(0) for m in ("bbox", "bev", "3d", "loc")}
        delta_alpha = np.zeros(0)

    # DontCare: best "intersection / detection area" of each detection over its frame's regions
    dc_best = np.zeros(len(det))
    qd, qc = _same_frame_pairs(det.frame, dc.frame, n_frames)
    if len(qd):
        np.maximum.at(dc_best, qd, _intersection_over_first(det.box2d[qd], dc.box2d[qc]))

    n_gt = {}
    curves = {m: {} for m in ("bbox", "bev", "3d", "loc")}
    for level, diff in enumerate(DIFFICULTIES):
        gt_ign, det_ign = _labels(gt, det, cls, level)
        n_gt[diff] = int((gt_ign == 0).sum())
        usable = det_ign[pd] != -1
        for metric in ("bbox", "bev", "3d", "loc"):
            for thr in thresholds[metric]:
                if metric == "loc":
                    ok = usable & (overlaps["loc"] < thr)
                    quality = -overlaps["loc"]
                else:
                    ok = usable & (overlaps[metric] > thr)
                    quality = overlaps[metric]
                sel = np.flatnonzero(ok)
                g, d = pg[sel], pd[sel]
                tp_scores = _pass1(g, d, rank, det.score, gt_ign, det_ign, len(det))
                ths = score_thresholds(tp_scores, n_gt[diff])
                is_2d = metric == "bbox"
                stats = _pass2(g, d, quality[sel], rank, det.score, gt_ign, det_ign, ths, n_gt[diff], len(det),
                               delta_alpha=delta_alpha[sel] if (is_2d and aos) else None,
                               dontcare=(dc_best > thr) if is_2d else None)
                curves[metric].setdefault(threshold_key(thr), {})[diff] = _curves(stats, ths, is_2d and aos)
    n_det = int((det_all.types == lc).sum())
    return curves, n_gt, n_det


# ----------------------------------------------------------------------------- public API


def evaluate_with_curves(gt: Sequence[Objects], dets: Sequence[Objects], classes=("Car",),
                         iou_2d=None, iou_bev=None, iou_3d=None, loc_dist=None):
    """Like :func:`evaluate`, also returning the 41-point curves.

    Returns:
        ``(result, curves)``; ``curves[cls][metric][key][difficulty]`` is a dict of
        (41,) arrays: ``precision`` (interpolated, what the AP averages),
        ``precision_raw``, ``recall`` (actual recall at each threshold), ``score``
        (the threshold; NaN past the last), ``tp``/``fp``/``fn``, and ``aos`` for
        metric ``bbox`` when orientation is evaluated.
    """
    t0 = time.perf_counter()
    if len(gt) != len(dets):
        raise TLNetError(f"{len(gt)} ground-truth frames but {len(dets)} detection frames")
    classes = [canonical_class(c) for c in ([classes] if isinstance(classes, str) else classes)]
    if not classes:
        raise TLNetError("no classes to evaluate")
    overrides = {"bbox": iou_2d, "bev": iou_bev, "3d": iou_3d, "loc": loc_dist}
    gt_pool = _pool(gt, "gt")
    det_pool = _pool(dets, "det")
    # the devkit turns AOS off when any detection carries the "unknown" alpha -10
    aos = not bool(np.any(det_pool.alpha == AOS_INVALID_ALPHA))
    result, curves, meta_classes = {}, {}, {}
    for cls in dict.fromkeys(classes):
        th = _resolve_thresholds(cls, overrides)
        cc, n_gt, n_det = _evaluate_class(gt_pool, det_pool, cls, th, aos)
        curves[cls] = cc
        entry = {}
        for metric in ("bbox", "aos", "bev", "3d", "loc"):
            if metric == "aos" and not aos:
                continue
            src = cc["bbox" if metric == "aos" else metric]
            field = "aos" if metric == "aos" else "precision"
            entry[metric] = {}
            for key, per in src.items():
                aps = {diff: _ap(per[diff][field]) for diff in DIFFICULTIES}
                entry[metric][key] = {rule: {diff: aps[diff][rule] for diff in DIFFICULTIES}
                                      for rule in ("R11", "R40")}
        result[cls] = entry
        meta_classes[cls] = {"ground_truths": n_gt, "detections": n_det}
    result["meta"] = {
        "frames": len(gt),
        "ground_truths": int((gt_pool.types != "dontcare").sum()),
        "detections": len(det_pool),
        "classes": meta_classes,
        "aos": "computed" if aos else "skipped: a detection has alpha = -10",
        "ap_loc": LOC_NOTE,
        "wall_time_s": round(time.perf_counter() - t0, 4),
    }
    return result, curves


def evaluate(gt: Sequence[Objects], dets: Sequence[Objects], classes=("Car",),
             iou_2d=None, iou_bev=None, iou_3d=None, loc_dist=None) -> dict:
    """Evaluate detections against ground truth in memory (no files).

    Args:
        gt: one :class:`~tlnet.data.kitti.Objects` per frame (labels, DontCare included).
        dets: one Objects per frame, same order, with ``score`` set (an empty Objects
            for a frame without detections).
        classes: class names (Car, Pedestrian, Cyclist; case-insensitive).
        iou_2d, iou_bev, iou_3d, loc_dist: threshold overrides, each None (defaults of
            :data:`DEFAULT_THRESHOLDS`), a sequence (all classes) or a mapping
            class -> sequence. ``loc_dist`` in metres.

    Returns:
        ``{cls: {metric: {threshold_key: {"R11": {"easy", "moderate", "hard"},
        "R40": {...}}}}, "meta": {...}}``, APs in percent; metric in ``bbox``, ``aos``
        (keyed by the bbox threshold; absent when a detection has alpha = -10),
        ``bev``, ``3d``, ``loc``.
    """
    return evaluate_with_curves(gt, dets, classes, iou_2d, iou_bev, iou_3d, loc_dist)[0]
