"""TLNet's left/right coherence reweighting, and the fusion ablations.

For an RoI pair cropped from the left and right feature maps at the projections of the
same 3D anchor, channel i gets the coherence score (paper, Eq. 1)::

    s_i = cos(F_l_i, F_r_i) = <F_l_i, F_r_i> / (||F_l_i|| * ||F_r_i||)

over the flattened H x W RoI map, and the fused feature is ``s_i F_l_i + s_i F_r_i``
(Eq. 2 followed by element-wise addition). The score is a function of the features
only: reweighting adds no parameters.

Conventions:

* A channel that is all zero in either view carries no evidence of agreement, so its
  score is defined as 0 (the fused channel is then 0 too).
* ``variant="official"`` scores as the official code: each channel is mean-centred over
  the RoI before the cosine (a Pearson correlation) and the score is clamped at 0. (Its
  refinement stage adds the epsilon to every element before the norm; that quirk is not
  copied.)
* ``maps="official"`` (with reweighting) scales what the official graph feeds its heads
  instead of the raw features: the mean-centred maps, in the RPN also divided by their
  L2 norm per channel. Its mean of the two views instead of their sum is a constant
  factor of 2 and is not copied.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

FUSIONS = ("reweight", "add", "concat")


def coherence_scores(left: torch.Tensor, right: torch.Tensor, variant: str = "cosine", eps: float = 1e-12):
    """Per-channel coherence of RoI pairs.

    Args:
        left, right: (K, C, H, W) RoI features of the same K anchors in the two views.
        variant: "cosine" (paper) or "official" (mean-centred, clamped at 0).

    Returns:
        (K, C) scores in [-1, 1] ([0, 1] for non-negative features or "official").
    """
    # at least float32 whatever the network's precision: the score's small differences carry depth
    wide = (torch.float32, torch.float64)
    a = left.flatten(2) if left.dtype in wide else left.flatten(2).float()
    b = right.flatten(2) if right.dtype in wide else right.flatten(2).float()
    if variant == "official":
        a = a - a.mean(dim=2, keepdim=True)
        b = b - b.mean(dim=2, keepdim=True)
    elif variant != "cosine":
        raise ValueError(f"unknown coherence variant {variant!r}")
    dot = (a * b).sum(dim=2)
    norm = a.norm(dim=2) * b.norm(dim=2)
    # a channel that is zero in either view has no direction: score 0 by definition
    s = torch.where(norm > eps, dot / norm.clamp_min(eps), torch.zeros_like(dot))
    return s.clamp_min(0.0) if variant == "official" else s


def _official_maps(x: torch.Tensor, unit_norm: bool, eps: float = 1e-7) -> torch.Tensor:
    """Per-RoI, per-channel mean-centred maps (unit L2 norm too when ``unit_norm``)."""
    x = x - x.mean(dim=(2, 3), keepdim=True)
    if unit_norm:
        x = x / (x.flatten(2).norm(dim=2)[:, :, None, None] + eps)
    return x


def fuse(left: torch.Tensor, right: torch.Tensor, method: str = "reweight", variant: str = "cosine",
         pool: int = 1, maps: str = "raw", rpn: bool = False):
    """Fuse RoI pairs (K, C, H, W): "reweight" (TLNet), "add", or "concat" (-> 2C channels).

    ``maps`` ("raw" | "official") and ``rpn`` only matter for reweighting: with
    ``maps="official"`` the official RPN's unit-norm maps (``rpn``) or its refinement
    stage's mean-centred ones are reweighted instead of the raw features.

    ``pool > 1``: the crops are ``pool`` times finer than the head's input; the coherence
    is measured on the fine crops (the official code crops 16x16 / 32x32 for the 5x5 / 7x7
    heads), then both views are average-pooled by ``pool`` before fusing. Since s_i is
    constant over a channel, ``s_i * pool(F_l_i + F_r_i) = pool(s_i F_l_i + s_i F_r_i)``.
    Returns (K, C or 2C, H / pool, W / pool).
    """
    s = coherence_scores(left, right, variant)[:, :, None, None] if method == "reweight" else None
    if maps not in ("raw", "official"):
        raise ValueError(f"unknown fused maps {maps!r} (raw or official)")
    if s is not None and maps == "official":
        left, right = _official_maps(left, rpn), _official_maps(right, rpn)
    if pool > 1:
        left, right = F.avg_pool2d(left, pool), F.avg_pool2d(right, pool)
    if method == "reweight":
        return s * (left + right)  # = s F_l + s F_r with one multiplication
    if method == "add":
        return left + right
    if method == "concat":
        return torch.cat([left, right], dim=1)
    raise ValueError(f"unknown fusion {method!r} (valid: {', '.join(FUSIONS)})")


def fused_channels(channels: int, method: str) -> int:
    """Channels after :func:`fuse`."""
    return 2 * channels if method == "concat" else channels
