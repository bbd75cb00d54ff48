"""Target assignment for both box stages: which boxes are positives or negatives of
which ground truth (one matcher), and the balanced sample that trains a head (one sampler).

The RPN matches anchors and the refinement matches proposals the same way: axis-aligned
bird's-eye-view IoU with the ground truth turned to the nearest axis (the official code's
"ortho-rotated" boxes). Everything is numpy on the CPU: a few thousand boxes x G.
"""

from __future__ import annotations

import numpy as np

from .anchors import iou_bev_axis_aligned, to_axis_aligned


def match(boxes: np.ndarray, gt: np.ndarray, pos_iou, neg_iou, keep_best: bool = False,
          box_labels=None, gt_labels=None) -> tuple:
    """Assign (N, 7) boxes to (G, 7) ground truths by axis-aligned BEV IoU.

    Returns (pos (N,) bool, neg (N,) bool, best (N,) index of each box's best ground truth).
    pos: IoU >= pos_iou; neg: IoU < neg_iou and not positive; boxes in between are neither.
    ``pos_iou`` and ``neg_iou`` are numbers, or (G,) arrays: each box is then judged by the
    thresholds of its best ground truth (the refinement's small classes).
    ``keep_best`` (the RPN): each ground truth's best-overlapping box is positive too, so
    far or off-grid objects still train. Without ground truth every box is negative.
    ``box_labels`` (N,) and ``gt_labels`` (G,) class indices (the RPN's anchors): a box only
    matches ground truth of its own class; without them every pair may match (the
    refinement, which learns the class of what it sees).
    """
    n = len(boxes)
    if len(gt) == 0 or n == 0:
        return np.zeros(n, bool), np.ones(n, bool), np.zeros(n, np.int64)
    iou = iou_bev_axis_aligned(to_axis_aligned(boxes), to_axis_aligned(gt))
    if box_labels is not None and gt_labels is not None:
        iou = np.where(np.asarray(box_labels)[:, None] == np.asarray(gt_labels)[None, :], iou, 0.0)
    best = iou.argmax(axis=1)
    max_iou = iou[np.arange(n), best]
    pos_iou, neg_iou = (np.asarray(t, np.float64) for t in (pos_iou, neg_iou))
    if pos_iou.ndim or neg_iou.ndim:
        pos_iou, neg_iou = (np.broadcast_to(t, (len(gt),))[best] for t in (pos_iou, neg_iou))
    pos = max_iou >= pos_iou
    if keep_best:
        top = iou.argmax(axis=0)
        pos[top[iou[top, np.arange(len(gt))] > 0]] = True
    neg = (max_iou < neg_iou) & ~pos
    return pos, neg, best


def centre_match(boxes: np.ndarray, gt: np.ndarray, radius: float, eligible: np.ndarray, pos: np.ndarray,
                 neg: np.ndarray, best: np.ndarray) -> tuple:
    """Positives by distance as well as by IoU: each of the (N, 7) boxes that is not already a
    positive and whose bird's-eye-view centre (x, z) lies within ``radius`` metres of an
    ``eligible`` (G,) bool ground truth becomes a positive of the nearest such ground truth.

    ``pos``, ``neg``, ``best``: :func:`match`'s result for the same boxes and ground truths;
    returns new arrays (pos, neg, best), the inputs untouched. A box already positive keeps
    its ground truth (an IoU match is the better evidence). ``radius`` 0 or no eligible
    ground truth: the inputs unchanged (copied)."""
    pos, neg, best = pos.copy(), neg.copy(), best.copy()
    idx = np.flatnonzero(eligible)
    if radius <= 0 or len(idx) == 0 or len(boxes) == 0:
        return pos, neg, best
    d = np.hypot(boxes[:, None, 0] - gt[None, idx, 0], boxes[:, None, 2] - gt[None, idx, 2])  # (N, G')
    near = d.argmin(axis=1)
    hit = (d[np.arange(len(boxes)), near] <= radius) & ~pos
    pos[hit], neg[hit], best[hit] = True, False, idx[near[hit]]
    return pos, neg, best


def sample(pos: np.ndarray, neg: np.ndarray, batch: int, fraction: float, rng) -> tuple:
    """Balanced mini-batch: at most batch*fraction positives, negatives fill the rest.
    Returns (positive indices, negative indices), each sorted."""
    pos_idx = np.flatnonzero(pos)
    neg_idx = np.flatnonzero(neg)
    n_pos = min(len(pos_idx), int(batch * fraction))
    pos_idx = rng.choice(pos_idx, n_pos, replace=False) if n_pos < len(pos_idx) else pos_idx
    n_neg = min(len(neg_idx), batch - n_pos)
    neg_idx = rng.choice(neg_idx, n_neg, replace=False) if n_neg < len(neg_idx) else neg_idx
    return np.sort(pos_idx), np.sort(neg_idx)


def sample_per_class(pos: np.ndarray, neg: np.ndarray, labels: np.ndarray, batch: int, fraction: float,
                     rng) -> tuple:
    """:func:`sample` class by class: the (N,) ``labels`` classes that have any positive or
    negative box share ``batch`` equally (the first ``batch mod n`` classes get one more),
    and each share is balanced on its own. Returns (positive indices, negative indices),
    each sorted, at most ``batch`` in all.

    Why: drawn from all boxes at once, the negatives of each class follow its box count, so
    a class with few anchors among many (cars among the finer pedestrian and cyclist grids)
    would see few negatives. A share that a class cannot fill stays empty: the mini-batch is
    then smaller, never refilled with another class."""
    labels = np.asarray(labels)
    classes = [k for k in np.unique(labels) if (pos[labels == k]).any() or (neg[labels == k]).any()]
    if not classes:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    shares = [batch // len(classes) + (i < batch % len(classes)) for i in range(len(classes))]
    pos_out, neg_out = [], []
    for k, share in zip(classes, shares):
        mine = labels == k
        p, n = sample(pos & mine, neg & mine, share, fraction, rng)
        pos_out.append(p)
        neg_out.append(n)
    return np.sort(np.concatenate(pos_out)), np.sort(np.concatenate(neg_out))
