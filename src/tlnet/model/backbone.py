"""VGG-16-style backbone (no FC layers) with a feature-pyramid decoder.

One instance serves both images in stereo mode: left and right go through it as a
batch of 2 (shared weights, and BatchNorm statistics over both views).

BatchNorm (the official code's variant, ``model.batchnorm``) normalises with the
statistics of each frame's own images, whatever the batch: a batch of F frames is
normalised as F separate batches of 1 (mono) or 2 (stereo) images. Why per frame: the
model always uses batch statistics (running averages broke inference with the paper's
batch of 1), and inference sees one frame, so training must too; and a frame's features
then do not depend on which other frames share its step, or on how a step's frames are
split over DistributedDataParallel processes, so no SyncBatchNorm is needed and 2
processes x 1 frame compute exactly what 1 process x 2 frames does.

Outputs for an input of H x W (multiples of 32):

* ``pool5``: (B, C5, H/32, W/32) — feeds the front-view objectness head;
* ``features``: (B, pyramid_channels, H, W) — conv4 upsampled back to the input
  resolution through transposed convolutions fused with conv3, conv2, conv1
  (the paper's "feature pyramid from conv4"); the RoI stages crop from it.
"""

from __future__ import annotations

import torch
from torch import nn


class FrameBatchNorm(nn.BatchNorm2d):
    """BatchNorm2d with batch statistics of each frame's ``images_per_frame`` images.

    Batch statistics in training *and* inference: with batch size 1 (the paper's) the
    running averages drift from the per-image statistics the heads were trained on, which
    broke inference. For stereo a frame is the left/right pair
    in both cases, so training and inference see the same statistics. A batch of F frames
    (F * images_per_frame images, frame by frame) gets each frame's statistics; a batch of
    one frame runs the library's BatchNorm. Same parameters (and state_dict keys) as
    ``nn.BatchNorm2d(channels, track_running_stats=False)``.
    """

    def __init__(self, channels: int, images_per_frame: int = 1):
        super().__init__(channels, track_running_stats=False)
        self.images_per_frame = images_per_frame

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = self.images_per_frame
        n, c, h, w = x.shape
        if n <= g:
            return super().forward(x)
        if n % g:
            raise ValueError(f"a batch of {n} images is not whole frames of {g}")
        # the library's BatchNorm on each frame's images, joined again: measured 5x faster forward
        # and 1.4x backward on the CPU than per-frame statistics computed by hand, and it keeps
        # NHWC (a fold of the frames into the channel axis would not)
        return torch.cat([nn.BatchNorm2d.forward(self, part) for part in x.split(g)])


def _conv(cin, cout, bn, images_per_frame=1):
    layers = [nn.Conv2d(cin, cout, 3, padding=1, bias=not bn)]
    if bn:
        layers.append(FrameBatchNorm(cout, images_per_frame))
    layers.append(nn.ReLU(inplace=True))
    return layers


class VGGPyramid(nn.Module):
    def __init__(self, widths=(64, 128, 256, 512, 512), convs_per_block=(2, 2, 3, 3, 3), batchnorm=False,
                 pyramid_channels=32, images_per_frame=1):
        super().__init__()
        self.blocks = nn.ModuleList()
        cin = 3
        for width, n in zip(widths, convs_per_block):
            layers = []
            for _ in range(n):
                layers += _conv(cin, width, batchnorm, images_per_frame)
                cin = width
            self.blocks.append(nn.Sequential(*layers))
        self.pool = nn.MaxPool2d(2, 2)
        w1, w2, w3, w4, _ = widths
        p = pyramid_channels
        # decoder: conv4 (1/8) -> 1/4 (+conv3) -> 1/2 (+conv2) -> 1/1 (+conv1)
        self.up3 = nn.ConvTranspose2d(w4, 2 * p, 3, stride=2, padding=1, output_padding=1)
        self.fuse3 = nn.Sequential(*_conv(w3 + 2 * p, 2 * p, batchnorm, images_per_frame))
        self.up2 = nn.ConvTranspose2d(2 * p, p, 3, stride=2, padding=1, output_padding=1)
        self.fuse2 = nn.Sequential(*_conv(w2 + p, p, batchnorm, images_per_frame))
        self.up1 = nn.ConvTranspose2d(p, p, 3, stride=2, padding=1, output_padding=1)
        self.fuse1 = nn.Sequential(*_conv(w1 + p, p, batchnorm, images_per_frame))
        self.out_channels = p
        self.pool5_channels = widths[4]
        for mod in self.modules():
            if isinstance(mod, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(mod.weight)  # paper: Xavier, no pretrained weights
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)

    def forward(self, images: torch.Tensor):
        """images: (F * images_per_frame, 3, H, W) mean-subtracted, frame by frame.
        Returns (pool5, features)."""
        c1 = self.blocks[0](images)
        c2 = self.blocks[1](self.pool(c1))
        c3 = self.blocks[2](self.pool(c2))
        c4 = self.blocks[3](self.pool(c3))
        c5 = self.blocks[4](self.pool(c4))
        pool5 = self.pool(c5)
        x = self.fuse3(torch.cat([c3, torch.relu(self.up3(c4))], 1))
        x = self.fuse2(torch.cat([c2, torch.relu(self.up2(x))], 1))
        x = self.fuse1(torch.cat([c1, torch.relu(self.up1(x))], 1))
        return pool5, x
