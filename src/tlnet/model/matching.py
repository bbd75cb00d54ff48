"""Target assignment for both box stages: which boxes are positives or negatives of
which ground truth (one matcher), the balanced sample that trains a head (one sampler),
and the training-only boxes the refinement learns from (ground truths slid in depth).

The RPN matches anchors and the refinement matches proposals the same way: axis-aligned
bird's-eye-view IoU with the ground truth turned to the nearest axis (the official code's
"ortho-rotated" boxes). Everything is numpy on the CPU: a few thousand boxes x G. The
functions that take a :class:`~tlnet.config.ModelConfig` read their thresholds and batch
sizes from it; :class:`tlnet.model.detector.TLNet` calls them in its training step.
"""

from __future__ import annotations

import numpy as np

from ..config import ModelConfig
from ..geometry import slide_along_ray
from .anchors import iou_bev_axis_aligned, to_axis_aligned


def match(boxes: np.ndarray, gt: np.ndarray, pos_iou, neg_iou, keep_best: bool = False,
          box_labels=None, gt_labels=None) -> tuple:
    """Assign (N, 7) boxes to (G, 7) ground truths by axis-aligned BEV IoU.

    Returns (pos (N,) bool, neg (N,) bool, best (N,) index of each box's best ground truth).
    pos: IoU >= pos_iou; neg: IoU < neg_iou and not positive; boxes in between are neither.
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
    pos = max_iou >= pos_iou
    if keep_best:
        top = iou.argmax(axis=0)
        pos[top[iou[top, np.arange(len(gt))] > 0]] = True
    neg = (max_iou < neg_iou) & ~pos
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


# ------------------------------------------------------------------ the two stages' targets

def rpn_targets(cfg: ModelConfig, anchors: np.ndarray, anchor_labels: np.ndarray, gt: np.ndarray,
                gt_labels: np.ndarray) -> tuple:
    """The RPN's targets of (A, 7) anchors of classes (A,) against (G, 7) ground truths of
    classes (G,): :func:`match`'s (pos, neg, best). An anchor learns the objects of its own
    class (its size is that class's mean); each object keeps its best anchor."""
    return match(anchors, gt, cfg.rpn_pos_iou, cfg.rpn_neg_iou, keep_best=True,
                 box_labels=anchor_labels, gt_labels=gt_labels)


def sample_rpn(cfg: ModelConfig, pos: np.ndarray, neg: np.ndarray, anchor_labels: np.ndarray, rng) -> tuple:
    """The RPN's training mini-batch among (A,) anchors: (positive indices, negative
    indices), per class where ``rpn_sample_per_class`` holds and the model has several."""
    if cfg.rpn_sample_per_class and len(cfg.classes) > 1:
        return sample_per_class(pos, neg, anchor_labels, cfg.rpn_batch, cfg.rpn_pos_fraction, rng)
    return sample(pos, neg, cfg.rpn_batch, cfg.rpn_pos_fraction, rng)


def refine_targets(cfg: ModelConfig, props: np.ndarray, gt: np.ndarray) -> tuple:
    """The refinement's training boxes and targets: the (K, 7) RPN proposals, then the (G, 7)
    ground truths (``add_gt_proposals``), matched to the ground truth of any class (the
    refinement tells which it is).

    Returns (boxes (N, 7), pos (N,), neg (N,), best (N,)), as :func:`match`."""
    if cfg.add_gt_proposals and len(gt):
        props = np.concatenate([props, gt], axis=0)
    return (props, *match(props, gt, cfg.refine_pos_iou, cfg.refine_neg_iou))


def depth_jitter(cfg: ModelConfig, gt: np.ndarray, P2: np.ndarray, rng: np.random.Generator) -> tuple:
    """Training proposals that are ground truths at the wrong depth: ``refine_jitter_copies``
    per (G, 7) box, slid along the left camera's ray (P2, 3x4; the box looks the same in the
    left image) by a depth uniform in +-``refine_depth_jitter`` m, kept in front of the camera.

    Why: proposals of IoU >= ``refine_pos_iou`` are at most a few tenths of a metre off in
    depth, so without these the box regression learns no depth correction.
    Returns ((G * copies, 7) boxes, (G * copies,) index of each one's ground truth)."""
    k = cfg.refine_jitter_copies
    if k == 0 or cfg.refine_depth_jitter <= 0 or len(gt) == 0:
        return np.zeros((0, 7)), np.zeros(0, np.int64)
    src = np.repeat(np.arange(len(gt)), k)
    dz = rng.uniform(-cfg.refine_depth_jitter, cfg.refine_depth_jitter, len(src))
    dz = np.maximum(dz, cfg.anchor_min_depth - gt[src, 2])  # never behind the nearest anchor depth
    return slide_along_ray(gt[src], P2, dz), src
