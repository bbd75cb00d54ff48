"""The RPN and refinement heads: fully connected layers on fused RoI features."""

from __future__ import annotations

import torch
from torch import nn

GEOMETRY_FEATURES = 6  # the width of box_geometry's rows


def _mlp(cin, width, layers, dropout):
    mods = []
    for _ in range(layers):
        mods += [nn.Linear(cin, width), nn.ReLU(inplace=True), nn.Dropout(dropout)]
        cin = width
    return nn.Sequential(*mods)


class RPNHead(nn.Module):
    """Objectness (2 logits) and anchor offsets (dC, dS: 6 values) from a fused RoI.

    Separate two-layer branches for classification and regression, as the official code.
    """

    def __init__(self, in_features: int, width: int = 256, dropout: float = 0.5):
        super().__init__()
        self.cls = nn.Sequential(_mlp(in_features, width, 2, dropout), nn.Linear(width, 2))
        self.reg = nn.Sequential(_mlp(in_features, width, 2, dropout), nn.Linear(width, 6))
        _init(self)

    def forward(self, x):
        x = x.flatten(1)
        return self.cls(x), self.reg(x)

    def logits(self, x):
        """The classification branch alone: (A, 2) logits."""
        return (self.cls(x.flatten(1)),)

    def offsets(self, x):
        """The regression branch alone: (A, 6) offsets."""
        return (self.reg(x.flatten(1)),)


def box_geometry(boxes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """(N, GEOMETRY_FEATURES) float32: what a square RoI crop no longer shows of a box.

    boxes: (N, 7) KITTI boxes (x, y, z, h, w, l, ry), metres (:mod:`tlnet.geometry.boxes`);
    rois: (N, 5) their left-view RoIs (batch index, x1, y1, x2, y2) in input pixels.
    Columns: log h, log w, log l (metres), log(z / 20 m), log(RoI width / 64 px),
    log(RoI height / 64 px). For a car at 20 m in the ``cpu`` preset's input they are about
    0.41, 0.47, 1.36, 0, 0.43, -0.50: one scale for all, like the crops' activations. The
    horizontal-flip augmentation leaves them unchanged in mono; in stereo its left view is the
    mirrored right camera, whose RoI is a few per cent wider or narrower. Sizes below 1 cm or
    1 px, and depths below 0.5 m, are clamped, so degenerate boxes give finite values.
    """
    b = boxes.double()
    wh = (rois[:, 3:5] - rois[:, 1:3]).double()
    cols = [b[:, 3:6].clamp(min=0.01).log(), (b[:, 2:3].clamp(min=0.5) / 20.0).log(),
            (wh.clamp(min=1.0) / 64.0).log()]
    return torch.cat(cols, dim=1).float()


class RefineHead(nn.Module):
    """Class logits (background + C classes), box offsets (dC, dS: 6 per class) and
    orientation vector (2 per class). ``extra`` more inputs (:func:`box_geometry`) join the
    flattened crops when given to :meth:`forward`."""

    def __init__(self, in_features: int, num_classes: int = 1, width: int = 2048, layers: int = 3,
                 dropout: float = 0.5, extra: int = 0):
        super().__init__()
        self.extra = extra
        self.trunk = _mlp(in_features + extra, width, layers, dropout)
        self.cls = nn.Linear(width, num_classes + 1)
        # per class: (dC, dS) and the orientation vector of each class (one block of 6 and 2
        # values per class; one class keeps the single-class layout)
        self.box = nn.Linear(width, 6 * num_classes)
        self.ori = nn.Linear(width, 2 * num_classes)
        _init(self)

    def forward(self, x, extra=None):
        x = x.flatten(1)
        given = 0 if extra is None else extra.shape[1]
        if given != self.extra:
            raise ValueError(f"this refinement head reads {self.extra} geometry inputs per box "
                             f"(model.refine_geometry), got {given}")
        if self.extra:
            x = torch.cat([x, extra.to(x)], dim=1)  # the crops first, the geometry last
        h = self.trunk(x)
        return self.cls(h), self.box(h), self.ori(h)


def _init(module):
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
