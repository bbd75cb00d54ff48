"""The RPN and refinement heads: fully connected layers on fused RoI features."""

from __future__ import annotations

from torch import nn


def _mlp(cin, width, layers, dropout):
    mods = []
    for _ in range(layers):
        mods += [nn.Linear(cin, width), nn.ReLU(inplace=True), nn.Dropout(dropout)]
        cin = width
    return nn.Sequential(*mods)


class RPNHead(nn.Module):
    """Objectness (2 logits) and anchor offsets (dC, dS: 6 values) from a fused RoI, once
    per anchor class with ``outputs`` > 1 (blocks of 2 and 6 values, class after class).

    Separate two-layer branches for classification and regression, as the official code.
    """

    def __init__(self, in_features: int, width: int = 256, dropout: float = 0.5, outputs: int = 1):
        super().__init__()
        self.cls = nn.Sequential(_mlp(in_features, width, 2, dropout), nn.Linear(width, 2 * outputs))
        self.reg = nn.Sequential(_mlp(in_features, width, 2, dropout), nn.Linear(width, 6 * outputs))
        _init(self)

    def forward(self, x):
        x = x.flatten(1)
        return self.cls(x), self.reg(x)


class RefineHead(nn.Module):
    """Class logits (background + C classes), box offsets (dC, dS: 6 per class) and
    orientation vector (2 per class)."""

    def __init__(self, in_features: int, num_classes: int = 1, width: int = 2048, layers: int = 3,
                 dropout: float = 0.5):
        super().__init__()
        self.trunk = _mlp(in_features, width, layers, dropout)
        self.cls = nn.Linear(width, num_classes + 1)
        # per class: (dC, dS) and the orientation vector of each class (one block of 6 and 2
        # values per class; one class keeps the single-class layout)
        self.box = nn.Linear(width, 6 * num_classes)
        self.ori = nn.Linear(width, 2 * num_classes)
        _init(self)

    def forward(self, x):
        h = self.trunk(x.flatten(1))
        return self.cls(h), self.box(h), self.ori(h)


def _init(module):
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
