"""From head outputs to boxes: RPN decoding, NMS and top K (the proposals), and the
refinement's decoding, NMS and score threshold (the detections). Numpy / torch on the CPU.
"""

from __future__ import annotations

import numpy as np
import torch
from torchvision.ops import nms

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


def proposals(anchors: np.ndarray, logits: torch.Tensor, deltas: torch.Tensor, cfg: ModelConfig) -> tuple:
    """Decode RPN outputs of (A, 7) anchors, BEV NMS, top K. Returns ((K, 7) boxes, (K,) scores)."""
    scores = torch.softmax(logits.detach().float(), dim=1)[:, 1].cpu()
    # NMS is quadratic: run it on the best rpn_pre_nms boxes only (as Faster R-CNN); decoding
    # is row by row, so only those rows are decoded
    pre = torch.argsort(scores, descending=True, stable=True)[: cfg.rpn_pre_nms].numpy()
    aa = decode_rpn(to_axis_aligned(anchors[pre]), deltas.detach()[torch.from_numpy(pre).to(deltas.device)]
                    .double().cpu().numpy())
    keep = nms_topk(torch.from_numpy(bev_extents(aa)).float(), scores[pre], cfg.rpn_nms_iou, cfg.rpn_topk).numpy()
    return from_axis_aligned(aa[keep]), scores.numpy()[pre[keep]]


def detections(props: np.ndarray, cls: torch.Tensor, box: torch.Tensor, ori: torch.Tensor, cfg: ModelConfig) -> tuple:
    """Refinement outputs of (K, 7) proposals -> ((N, 7) boxes, (N,) float64 scores) after
    decoding, BEV NMS, top ``final_topk`` and ``score_threshold``."""
    scores = torch.softmax(cls, 1)[:, 1].cpu()
    deltas = torch.cat([box, ori], 1).double().cpu().numpy()
    boxes = decode_refine(props, deltas, cfg.orientation)
    keep = nms_topk(torch.from_numpy(bev_extents(to_axis_aligned(boxes))).float(), scores, cfg.final_nms_iou,
                    cfg.final_topk).numpy()
    keep = keep[scores.numpy()[keep] >= cfg.score_threshold]
    return boxes[keep], scores.numpy()[keep].astype(np.float64)
