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
# the direction logit of the "axis" orientation encoding, against its axis vector (not tuned)
REFINE_DIR_WEIGHT = 0.5
SMOOTH_L1_BETA = 0.1

LOSS_NAMES = ("objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box", "refine_ori")


def balanced_ce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy averaged over positives and over negatives separately, then summed
    (the official code's loss): a batch with few positives still learns them."""
    ce = F.cross_entropy(logits, labels, reduction="none")
    pos = labels > 0
    loss = ce[~pos].mean() if (~pos).any() else ce.sum() * 0
    return loss + ce[pos].mean() if pos.any() else loss


def smooth_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Smooth L1 summed over a row's values, averaged over rows."""
    return F.smooth_l1_loss(pred, target, beta=SMOOTH_L1_BETA, reduction="none").sum(dim=1).mean()


def orientation_loss(pred: torch.Tensor, target: torch.Tensor, encoding: str = "vector") -> torch.Tensor:
    """Heading loss of (N, W) outputs against (N, W) targets (:func:`tlnet.model.anchors.encode_refine`):
    ``vector``: smooth L1 of (cos t, sin t); ``axis``: smooth L1 of (cos 2t, sin 2t) plus
    ``REFINE_DIR_WEIGHT`` times the binary cross-entropy of the direction logit."""
    if encoding == "vector":
        return smooth_l1(pred, target)
    return smooth_l1(pred[:, :2], target[:, :2]) + \
        REFINE_DIR_WEIGHT * F.binary_cross_entropy_with_logits(pred[:, 2], target[:, 2])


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
