"""Network inputs: one frame's images and calibration (:class:`FrameInput`), the
training augmentation (horizontal flip), and the training targets of a frame.

A batch is a list of FrameInputs. :func:`stack_images` puts all its images into one
tensor for the backbone: frame ``i``'s left image at index ``i * V`` and, in stereo, its
right image at ``i * V + 1`` (V images per frame: 1 mono, 2 stereo). The RoIs of
frame ``i`` carry those batch indices (:meth:`tlnet.model.detector.TLNet.project_rois`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..config import ModelConfig
from ..geometry import mirror_boxes, mirror_plane, mirror_projection, project_box3d_to_2d


@dataclass
class FrameInput:
    """One preprocessed frame.

    images: (1, 3, H_in, W_in) left, or (2, 3, H_in, W_in) left+right, mean-subtracted.
    P2, P3: (3, 4) projections in original-image pixels (P3 None in mono).
    image_size: (width, height) of the original left image.
    plane: (4,) ground plane. gt_boxes: (G, 7) boxes of the detected classes; gt_box2d: (G, 4);
    gt_labels: (G,) index of each box's class in ``cfg.classes`` (None: all the first class)
    (what the loader read; training turns them into :class:`Targets`).
    """

    images: torch.Tensor
    P2: np.ndarray
    P3: np.ndarray | None
    image_size: tuple
    plane: np.ndarray
    gt_boxes: np.ndarray
    gt_box2d: np.ndarray
    frame_id: str = ""
    flipped: bool = False
    gt_labels: np.ndarray | None = None

    def flip(self) -> FrameInput:
        """The horizontally mirrored frame (training augmentation).

        The scene is mirrored in x = 0 and both images are flipped. In stereo the flipped
        right image becomes the new left one (its camera is now the left camera), so the
        pair is swapped and P2/P3 exchange roles; the baseline and the sign of the
        disparity are unchanged. Mirroring twice gives the original frame back.
        """
        width = self.image_size[0]
        boxes = mirror_boxes(self.gt_boxes)
        if self.P3 is None:
            P2, P3, images = mirror_projection(self.P2, width), None, self.images.flip(-1)
            box2d = self.gt_box2d.copy()
            box2d[:, [0, 2]] = (width - 1.0) - self.gt_box2d[:, [2, 0]]
        else:
            P2, P3 = mirror_projection(self.P3, width), mirror_projection(self.P2, width)
            images = self.images.flip(-1)[[1, 0]]
            box2d = project_box3d_to_2d(boxes, P2, self.image_size)[0] if len(boxes) else self.gt_box2d.copy()
        return FrameInput(images, P2, P3, self.image_size, mirror_plane(self.plane), boxes, box2d, self.frame_id,
                          not self.flipped, self.gt_labels)


@dataclass
class Targets:
    """What the losses of one frame need besides its FrameInput.

    boxes: (G, 7) ground-truth 3D boxes, box2d: (G, 4) their 2D boxes (original pixels);
    labels: (G,) their class indices into ``cfg.classes``; rng: the generator of this frame's random draws (anchor and proposal sampling, depth
    jitter), keyed by the frame's place in the step's global batch so that the draws do not
    depend on how the batch is split over processes.
    """

    boxes: np.ndarray
    box2d: np.ndarray
    rng: np.random.Generator
    labels: np.ndarray | None = None

    def __post_init__(self):
        if self.labels is None:
            self.labels = np.zeros(len(self.boxes), np.int64)

    @classmethod
    def of(cls, inp: FrameInput, rng: np.random.Generator) -> Targets:
        return cls(inp.gt_boxes, inp.gt_box2d, rng, inp.gt_labels)


def to_input_coords(u, scale, pixel_centres: bool = True):
    """Original-image pixel coordinates -> the network input's continuous coordinates.

    A projection (and a KITTI 2D box) puts pixel j's centre at u = j; RoIAlign with
    ``aligned=True``, and the pool5 grid, put input pixel j over [j, j + 1), its centre at
    j + 0.5. The resize (:func:`preprocess`, half-pixel centres) maps original pixel j onto
    input [j * s, (j + 1) * s), so u goes to (u + 0.5) * s. ``pixel_centres=False`` is the
    mapping u * s of checkpoints of format 1 (:data:`tlnet.checkpoint.FORMATS`), which sits
    every coordinate 0.5 * s input pixels low. ``u`` and ``scale`` broadcast (numpy or torch)."""
    return (u + 0.5) * scale if pixel_centres else u * scale


def preprocess(image: np.ndarray, cfg: ModelConfig) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, H_in, W_in) float32 resized and mean-subtracted."""
    t = torch.from_numpy(np.array(image, dtype=np.uint8, copy=True)).permute(2, 0, 1).float()[None]
    t = F.interpolate(t, size=(cfg.image_height, cfg.image_width), mode="bilinear", align_corners=False,
                      antialias=True)
    mean = torch.tensor(cfg.pixel_mean, dtype=torch.float32).view(1, 3, 1, 1)
    return (t - mean)[0]


def make_input(frame, cfg: ModelConfig) -> FrameInput:
    """FrameInput from a :class:`tlnet.data.dataset.Frame` (labels filtered to cfg.classes)."""
    imgs = [preprocess(frame.left, cfg)]
    if cfg.mode == "stereo":
        imgs.append(preprocess(frame.right, cfg))
    gt = frame.labels.of_type(*cfg.classes)
    labels = np.array([list(cfg.classes).index(t) for t in gt.types], dtype=np.int64)
    return FrameInput(torch.stack(imgs), frame.P2, frame.P3 if cfg.mode == "stereo" else None, frame.image_size,
                      frame.plane, gt.boxes, gt.box2d, frame.frame_id, gt_labels=labels)


def stack_images(frames: list) -> torch.Tensor:
    """(sum of V, 3, H_in, W_in): every frame's images, frame by frame (layout in the module
    docstring). All frames must have the same input size and number of views."""
    shapes = {tuple(f.images.shape) for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"frames of one batch must have equal image tensors, got shapes {sorted(shapes)}")
    return frames[0].images if len(frames) == 1 else torch.cat([f.images for f in frames])
