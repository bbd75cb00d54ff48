"""The training losses of one frame's heads (float32).

Loss weights: the official code weights the RPN regression by 5; the refinement terms
are kept at comparable scale. A batch of several frames averages each term over its
frames (:meth:`tlnet.model.detector.TLNet.forward`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

RPN_REG_WEIGHT = 5.0
REFINE_BOX_WEIGHT = 2.0
REFINE_ORI_WEIGHT = 1.0
SMOOTH_L1_BETA = 0.1

LOSS_NAMES = ("objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box", "refine_ori")


def balanced_ce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy averaged over positives (labels > 0) and over negatives (0) separately,
    then summed (the official code's loss): a batch with few positives still learns them."""
    ce = F.cross_entropy(logits, labels, reduction="none")
    pos = labels > 0
    loss = ce[~pos].mean() if (~pos).any() else ce.sum() * 0
    if not pos.any():
        return loss
    return loss + ce[pos].mean()


def smooth_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Smooth L1 summed over a row's values, averaged over rows."""
    return F.smooth_l1_loss(pred, target, beta=SMOOTH_L1_BETA, reduction="none").sum(dim=1).mean()


def objectness_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Front-view objectness: logits (2, h, w), target (h, w) long of 1 (object) or 0
    (background). Foreground and background cells weigh the same whatever their counts."""
    t = target.reshape(-1)
    ce = F.cross_entropy(logits.permute(1, 2, 0).reshape(-1, 2), t, reduction="none")
    fg, bg = t == 1, t == 0
    loss = ce[bg].mean() if bg.any() else ce.sum() * 0
    if fg.any():
        loss = loss + ce[fg].mean()
    return loss
