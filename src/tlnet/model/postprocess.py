"""From head outputs to boxes: RPN decoding, NMS and top K (the proposals), and the
refinement's decoding, NMS and score threshold (the detections). Numpy / torch on the CPU.
"""

from __future__ import annotations

import numpy as np
import torch
from torchvision.ops import box_iou, nms

from ..config import ModelConfig
from .anchors import bev_extents, decode_refine, decode_rpn, from_axis_aligned, to_axis_aligned


def nms_topk(boxes: torch.Tensor, scores: torch.Tensor, iou: float, k: int) -> torch.Tensor:
    """The first ``k`` boxes greedy NMS keeps, best first: ``nms(boxes, scores, iou)[:k]``.

    Whether greedy NMS keeps a box depends only on the boxes scored above it, so NMS of
    the best-scoring n boxes keeps the same leading boxes as NMS of all of them. Running it
    on a prefix that doubles until k boxes survive gives the same result without the
    quadratic cost of suppressing boxes that would never be reached.
    Equal scores are taken in index order (torchvision's own sort leaves ties unordered,
    and saturated scores of exactly 1.0 do occur), so the result is deterministic.
    boxes: (N, 4) x1, y1, x2, y2; scores: (N,). Returns indices into boxes.
    """
    order = torch.argsort(scores, descending=True, stable=True)
    if k <= 0 or len(order) == 0:
        return order[:0]
    n = min(len(order), max(4 * k, 64))
    while True:
        idx = order[:n]
        # ranks as scores: torchvision then visits the boxes exactly in `order`
        keep = nms(boxes[idx], torch.arange(n, 0, -1, dtype=boxes.dtype, device=boxes.device), iou)
        if len(keep) >= k or n == len(order):
            return idx[keep[:k]]
        n = min(2 * n, len(order))


def proposals(anchors: np.ndarray, logits: torch.Tensor, deltas: torch.Tensor, cfg: ModelConfig,
              labels: np.ndarray | None = None) -> tuple:
    """Decode RPN outputs of (A, 7) anchors, BEV NMS, top K, per class when ``labels`` (A,)
    gives the anchors' classes (K per class: a pedestrian's proposal inside a car's is not
    suppressed by it). Returns ((K, 7) boxes, (K,) scores, (K,) class indices)."""
    scores = torch.softmax(logits.detach().float(), dim=1)[:, 1].cpu()
    if labels is None or len(np.unique(labels)) <= 1:
        boxes, kept = _proposals_of(anchors, scores, deltas, cfg)
        return boxes, kept, np.full(len(boxes), 0 if labels is None or not len(labels) else labels[0], np.int64)
    out = []
    for k in np.unique(labels):
        rows = np.flatnonzero(labels == k)
        boxes, kept = _proposals_of(anchors[rows], scores[rows], deltas[torch.from_numpy(rows).to(deltas.device)], cfg)
        out.append((boxes, kept, np.full(len(boxes), k, np.int64)))
    return tuple(np.concatenate(parts) for parts in zip(*out))


def pre_nms_rows(logits: torch.Tensor, labels: np.ndarray | None, cfg: ModelConfig) -> np.ndarray:
    """The rows of (A, 2) RPN logits whose offsets :func:`proposals` decodes: each class's
    best ``rpn_pre_nms`` by score (sorted row indices). No other row's offsets are read, so
    the regression branch need not run on them."""
    scores = torch.softmax(logits.detach().float(), dim=1)[:, 1].cpu()
    if labels is None or len(np.unique(labels)) <= 1:
        return np.sort(_best(scores, cfg))
    return np.sort(np.concatenate([rows[_best(scores[rows], cfg)]
                                   for rows in (np.flatnonzero(labels == k) for k in np.unique(labels))]))


def _best(scores: torch.Tensor, cfg: ModelConfig) -> np.ndarray:
    # NMS is quadratic: run it on the best rpn_pre_nms boxes only (as Faster R-CNN); decoding
    # is row by row, so only those rows are decoded
    return torch.argsort(scores, descending=True, stable=True)[: cfg.rpn_pre_nms].numpy()


def _proposals_of(anchors: np.ndarray, scores: torch.Tensor, deltas: torch.Tensor, cfg: ModelConfig) -> tuple:
    pre = _best(scores, cfg)
    aa = decode_rpn(to_axis_aligned(anchors[pre]), deltas.detach()[torch.from_numpy(pre).to(deltas.device)]
                    .double().cpu().numpy())
    keep = nms_topk(torch.from_numpy(bev_extents(aa)).float(), scores[pre], cfg.rpn_nms_iou, cfg.rpn_topk).numpy()
    return from_axis_aligned(aa[keep]), scores.numpy()[pre[keep]]


def class_rows(x: torch.Tensor, labels, width: int) -> torch.Tensor:
    """Per-class outputs (N, C * width) -> (N, width), row i's block of class labels[i]."""
    if x.shape[1] == width:
        return x
    idx = torch.as_tensor(np.asarray(labels), dtype=torch.long, device=x.device)
    return x.reshape(len(x), x.shape[1] // width, width)[torch.arange(len(x), device=x.device), idx]


def detections(props: np.ndarray, cls: torch.Tensor, box: torch.Tensor, ori: torch.Tensor, cfg: ModelConfig) -> tuple:
    """Refinement outputs of (K, 7) proposals -> ((N, 7) boxes, (N,) float64 scores, (N,)
    class indices): for each class, its score, its box deltas, BEV NMS, top ``final_topk``
    and ``score_threshold``; the classes' detections are then ordered by score."""
    return select(*refined_boxes(props, cls, box, ori, cfg), cfg)


def refined_boxes(props: np.ndarray, cls: torch.Tensor, box: torch.Tensor, ori: torch.Tensor,
                  cfg: ModelConfig) -> tuple:
    """Every proposal decoded for every class, before any NMS: ((C * K, 7) boxes, (C * K,)
    float64 scores, (C * K,) class indices), class by class (C = number of classes). With
    ``cfg.class_assign == "best"`` only each proposal's most probable non-background class is
    kept: at most K rows, still class by class (ties go to the first class)."""
    probs = torch.softmax(cls, 1).cpu()
    best = probs[:, 1:].argmax(1).numpy() if cfg.class_assign == "best" else None
    out_boxes, out_scores, out_labels = [], [], []
    for k in range(probs.shape[1] - 1):
        mine = np.arange(len(props)) if best is None else np.flatnonzero(best == k)
        rows, idx = np.full(len(mine), k), torch.as_tensor(mine, device=box.device)
        deltas = torch.cat([class_rows(box[idx], rows, 6), class_rows(ori[idx], rows, 2)], 1).double().cpu().numpy()
        out_boxes.append(decode_refine(props[mine], deltas, cfg.orientation))
        out_scores.append(probs[mine, 1 + k].numpy().astype(np.float64))
        out_labels.append(rows.astype(np.int64))
    return tuple(np.concatenate(a) for a in (out_boxes, out_scores, out_labels))


def select(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, cfg: ModelConfig) -> tuple:
    """The detections among scored (N, 7) boxes of classes ``labels``: per class BEV NMS at
    ``final_nms_iou``, top ``final_topk`` and ``score_threshold``; then all classes ordered by
    score."""
    out_boxes, out_scores, out_labels = [], [], []
    for k in np.unique(labels):
        rows = np.flatnonzero(labels == k)
        b, s = boxes[rows], np.asarray(scores[rows], np.float64)
        keep = nms_topk(torch.from_numpy(bev_extents(to_axis_aligned(b))).float(), torch.from_numpy(s).float(),
                        cfg.final_nms_iou, cfg.final_topk).numpy()
        keep = keep[s[keep].astype(np.float32) >= cfg.score_threshold]  # as the float32 scores always were
        out_boxes.append(b[keep])
        out_scores.append(s[keep])
        out_labels.append(np.full(len(keep), k, np.int64))
    if not out_boxes:
        return np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64)
    boxes, scores, labels = (np.concatenate(a) for a in (out_boxes, out_scores, out_labels))
    if len(out_boxes) > 1:
        order = np.argsort(-scores, kind="stable")
        boxes, scores, labels = boxes[order], scores[order], labels[order]
    return boxes, scores, labels


def vote(kept: np.ndarray, boxes: np.ndarray, scores: np.ndarray, iou: float, min_score: float) -> np.ndarray:
    """Box voting: each of the (M, 7) ``kept`` boxes becomes the score-weighted mean (x, y, z,
    h, w, l) of the (N, 7) ``boxes`` (scores (N,)) scoring at least ``min_score`` whose
    axis-aligned BEV IoU with it is at least ``iou``; its heading stays its own (the mean of
    headings near t and t + pi is meaningless). A kept box is among ``boxes``, so it always
    votes for itself. Returns (M, 7)."""
    voters = np.flatnonzero(scores >= min_score)
    out = np.array(kept, dtype=np.float64, copy=True)
    if len(voters) == 0:
        return out
    ext = lambda b: torch.from_numpy(bev_extents(to_axis_aligned(b))).double()
    overlap = (box_iou(ext(kept), ext(boxes[voters])) >= iou).numpy()  # (M, V)
    w = overlap * scores[voters][None, :]
    total = w.sum(1, keepdims=True)
    has = total[:, 0] > 0
    out[has, :6] = (w @ boxes[voters, :6])[has] / total[has]
    return out


def class_vote(kept: np.ndarray, kept_labels: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
               labels: np.ndarray, iou: float) -> np.ndarray:
    """:func:`vote` per class: each of the (M, 7) ``kept`` boxes of classes (M,) becomes the
    score-weighted mean of the (N, 7) ``boxes`` (scores (N,), classes (N,)) of its own class
    that overlap it by ``iou``, every one of them voting whatever its score. Returns (M, 7)."""
    out = np.array(kept, dtype=np.float64, copy=True)
    for k in np.unique(kept_labels):
        rows, same = kept_labels == k, labels == k
        out[rows] = vote(out[rows], boxes[same], np.asarray(scores[same], np.float64), iou, -np.inf)
    return out


def rescore(scores: np.ndarray, contrast: np.ndarray, weight: float) -> np.ndarray:
    """Scores (N,) after the stereo depth alignment: score^(1 - weight) * contrast^weight, a
    weighted geometric mean, so on a score's scale (a product of two fractions would fall below
    any drawing threshold). Contrast is floored at 1e-3: the order is kept among boxes without a
    usable cost curve (contrast 0)."""
    return np.asarray(scores, np.float64) ** (1.0 - weight) * np.maximum(contrast, 1e-3) ** weight


def after_alignment(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, nms_iou: float,
                    vote_iou: float) -> tuple:
    """What follows the stereo depth alignment of (N, 7) boxes (scores and classes (N,)): BEV NMS
    once more, per class at ``nms_iou`` (1: none, every box by score), then, where ``vote_iou``
    > 0, box voting by all the aligned boxes, the suppressed ones too (they met the kept one
    where the object is; :func:`class_vote`). Returns ((M,) indices of the kept boxes, best
    first, (M, 7) their boxes after the vote)."""
    order = class_nms(boxes, scores, labels, nms_iou) if nms_iou < 1 else np.argsort(-scores, kind="stable")
    kept = boxes[order]
    if vote_iou > 0:
        kept = class_vote(kept, labels[order], boxes, scores, labels, vote_iou)
    return order, kept


def class_nms(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, iou: float) -> np.ndarray:
    """Indices of (N, 7) boxes kept by greedy BEV NMS (axis-aligned extents, as the final NMS
    of :func:`detections`) at ``iou``, per class, best score first."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    keep = []
    for k in np.unique(labels):
        rows = np.flatnonzero(labels == k)
        extents = torch.from_numpy(bev_extents(to_axis_aligned(boxes[rows]))).float()
        keep.append(rows[nms_topk(extents, torch.from_numpy(np.asarray(scores[rows], np.float64)), iou,
                                  len(rows)).numpy()])
    keep = np.concatenate(keep)
    return keep[np.argsort(-np.asarray(scores)[keep], kind="stable")]
