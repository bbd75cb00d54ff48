"""The detector: backbone -> front-view objectness -> 3D anchors -> 3D RPN -> refinement.

``TLNet(cfg)`` is the monocular baseline when ``cfg.mode == "mono"`` and TLNet when
``"stereo"``: the only difference is that stereo runs both images through the shared
backbone, crops every anchor/proposal RoI from both views (projected with P2 and P3) and
fuses each pair with :func:`tlnet.model.coherence.fuse` before the heads. Everything else
(targets, losses, decoding) is shared.

The data flow, module by module: :mod:`.inputs` (preprocessing, flip, targets) ->
:mod:`.backbone` -> :mod:`.anchors` (anchor pools, encodings) -> :mod:`.matching` (one
matcher and sampler for both stages) -> :mod:`.coherence` (stereo fusion) -> :mod:`.heads`
-> :mod:`.losses` (training) or :mod:`.postprocess` (decoding, NMS).

``model(frames, targets, stage=...)`` in training mode returns the losses of a batch of
frames (each term averaged over the frames), in eval mode the detections of each frame:
torchvision's convention, so DistributedDataParallel can wrap the model. The backbone runs
all images of the batch at once; the box stages run frame by frame, each on its own views
of the batch's maps (``split``, no copy). :meth:`TLNet.project_rois` can also address a
frame's views in the whole batch's maps (``first``).

Geometry and target assignment run in numpy (float64) on the CPU, except the projection
of the anchors into the views (torch, float64, on the model's device: tens of thousands
of boxes a frame). The CNN and the heads run on the model's device in the precision set
by :meth:`TLNet.set_precision` (:mod:`tlnet.model.precision`); RoIAlign, the coherence
s_i and the losses stay float32.
"""

from __future__ import annotations

from collections import OrderedDict
from contextlib import nullcontext

import numpy as np
import torch
from torch import nn

from ..config import ModelConfig, class_anchor_cap, class_sizes, class_stride
from ..geometry import project_box3d_to_2d_torch
from . import precision as amp
from .alignment import align_depth, surface_fractions
from .anchors import (anchor_grid, centre_cells, encode_refine, encode_rpn, frame_anchors, objectness_targets,
                      to_axis_aligned)
from .backbone import VGGPyramid
from .coherence import fuse, fused_channels
from .heads import GEOMETRY_FEATURES, RefineHead, RPNHead, box_geometry
from .inputs import FrameInput, Targets, make_input, preprocess, stack_images, to_input_coords
from .losses import REFINE_BOX_WEIGHT, REFINE_ORI_WEIGHT, RPN_REG_WEIGHT, balanced_ce, smooth_l1
from .losses import objectness_loss as _objectness_loss
from .matching import depth_jitter, refine_targets, rpn_targets, sample, sample_rpn
from .postprocess import (after_alignment, class_rows, nms_topk, pre_nms_rows, proposals, refined_boxes, rescore,
                          select)
from .roialign import prepare, roi_align

CELL = 32  # pool5 stride in input pixels

__all__ = ["CELL", "FrameInput", "TLNet", "Targets", "grow_rois", "make_input", "nms_topk", "preprocess"]


def grow_rois(rois: torch.Tensor, factor: float) -> torch.Tensor:
    """(..., 5) RoIs (batch index, x1, y1, x2, y2) grown ``factor`` times in width and height
    about their centres; the batch index is kept. Pure. Where a grown RoI leaves the map,
    RoIAlign reads zeros for samples more than a pixel outside it."""
    centre = (rois[..., 1:3] + rois[..., 3:5]) / 2
    half = (rois[..., 3:5] - rois[..., 1:3]) * (factor / 2)
    return torch.cat([rois[..., :1], centre - half, centre + half], dim=-1)


class TLNet(nn.Module):
    def __init__(self, cfg: ModelConfig, networks: bool = True):
        """``networks=False`` builds everything but the CNN and the heads: the geometry, anchors
        and decoding around networks that run elsewhere (:class:`tlnet.export.OnnxTLNet`)."""
        super().__init__()
        self.cfg = cfg
        self.stereo = cfg.mode == "stereo"
        self.views = 2 if self.stereo else 1  # images per frame
        if networks:
            self._build_networks(cfg)
        # one ground grid per class (Pedestrian and Cyclist may use a finer stride)
        self.grids = [anchor_grid(class_stride(cfg, c), cfg.anchor_depth, cfg.anchor_lateral) for c in cfg.classes]
        self.grid = self.grids[0]
        # projected pixels map into the input with their centres kept (tlnet.model.inputs.
        # to_input_coords); a checkpoint of format 1 sets it False (tlnet.checkpoint.FORMATS)
        self.pixel_centres = True
        self.precision = "fp32"  # set_precision changes it; weights stay float32 whatever it is
        self.channels_last = False
        self.timer = None  # a tlnet.timing.PartTimer: time each part of a step (benchmarks)
        self._pools = OrderedDict()  # anchor pools of recent (camera, plane) keys

    def _build_networks(self, cfg: ModelConfig) -> None:
        self.backbone = VGGPyramid(cfg.widths, cfg.convs_per_block, cfg.batchnorm, cfg.pyramid_channels,
                                   images_per_frame=self.views)
        # paper: a plain 1x1 conv on pool5 to 2 channels (background, object)
        self.objectness = nn.Conv2d(self.backbone.pool5_channels, 2, 1)
        self.bottleneck = nn.Sequential(nn.Conv2d(cfg.pyramid_channels, cfg.rpn_channels, 1), nn.ReLU(inplace=True))
        rpn_c = fused_channels(cfg.rpn_channels, cfg.fusion_rpn) if self.stereo else cfg.rpn_channels
        ref_c = fused_channels(cfg.pyramid_channels, cfg.fusion_refine) if self.stereo else cfg.pyramid_channels
        self.rpn = RPNHead(rpn_c * cfg.rpn_roi_size ** 2, cfg.rpn_fc, cfg.dropout)
        ref_c *= 2 if cfg.refine_context else 1  # the grown crops' channels join the tight ones'
        self.refine = RefineHead(ref_c * cfg.refine_roi_size ** 2, len(cfg.classes), cfg.refine_fc,
                                 cfg.refine_fc_layers, cfg.dropout,
                                 GEOMETRY_FEATURES if cfg.refine_geometry else 0)
        for m in (self.objectness, self.bottleneck[0]):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)

    def set_precision(self, precision: str = "fp32", channels_last: bool = True, notice: bool = True) -> str:
        """Run the network in ``precision`` (fp32 | bf16 | fp16) on the model's current device,
        falling back to fp32 where that device has no fast path; ``channels_last`` stores the
        convolution weights and feeds the images in NHWC, which oneDNN and cuDNN run faster.
        Call after moving the model to its device. Returns the precision that will run."""
        self.precision = amp.resolve(precision, self.device, notice)
        self.channels_last = bool(channels_last)
        self.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        return self.precision

    def _part(self, name: str):
        return nullcontext() if self.timer is None else self.timer(name)

    def _amp(self):
        return amp.autocast(self.precision, self.device)

    def run_head(self, head, *inputs: torch.Tensor) -> tuple:
        """A head's outputs as float32, the head itself run in the model's precision."""
        with self._amp():
            out = head(*inputs)
        return tuple(o.float() for o in out)

    def refine_features(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, first: int = 0) -> tuple:
        """The refinement's inputs for (N, 7) boxes: (the fused crops of :meth:`roi_features`,
        their (N, 6) :func:`box_geometry` under ``refine_geometry``, else None)."""
        rois = self.project_rois(boxes, inp, first)
        return self.roi_features(fmap, boxes, inp, "refine", rois), self.geometry_inputs(boxes, inp, rois)

    def geometry_inputs(self, boxes: np.ndarray, inp: FrameInput, rois=None):
        """(N, 6) :func:`box_geometry` of (N, 7) boxes under ``refine_geometry`` (``rois``: their
        :meth:`project_rois`, computed when not given), else None."""
        if not self.cfg.refine_geometry:
            return None
        if rois is None:
            rois = self.project_rois(boxes, inp)
        b = torch.as_tensor(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), device=rois.device)
        return box_geometry(b, rois[0])

    def run_refine(self, x: torch.Tensor, geometry=None) -> tuple:
        """The refinement head on :meth:`refine_features`' output: ((N, C + 1) class logits,
        (N, 6C) box deltas, (N, 2C) orientation vectors), float32."""
        return self.run_head(self.refine, x, geometry)  # the head checks geometry against its build

    def run_rpn(self, x: torch.Tensor, labels: np.ndarray) -> tuple:
        """The RPN head on (A, ...) RoI features of anchors of classes (A,): ((A, 2) logits,
        (A, 6) offsets), one objectness and one set of offsets for every class (the anchor's
        size says which class it looks for)."""
        return self.run_head(self.rpn, x)

    def rpn_for_proposals(self, x: torch.Tensor, labels: np.ndarray) -> tuple:
        """:meth:`run_rpn` as :func:`~tlnet.model.postprocess.proposals` reads it: the (A, 2)
        logits of every anchor, and (A, 6) offsets on only the rows it decodes (each class's
        best ``rpn_pre_nms``: :func:`~tlnet.model.postprocess.pre_nms_rows`), zero elsewhere.
        At inference 10,000 anchors a frame reach the RPN and 2,000 are decoded, so the
        regression branch skips four fifths of its rows; the proposals are the same."""
        (logits,) = self.run_head(self.rpn.logits, x)
        deltas = logits.new_zeros(len(logits), 6)
        rows = torch.from_numpy(pre_nms_rows(logits, labels, self.cfg)).to(logits.device)
        if len(rows):
            deltas[rows] = self.run_head(self.rpn.offsets, x[rows])[0]
        return logits, deltas

    def features(self, frames) -> tuple:
        """The CNN on a batch (a FrameInput or a list of them): (pool5, feature map, objectness
        logits (F, 2, H/32, W/32) float32 of the F frames' left images).

        All images go through the backbone as one batch (layout: :mod:`tlnet.model.inputs`;
        in stereo, frame i's left image at index 2i and its right one at 2i + 1)."""
        frames = [frames] if isinstance(frames, FrameInput) else frames
        images = stack_images(frames).to(self.device, non_blocking=True)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with self._amp():
            pool5, feat = self.backbone(images)
            logits = self.objectness(pool5[:: self.views])
        return pool5, feat, logits.float()

    def maps(self, frames) -> tuple:
        """What inference reads of the CNN for a batch of F frames: ((F, 2, H/32, W/32)
        objectness logits, F (V, C_rpn, H_in, W_in) RPN maps, F (V, C, H_in, W_in) feature
        maps), the maps float32 in the layout RoIAlign reads (:func:`~tlnet.model.roialign.prepare`),
        one view pair per frame."""
        _, feat, obj_logits = self.features(frames)
        return obj_logits, self.rpn_map(feat).split(self.views), prepare(feat).split(self.views)

    def rpn_map(self, feat: torch.Tensor) -> torch.Tensor:
        """The 1x1 bottleneck the RPN crops from, computed in the model's precision and returned
        as the float32 map RoIAlign reads (:func:`~tlnet.model.roialign.prepare`)."""
        with self._amp():
            return prepare(self.bottleneck(feat))

    @property
    def device(self):
        return next(self.parameters()).device

    @property
    def input_size(self):
        return self.cfg.image_width, self.cfg.image_height

    # ------------------------------------------------------------------ RoIs

    def project_rois(self, boxes: np.ndarray, inp: FrameInput, first: int = 0) -> torch.Tensor:
        """(V, N, 5) RoIs (batch index, x1, y1, x2, y2) in input pixels of 3D boxes projected
        into each view (V = 1 mono, 2 stereo: P2 into the left map at batch index ``first``,
        P3 into the right one at ``first + 1``; ``first`` = V * the frame's place in the
        batch), float32 on the model's device."""
        cams = [inp.P2, inp.P3] if self.stereo else [inp.P2]
        sx, sy = self.input_size[0] / inp.image_size[0], self.input_size[1] / inp.image_size[1]
        scale = torch.tensor([sx, sy, sx, sy], dtype=torch.float64, device=self.device)
        b = torch.as_tensor(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), device=self.device)
        b2d = to_input_coords(torch.nan_to_num(project_box3d_to_2d_torch(b, cams, inp.image_size)), scale,
                              self.pixel_centres)  # (V, N, 4)
        view = first + torch.arange(len(cams), dtype=torch.float64, device=self.device)[:, None, None]
        return torch.cat([view.expand(-1, b2d.shape[1], 1), b2d], dim=2).float()

    def roi_crops(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, stage: str, rois=None,
                  first: int = 0) -> tuple:
        """Unfused RoIAlign crops of 3D boxes: ((N, C, s, s) left, (N, C, s, s) right or None).

        fmap: (V * F, C, H_in, W_in), the batch's maps with this frame's left view at batch
        index ``first`` and its right one at ``first + 1``: the bottleneck map for
        ``stage="rpn"``, the full pyramid map for ``"refine"``. Each box is projected with
        P2 into the left map and, in stereo, with P3 into the right one (or ``rois`` from
        :meth:`project_rois` are given). s is
        the stage's head input size, times ``coherence_pool`` in stereo: the grid on which
        s_i is measured (see :func:`tlnet.model.coherence.fuse`). Crops are float32 whatever
        the model's precision: RoIAlign reads a float32 copy of the map.
        """
        cfg = self.cfg
        if stage not in ("rpn", "refine"):
            raise ValueError(f"unknown stage {stage!r} (rpn or refine)")
        rpn = stage == "rpn"
        size = cfg.rpn_roi_size if rpn else cfg.refine_roi_size
        pool = cfg.coherence_pool[0 if rpn else 1] if self.stereo else 1
        if rois is None:
            rois = self.project_rois(boxes, inp, first)
        # a no-op for a map the caller has prepared already
        crops = roi_align(prepare(fmap), rois.reshape(-1, 5), size * pool, cfg.roi_sampling)
        if not self.stereo:
            return crops, None
        left, right = crops.split(rois.shape[1])
        return left, right

    def roi_features(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, stage: str,
                     rois=None, first: int = 0) -> torch.Tensor:
        """The head input of 3D boxes: (N, C', size, size) left crops in mono; in stereo the
        left and right crops of :meth:`roi_crops` fused as the config's fusion says. Under
        ``refine_context`` k the refinement's input is (N, 2C', size, size): the tight crops'
        channels, then those of the crops of the same RoIs grown k times (:func:`grow_rois`),
        fused alike (their own s_i in stereo)."""
        return self.fuse_head_crops(self.head_crops(fmap, boxes, inp, stage, rois, first), stage)

    def head_crops(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, stage: str, rois=None,
                   first: int = 0) -> list:
        """The unfused crops a head reads, as :meth:`roi_crops` gives them: [left] in mono,
        [left, right] in stereo; under the refinement's ``refine_context`` the same again for
        the grown RoIs. :meth:`fuse_head_crops` turns them into the head's input (the exported
        head graphs take these crops: :mod:`tlnet.export`)."""
        k = self.cfg.refine_context if stage == "refine" else 0
        if k and rois is None:
            rois = self.project_rois(boxes, inp, first)
        crops = [c for c in self.roi_crops(fmap, boxes, inp, stage, rois, first) if c is not None]
        if k:
            crops += [c for c in self.roi_crops(fmap, boxes, inp, stage, grow_rois(rois, k), first) if c is not None]
        return crops

    def fuse_head_crops(self, crops, stage: str) -> torch.Tensor:
        """A head's input from :meth:`head_crops`' list: each view pair fused
        (:meth:`fuse_crops`), the tight crops' channels first, the grown ones' after."""
        v = self.views
        groups = [crops[i:i + v] for i in range(0, len(crops), v)]
        fused = [self.fuse_crops(g[0], g[1] if v == 2 else None, stage) for g in groups]
        return fused[0] if len(fused) == 1 else torch.cat(fused, dim=1)

    def fuse_crops(self, left: torch.Tensor, right, stage: str) -> torch.Tensor:
        """Head input from :meth:`roi_crops`' output: ``left`` as it is in mono (``right`` is
        None), in stereo the pair fused as the config says for ``stage``."""
        if right is None:
            return left
        cfg = self.cfg
        rpn = stage == "rpn"
        return fuse(left, right, cfg.fusion_rpn if rpn else cfg.fusion_refine, cfg.coherence,
                    cfg.coherence_pool[0 if rpn else 1], cfg.fused_maps, rpn=rpn)

    # ------------------------------------------------------------------ stages

    POOL_CACHE = 8  # anchor pools kept for repeated (camera, plane) pairs

    def anchor_pool(self, inp: FrameInput) -> tuple:
        """The frame's anchor pool: ((A, 7) anchors, (A, 2) pool5 cells of their projected
        centres, (A,) tie-break keys, (A,) class index of each anchor into cfg.classes), the
        classes' pools one after the other, each at its class-mean size and stride. It depends
        only on P2, the plane and the image size, so the last few are kept (KITTI without
        plane files, or one camera, reuses them)."""
        cfg = self.cfg
        key = (np.asarray(inp.P2, dtype=np.float64).tobytes(), np.asarray(inp.plane, dtype=np.float64).tobytes(),
               tuple(inp.image_size), tuple(cfg.anchor_size), cfg.anchor_min_depth, self.pixel_centres)
        hit = self._pools.get(key)
        if hit is not None:
            self._pools.move_to_end(key)
            return hit
        pools, uvs, labels = [], [], []
        for k, (grid, size) in enumerate(zip(self.grids, class_sizes(cfg))):
            pool, uv = frame_anchors(grid, size, inp.plane, inp.P2, inp.image_size, cfg.anchor_min_depth,
                                     return_uv=True)
            pools.append(pool)
            uvs.append(uv)
            labels.append(np.full(len(pool), k, np.int64))
        pool, uv, label = (np.concatenate(a) for a in (pools, uvs, labels))
        cells = centre_cells(pool, inp.P2, inp.image_size, self.input_size, CELL, uv=uv,
                             pixel_centres=self.pixel_centres) if len(pool) else \
            np.zeros((0, 2), np.int64)
        # saturated probabilities (many exactly 1.0) are ordered by a fixed pseudo-random key
        tiebreak = np.random.default_rng(len(pool)).random(len(pool))
        for a in (pool, cells, tiebreak, label):
            a.flags.writeable = False  # shared by every later step of a frame with this key
        self._pools[key] = hit = (pool, cells, tiebreak, label)
        if len(self._pools) > self.POOL_CACHE:
            self._pools.popitem(last=False)
        return hit

    def select_anchors(self, prob: np.ndarray, inp: FrameInput, with_classes: bool = False):
        """Anchors of the frame whose projected-centre cell has objectness >= threshold, at
        most :func:`~tlnet.config.class_anchor_cap` of each class: (A, 7), and with
        ``with_classes`` also (A,) the class index of each."""
        cfg = self.cfg
        pool, cells, tiebreak, label = self.anchor_pool(inp)
        if len(pool) == 0:
            return (pool, label) if with_classes else pool
        p = prob[cells[:, 0], cells[:, 1]]
        keep = p >= cfg.objectness.threshold
        if not keep.any():
            keep = p >= cfg.objectness.fallback
        idx = np.flatnonzero(keep)
        chosen = []
        for k, name in enumerate(cfg.classes):
            own = idx[label[idx] == k] if len(cfg.classes) > 1 else idx
            cap = class_anchor_cap(cfg, name)
            if len(own) > cap:
                # most probable first, ties by the fixed key: the cap never favours near or yaw-0 anchors
                own = own[np.lexsort((tiebreak[own], -p[own]))[:cap]]
            chosen.append(own)
        idx = np.sort(np.concatenate(chosen))
        return (pool[idx], label[idx]) if with_classes else pool[idx]

    def objectness_loss(self, logits: torch.Tensor, inp: FrameInput, gt: Targets | None = None) -> torch.Tensor:
        """Objectness loss of one frame: logits (2, h, w) or (1, 2, h, w); ground truth from
        ``gt`` (default: the frame's own labels)."""
        cfg = self.cfg
        boxes, box2d = (inp.gt_boxes, inp.gt_box2d) if gt is None else (gt.boxes, gt.box2d)
        o = cfg.objectness
        target = objectness_targets(boxes, box2d, inp.P2, inp.image_size, self.input_size, o.rule, o.radius,
                                    o.box_fraction, CELL, self.pixel_centres)
        logits = logits[0] if logits.dim() == 4 else logits
        return _objectness_loss(logits, torch.from_numpy(target).long().to(logits.device))

    # ------------------------------------------------------------------ the module's entry point

    def forward(self, frames, targets=None, stage: int = 4):
        """Training mode: the losses of a batch, a dict of scalar tensors (each term averaged
        over the frames), for ``stage`` 1 (objectness), 2 (+ RPN), 3 and 4 (+ refinement).
        Eval mode: the detections of each frame (a list of :meth:`predict` dicts).

        frames: a list of :class:`FrameInput` (or one); targets: one :class:`Targets` per
        frame, needed in training mode only.
        """
        frames = [frames] if isinstance(frames, FrameInput) else list(frames)
        if not self.training:
            with torch.no_grad():
                return self.detect(frames)
        if targets is None or len(targets) != len(frames):
            raise ValueError(f"training mode needs one Targets per frame ({len(frames)} frames, "
                             f"{'no' if targets is None else len(targets)} targets)")
        return self.losses(frames, targets, stage)

    def forward_train(self, inp: FrameInput, stage: int, rng: np.random.Generator) -> dict:
        """Losses of one frame with its own labels as targets (tests, benchmarks)."""
        return self.losses([inp], [Targets.of(inp, rng)], stage)

    @torch.no_grad()
    def predict(self, inp: FrameInput) -> dict:
        """Detections of one frame: dict of boxes (N, 7), scores (N,), labels (N,) (class
        indices into cfg.classes), and the stage outputs: objectness probabilities, number of
        anchors, proposals (K, 7), and ``refined_boxes`` (C * K, 7) with ``refined_labels``
        (C * K,): every proposal after the (first) refinement's regression for every class,
        before the final NMS, threshold and alignment."""
        return self.detect([inp])[0]

    # ------------------------------------------------------------------ training

    def losses(self, frames: list, targets: list, stage: int) -> dict:
        """Loss terms of a batch of frames, each averaged over the frames (see :meth:`forward`)."""
        with self._part("backbone forward"):
            pool5, feat, obj_logits = self.features(frames)
        n = len(frames)
        rpn_maps = ref_maps = [None] * n
        if stage >= 2:
            with self._part("RPN RoIAlign + fusion (sampled)"):
                rpn_maps = self.rpn_map(feat).split(self.views)
            # one float32 copy of the batch's map for every frame's refinement crops
            ref_maps = prepare(feat).split(self.views) if stage >= 3 else ref_maps
        per_frame = []
        for i, (inp, tgt) in enumerate(zip(frames, targets)):
            zero = feat[i * self.views].sum().float() * 0  # a zero loss still tied to the graph (no map copy)
            per_frame.append(self._frame_losses(inp, tgt, stage, obj_logits[i], rpn_maps[i], ref_maps[i], zero))
        if len(per_frame) == 1:
            return per_frame[0]
        return {k: sum(p[k] for p in per_frame) / len(per_frame) for k in per_frame[0]}

    def _frame_losses(self, inp: FrameInput, tgt: Targets, stage: int, obj_logits, rpn_map, ref_map, zero) -> dict:
        """Losses of one frame of the batch. rpn_map, ref_map: (V, C, H_in, W_in), the frame's
        own views of the batch's maps (one split of them: each frame's RoIAlign backward then
        writes a gradient the size of its own maps, not of the whole batch's)."""
        with self._part("objectness loss"):
            losses = {"objectness": self.objectness_loss(obj_logits, inp, tgt)}
        if stage < 2:
            return losses
        with self._part("anchors + RPN targets"):
            prob = torch.softmax(obj_logits.detach(), 0)[1].cpu().numpy()
            anchors, anchor_labels = self.select_anchors(prob, inp, with_classes=True)
            if len(anchors) == 0:
                losses.update(rpn_cls=zero, rpn_reg=zero)
                if stage >= 3:
                    losses.update(refine_cls=zero, refine_box=zero, refine_ori=zero)
                return losses
            # every anchor is projected once; the sampled ones and (stage 3) all of them are cropped
            rois = self.project_rois(anchors, inp)
        losses.update(self._rpn_losses(inp, tgt, anchors, anchor_labels, rois, rpn_map, zero))
        if stage < 3:
            return losses
        # ---- refinement: proposals from every anchor (no gradient flows into them)
        props = self.training_proposals(anchors, anchor_labels, rois, rpn_map, inp)
        losses.update(self._refine_losses(inp, tgt, props, ref_map, zero))
        return losses

    def _rpn_losses(self, inp: FrameInput, tgt: Targets, anchors: np.ndarray, anchor_labels: np.ndarray,
                    rois: torch.Tensor, rpn_map, zero) -> dict:
        """The RPN's two terms on a sampled mini-batch of the (A, 7) kept anchors of classes
        (A,), whose (V, A, 5) RoIs :meth:`project_rois` gave."""
        cfg, gt = self.cfg, tgt.boxes
        with self._part("anchors + RPN targets"):
            pos, neg, best = rpn_targets(cfg, anchors, anchor_labels, gt, tgt.labels)
            pos_idx, neg_idx = sample_rpn(cfg, pos, neg, anchor_labels, tgt.rng)
            sel = np.concatenate([pos_idx, neg_idx])
        with self._part("RPN RoIAlign + fusion (sampled)"):
            x = self.roi_features(rpn_map, None, inp, "rpn", rois[:, torch.from_numpy(sel).to(self.device)])
        with self._part("RPN head + loss"):
            # the loss needs gradients on the sampled anchors only
            s_logits, s_deltas = self.run_rpn(x, anchor_labels[sel])
            labels = torch.zeros(len(sel), dtype=torch.long, device=self.device)
            labels[: len(pos_idx)] = 1
            losses = {"rpn_cls": balanced_ce(s_logits, labels), "rpn_reg": zero}
            if len(pos_idx):
                t = encode_rpn(to_axis_aligned(anchors[pos_idx]), to_axis_aligned(gt)[best[pos_idx]])
                losses["rpn_reg"] = RPN_REG_WEIGHT * smooth_l1(s_deltas[: len(pos_idx)],
                                                               torch.from_numpy(t).float().to(self.device))
        return losses

    def _refine_losses(self, inp: FrameInput, tgt: Targets, props: np.ndarray, ref_map, zero) -> dict:
        """The refinement's three terms on a sampled mini-batch of the (K, 7) training proposals
        (:meth:`training_proposals`) and the ground truths, plus the ground truths slid in depth
        (:func:`~tlnet.model.matching.depth_jitter`) for the box regression."""
        cfg, rng, gt, gt_labels = self.cfg, tgt.rng, tgt.boxes, tgt.labels
        with self._part("refinement targets"):
            props, pos, neg, best = refine_targets(cfg, props, gt)
            pos_idx, neg_idx = sample(pos, neg, cfg.refine_batch, cfg.refine_pos_fraction, rng)
            sel = np.concatenate([pos_idx, neg_idx])
            # ground truths slid along the left ray (depth errors the left image alone barely
            # shows): box regression rows only, each against its own ground truth; the
            # classification keeps the proposals' distribution
            jitter, jitter_gt = depth_jitter(cfg, gt, inp.P2, rng)
            reg_boxes = np.concatenate([props[pos_idx], jitter], axis=0)
            reg_gt = np.concatenate([best[pos_idx], jitter_gt])
        if len(sel) == 0:
            return {"refine_cls": zero, "refine_box": zero, "refine_ori": zero}
        with self._part("refinement RoIAlign + fusion"):
            x, geo = self.refine_features(ref_map, np.concatenate([props[sel], jitter], axis=0), inp)
        with self._part("refinement head + loss"):
            cls, box, ori = self.run_refine(x, geo)
            labels = torch.zeros(len(sel), dtype=torch.long, device=self.device)
            # label k + 1 = cfg.classes[k]; 0 background
            labels[: len(pos_idx)] = torch.from_numpy(gt_labels[best[pos_idx]] + 1).to(self.device)
            losses = {"refine_cls": balanced_ce(cls[: len(sel)], labels), "refine_box": zero, "refine_ori": zero}
            if len(reg_boxes):
                t = torch.from_numpy(encode_refine(reg_boxes, gt[reg_gt], cfg.orientation)).float()
                t = t.to(self.device)
                # rows of x: the sampled positives first, the slid copies last; each row trains
                # the deltas of its ground truth's class
                rows = torch.from_numpy(np.concatenate([np.arange(len(pos_idx)), len(sel) + np.arange(len(jitter))]))
                rows = rows.to(self.device)
                row_cls = gt_labels[reg_gt]
                losses["refine_box"] = REFINE_BOX_WEIGHT * smooth_l1(class_rows(box[rows], row_cls, 6), t[:, :6])
                losses["refine_ori"] = REFINE_ORI_WEIGHT * smooth_l1(class_rows(ori[rows], row_cls, 2), t[:, 6:])
        return losses

    def training_proposals(self, anchors: np.ndarray, anchor_labels: np.ndarray, rois: torch.Tensor,
                           rpn_map: torch.Tensor, inp: FrameInput) -> np.ndarray:
        """The (K, 7) proposals stage 3 trains the refinement on: the RPN run on all (A, 7) kept
        anchors of classes (A,), whose RoIs (V, A, 5) :meth:`project_rois` gave, on the frame's
        (V, C, H, W) ``rpn_map``; then decoding, NMS and top K (:func:`proposals`).

        The RPN runs as at inference: no gradient flows into the proposals, and in eval mode
        there is no dropout noise in them (nor its cost on every anchor)."""
        with self._part("RPN on all anchors (no grad)"):
            rpn_mode = self.rpn.training
            self.rpn.eval()
            try:
                with torch.no_grad():
                    logits, deltas = self.rpn_for_proposals(
                        self.roi_features(rpn_map.detach(), None, inp, "rpn", rois), anchor_labels)
            finally:
                self.rpn.train(rpn_mode)
        with self._part("proposals"):
            return proposals(anchors, logits, deltas, self.cfg, anchor_labels)[0]

    # ------------------------------------------------------------------ inference

    def align(self, boxes: np.ndarray, inp: FrameInput, labels: np.ndarray | None = None):
        """Stereo depth alignment of (N, 7) boxes on the frame's input pair
        (:func:`tlnet.model.alignment.align_depth`, with the config's search span); ``labels``
        (N,): class indices into cfg.classes, for each class's surface (``align.surface``;
        None: every box is of the first class)."""
        cfg, a = self.cfg, self.cfg.align
        surface = None
        if a.surface:
            idx = np.zeros(len(boxes), np.int64) if labels is None else np.asarray(labels, np.int64)
            surface = surface_fractions([cfg.classes[k] for k in idx])
        return align_depth(boxes, inp.images[0], inp.images[1], inp.P2, inp.P3, inp.image_size, a.range,
                           a.range_frac, a.steps, yaws=a.yaws, yaw_gain=a.yaw_gain, surface=surface)

    @torch.no_grad()
    def detect(self, frames: list) -> list:
        """Detections of a batch of frames, one :meth:`predict` dict per frame."""
        with self._part("backbone"):
            obj_logits, rpn_maps, ref_maps = self.maps(frames)
        return [self._frame_detections(inp, obj_logits[i], rpn_maps[i], ref_maps[i]) for i, inp in enumerate(frames)]

    def _frame_detections(self, inp: FrameInput, obj_logits, rpn_map, ref_map) -> dict:
        cfg = self.cfg
        with self._part("objectness + anchor filter"):
            prob = torch.softmax(obj_logits, 0)[1].cpu().numpy()
            anchors, anchor_labels = self.select_anchors(prob, inp, with_classes=True)
        empty = {"boxes": np.zeros((0, 7)), "scores": np.zeros(0), "labels": np.zeros(0, np.int64),
                 "objectness": prob, "num_anchors": len(anchors), "proposals": np.zeros((0, 7)),
                 "refined_boxes": np.zeros((0, 7)), "refined_labels": np.zeros(0, np.int64)}
        if len(anchors) == 0:
            return empty
        with self._part("RPN RoIAlign (+ fusion)"):
            x = self.roi_features(rpn_map, anchors, inp, "rpn")
        with self._part("RPN head"):
            logits, deltas = self.rpn_for_proposals(x, anchor_labels)
        with self._part("RPN decoding + NMS + top K"):
            props, _, _ = proposals(anchors, logits, deltas, cfg, anchor_labels)
        if len(props) == 0:
            return empty
        with self._part("refinement RoIAlign (+ fusion)"):
            x, geo = self.refine_features(ref_map, props, inp)
        with self._part("refinement head + decoding + NMS"):
            cls, box, ori = self.run_refine(x, geo)
            refined = refined_boxes(props, cls, box, ori, cfg)
            boxes, scores, labels = select(*refined, cfg)
        if self.stereo and cfg.stereo_align and len(boxes):
            with self._part("stereo depth alignment"):
                aligned = self.align(boxes, inp, labels)
                boxes = aligned.boxes
                if cfg.align.rescore:
                    scores = rescore(scores, aligned.contrast, cfg.align.rescore_weight)
                order, kept = after_alignment(boxes, scores, labels, cfg.align.nms_iou, cfg.align.vote_iou)
                boxes, scores, labels = kept, scores[order], labels[order]
        return {"boxes": boxes, "scores": scores, "labels": labels, "objectness": prob, "num_anchors": len(anchors),
                "proposals": props, "refined_boxes": refined[0], "refined_labels": refined[2]}
