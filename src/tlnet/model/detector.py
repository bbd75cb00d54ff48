"""The detector: backbone -> front-view objectness -> 3D anchors -> 3D RPN -> refinement.

``TLNet(cfg)`` is the monocular baseline when ``cfg.mode == "mono"`` and TLNet when
``"stereo"``: the only difference is that stereo runs both images through the shared
backbone (one batch of 2), crops every anchor/proposal RoI from both views (projected
with P2 and P3) and fuses each pair with :func:`tlnet.model.coherence.fuse` before the
heads. Everything else — targets, losses, decoding — is shared.

Geometry and target assignment run in numpy (float64) on the CPU, except the projection
of the anchors into the views (torch, float64, on the model's device: tens of thousands
of boxes a frame). The CNN and the heads run on the model's device in the precision set
by :meth:`TLNet.set_precision` (:mod:`tlnet.model.precision`); RoIAlign, the coherence
s_i and the losses stay float32.
"""

from __future__ import annotations

from collections import OrderedDict
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import nms, roi_align

from ..config import ModelConfig
from ..geometry import (
    mirror_boxes, mirror_plane, mirror_projection, project_box3d_to_2d, project_box3d_to_2d_torch, slide_along_ray,
)
from . import precision as amp
from .anchors import (
    anchor_grid, bev_extents, centre_cells, decode_refine, decode_rpn, encode_refine, encode_rpn, frame_anchors,
    from_axis_aligned, iou_bev_axis_aligned, objectness_targets, to_axis_aligned,
)
from .backbone import VGGPyramid
from .coherence import fuse, fused_channels
from .heads import RefineHead, RPNHead

CELL = 32  # pool5 stride in input pixels

# Loss weights (the official code weights the RPN regression by 5; the refinement
# terms are kept at comparable scale).
RPN_REG_WEIGHT = 5.0
REFINE_BOX_WEIGHT = 2.0
REFINE_ORI_WEIGHT = 1.0
SMOOTH_L1_BETA = 0.1


@dataclass
class FrameInput:
    """One preprocessed frame.

    images: (1, 3, H_in, W_in) left, or (2, 3, H_in, W_in) left+right, mean-subtracted.
    P2, P3: (3, 4) projections in original-image pixels (P3 None in mono).
    image_size: (width, height) of the original left image.
    plane: (4,) ground plane. gt_boxes: (G, 7) boxes of the detected classes; gt_box2d: (G, 4).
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
                          not self.flipped)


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
    return FrameInput(torch.stack(imgs), frame.P2, frame.P3 if cfg.mode == "stereo" else None, frame.image_size,
                      frame.plane, gt.boxes, gt.box2d, frame.frame_id)


def _balanced_ce(logits, labels):
    """Cross-entropy averaged over positives and over negatives separately, then summed
    (the official code's loss): a batch with few positives still learns them."""
    ce = F.cross_entropy(logits, labels, reduction="none")
    pos = labels > 0
    loss = ce[~pos].mean() if (~pos).any() else ce.sum() * 0
    return loss + ce[pos].mean() if pos.any() else loss


def _smooth_l1(pred, target):
    return F.smooth_l1_loss(pred, target, beta=SMOOTH_L1_BETA, reduction="none").sum(dim=1).mean()


def _sample(pos: np.ndarray, neg: np.ndarray, batch: int, fraction: float, rng) -> tuple:
    """Balanced mini-batch: at most batch*fraction positives, negatives fill the rest."""
    pos_idx = np.flatnonzero(pos)
    neg_idx = np.flatnonzero(neg)
    n_pos = min(len(pos_idx), int(batch * fraction))
    pos_idx = rng.choice(pos_idx, n_pos, replace=False) if n_pos < len(pos_idx) else pos_idx
    n_neg = min(len(neg_idx), batch - n_pos)
    neg_idx = rng.choice(neg_idx, n_neg, replace=False) if n_neg < len(neg_idx) else neg_idx
    return np.sort(pos_idx), np.sort(neg_idx)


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


class TLNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.stereo = cfg.mode == "stereo"
        self.backbone = VGGPyramid(cfg.widths, cfg.convs_per_block, cfg.batchnorm, cfg.pyramid_channels)
        # paper: a plain 1x1 conv on pool5 to 2 channels (background, object)
        self.objectness = nn.Conv2d(self.backbone.pool5_channels, 2, 1)
        self.bottleneck = nn.Sequential(nn.Conv2d(cfg.pyramid_channels, cfg.rpn_channels, 1), nn.ReLU(inplace=True))
        rpn_c = fused_channels(cfg.rpn_channels, cfg.fusion_rpn) if self.stereo else cfg.rpn_channels
        ref_c = fused_channels(cfg.pyramid_channels, cfg.fusion_refine) if self.stereo else cfg.pyramid_channels
        self.rpn = RPNHead(rpn_c * cfg.rpn_roi_size ** 2, cfg.rpn_fc, cfg.dropout)
        self.refine = RefineHead(ref_c * cfg.refine_roi_size ** 2, len(cfg.classes), cfg.refine_fc,
                                 cfg.refine_fc_layers, cfg.dropout)
        for m in (self.objectness, self.bottleneck[0]):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
        self.grid = anchor_grid(cfg.anchor_stride, cfg.anchor_depth, cfg.anchor_lateral)
        self.precision = "fp32"  # set_precision changes it; weights stay float32 whatever it is
        self.channels_last = False
        self.timer = None  # a tlnet.timing.PartTimer: time each part of a step (benchmarks)
        self._pools = OrderedDict()  # anchor pools of recent (camera, plane) keys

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

    def run_head(self, head, x: torch.Tensor) -> tuple:
        """A head's outputs as float32, the head itself run in the model's precision."""
        with self._amp():
            out = head(x)
        return tuple(o.float() for o in out)

    def features(self, inp: FrameInput) -> tuple:
        """The CNN on a frame: (pool5, feature map, objectness logits (1, 2, H/32, W/32) float32).

        In stereo the left and right images are one batch of 2 (index 0 left, 1 right)."""
        images = inp.images.to(self.device, non_blocking=True)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with self._amp():
            pool5, feat = self.backbone(images)
            logits = self.objectness(pool5[:1])
        return pool5, feat, logits.float()

    def rpn_map(self, feat: torch.Tensor) -> torch.Tensor:
        """The 1x1 bottleneck the RPN crops from, computed in the model's precision and returned
        as the float32 NCHW map RoIAlign reads."""
        with self._amp():
            return self.bottleneck(feat).float().contiguous()

    @property
    def device(self):
        return next(self.parameters()).device

    @property
    def input_size(self):
        return self.cfg.image_width, self.cfg.image_height

    # ------------------------------------------------------------------ RoIs

    def project_rois(self, boxes: np.ndarray, inp: FrameInput) -> torch.Tensor:
        """(V, N, 5) RoIs (batch index, x1, y1, x2, y2) in input pixels of 3D boxes projected
        into each view (V = 1 mono, 2 stereo: P2 into the left map at batch index 0, P3 into
        the right one at 1), float32 on the model's device."""
        cams = [inp.P2, inp.P3] if self.stereo else [inp.P2]
        sx, sy = self.input_size[0] / inp.image_size[0], self.input_size[1] / inp.image_size[1]
        scale = torch.tensor([sx, sy, sx, sy], dtype=torch.float64, device=self.device)
        b = torch.as_tensor(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), device=self.device)
        b2d = torch.nan_to_num(project_box3d_to_2d_torch(b, cams, inp.image_size)) * scale  # (V, N, 4)
        view = torch.arange(len(cams), dtype=torch.float64, device=self.device)[:, None, None]
        return torch.cat([view.expand(-1, b2d.shape[1], 1), b2d], dim=2).float()

    def roi_crops(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, stage: str, rois=None) -> tuple:
        """Unfused RoIAlign crops of 3D boxes: ((N, C, s, s) left, (N, C, s, s) right or None).

        fmap: (1 or 2, C, H_in, W_in) with the left view at batch index 0 and the right
        at 1: the 4-channel bottleneck map for ``stage="rpn"``, the full pyramid map for
        ``"refine"``. Each box is projected with P2 into the left map and, in stereo,
        with P3 into the right one (or ``rois`` from :meth:`project_rois` are given). s is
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
            rois = self.project_rois(boxes, inp)
        # float32 NCHW (a no-op for a map already converted by the caller; the CPU kernel would
        # make the NCHW copy anyway)
        fmap = fmap.float().contiguous()
        crops = roi_align(fmap, rois.reshape(-1, 5), output_size=size * pool, spatial_scale=1.0,
                          sampling_ratio=cfg.roi_sampling, aligned=True)
        if not self.stereo:
            return crops, None
        left, right = crops.split(rois.shape[1])
        return left, right

    def roi_features(self, fmap: torch.Tensor, boxes: np.ndarray, inp: FrameInput, stage: str,
                     rois=None) -> torch.Tensor:
        """The head input of 3D boxes: (N, C', size, size) left crops in mono; in stereo the
        left and right crops of :meth:`roi_crops` fused as the config's fusion says."""
        return self.fuse_crops(*self.roi_crops(fmap, boxes, inp, stage, rois), stage)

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
        centres, (A,) tie-break keys). It depends only on P2, the plane and the image size,
        so the last few are kept (KITTI without plane files, or one camera, reuses them)."""
        cfg = self.cfg
        key = (np.asarray(inp.P2, dtype=np.float64).tobytes(), np.asarray(inp.plane, dtype=np.float64).tobytes(),
               tuple(inp.image_size), tuple(cfg.anchor_size), cfg.anchor_min_depth)
        hit = self._pools.get(key)
        if hit is not None:
            self._pools.move_to_end(key)
            return hit
        pool, uv = frame_anchors(self.grid, cfg.anchor_size, inp.plane, inp.P2, inp.image_size, cfg.anchor_min_depth,
                                 return_uv=True)
        cells = centre_cells(pool, inp.P2, inp.image_size, self.input_size, CELL, uv=uv) if len(pool) else \
            np.zeros((0, 2), np.int64)
        # saturated probabilities (many exactly 1.0) are ordered by a fixed pseudo-random key
        tiebreak = np.random.default_rng(len(pool)).random(len(pool))
        for a in (pool, cells, tiebreak):
            a.flags.writeable = False  # shared by every later step of a frame with this key
        self._pools[key] = hit = (pool, cells, tiebreak)
        if len(self._pools) > self.POOL_CACHE:
            self._pools.popitem(last=False)
        return hit

    def select_anchors(self, prob: np.ndarray, inp: FrameInput) -> np.ndarray:
        """Anchors of the frame whose projected-centre cell has objectness >= threshold."""
        cfg = self.cfg
        pool, cells, tiebreak = self.anchor_pool(inp)
        if len(pool) == 0:
            return pool
        p = prob[cells[:, 0], cells[:, 1]]
        keep = p >= cfg.objectness_threshold
        if not keep.any():
            keep = p >= cfg.objectness_fallback
        idx = np.flatnonzero(keep)
        if len(idx) > cfg.max_anchors:
            # most probable first, ties by the fixed key: the cap never favours near or yaw-0 anchors
            idx = idx[np.lexsort((tiebreak[idx], -p[idx]))[: cfg.max_anchors]]
        return pool[np.sort(idx)]

    def proposals(self, anchors: np.ndarray, logits: torch.Tensor, deltas: torch.Tensor) -> tuple:
        """Decode RPN outputs, BEV NMS, top K. Returns ((K, 7) boxes, (K,) scores)."""
        cfg = self.cfg
        scores = torch.softmax(logits.detach().float(), dim=1)[:, 1].cpu()
        # NMS is quadratic: run it on the best rpn_pre_nms boxes only (as Faster R-CNN); decoding
        # is row by row, so only those rows are decoded
        pre = torch.argsort(scores, descending=True, stable=True)[: cfg.rpn_pre_nms].numpy()
        aa = decode_rpn(to_axis_aligned(anchors[pre]), deltas.detach()[torch.from_numpy(pre).to(deltas.device)]
                        .double().cpu().numpy())
        keep = nms_topk(torch.from_numpy(bev_extents(aa)).float(), scores[pre], cfg.rpn_nms_iou, cfg.rpn_topk).numpy()
        return from_axis_aligned(aa[keep]), scores.numpy()[pre[keep]]

    def objectness_loss(self, logits: torch.Tensor, inp: FrameInput) -> torch.Tensor:
        cfg = self.cfg
        target = objectness_targets(inp.gt_boxes, inp.gt_box2d, inp.P2, inp.image_size, self.input_size,
                                    cfg.objectness_rule, cfg.objectness_radius, cfg.objectness_box_fraction, CELL)
        t = torch.from_numpy(target).long().to(logits.device).view(-1)
        ce = F.cross_entropy(logits[0].permute(1, 2, 0).reshape(-1, 2), t, reduction="none")
        fg, bg = t == 1, t == 0
        # balanced: foreground and background cells weigh the same whatever their counts
        loss = ce[bg].mean() if bg.any() else ce.sum() * 0
        if fg.any():
            loss = loss + ce[fg].mean()
        return loss

    def forward_train(self, inp: FrameInput, stage: int, rng: np.random.Generator) -> dict:
        """Losses of one frame. stage 1: objectness; 2: + RPN; 3 and 4: + refinement."""
        cfg = self.cfg
        with self._part("backbone forward"):
            pool5, feat, obj_logits = self.features(inp)
        with self._part("objectness loss"):
            losses = {"objectness": self.objectness_loss(obj_logits, inp)}
        if stage < 2:
            return losses
        with self._part("anchors + RPN targets"):
            prob = torch.softmax(obj_logits.detach(), 1)[0, 1].cpu().numpy()
            anchors = self.select_anchors(prob, inp)
            zero = feat.sum().float() * 0  # a zero loss still tied to the graph (no map copy)
            gt = inp.gt_boxes
            if len(anchors) == 0:
                losses.update(rpn_cls=zero, rpn_reg=zero)
                if stage >= 3:
                    losses.update(refine_cls=zero, refine_box=zero, refine_ori=zero)
                return losses
            # ---- RPN targets (axis-aligned BEV IoU, ground truth ortho-rotated)
            a_aa = to_axis_aligned(anchors)
            if len(gt):
                g_aa = to_axis_aligned(gt)
                iou = iou_bev_axis_aligned(a_aa, g_aa)
                best = iou.argmax(axis=1)
                max_iou = iou[np.arange(len(anchors)), best]
                pos = max_iou >= cfg.rpn_pos_iou
                # each ground truth keeps its best anchor, so far or off-grid objects still train
                top = iou.argmax(axis=0)
                pos[top[iou[top, np.arange(len(gt))] > 0]] = True
                neg = (max_iou < cfg.rpn_neg_iou) & ~pos
            else:
                pos = np.zeros(len(anchors), bool)
                neg = np.ones(len(anchors), bool)
                best = np.zeros(len(anchors), np.int64)
            pos_idx, neg_idx = _sample(pos, neg, cfg.rpn_batch, cfg.rpn_pos_fraction, rng)
            sel = np.concatenate([pos_idx, neg_idx])
            # every anchor is projected once; the sampled ones and (stage 3) all of them are cropped
            rois = self.project_rois(anchors, inp)
        with self._part("RPN RoIAlign + fusion (sampled)"):
            rpn_map = self.rpn_map(feat)
            x = self.roi_features(rpn_map, None, inp, "rpn", rois[:, torch.from_numpy(sel).to(self.device)])
        with self._part("RPN head + loss"):
            # the loss needs gradients on the sampled anchors only
            s_logits, s_deltas = self.run_head(self.rpn, x)
            labels = torch.zeros(len(sel), dtype=torch.long, device=self.device)
            labels[: len(pos_idx)] = 1
            losses["rpn_cls"] = _balanced_ce(s_logits, labels)
            if len(pos_idx):
                t = encode_rpn(a_aa[pos_idx], to_axis_aligned(gt)[best[pos_idx]])
                losses["rpn_reg"] = RPN_REG_WEIGHT * _smooth_l1(s_deltas[: len(pos_idx)],
                                                                torch.from_numpy(t).float().to(self.device))
            else:
                losses["rpn_reg"] = zero
        if stage < 3:
            return losses
        # ---- refinement: proposals from every anchor (no gradient flows into them)
        # as at inference: no dropout noise in the proposals (and no cost of it on every anchor)
        with self._part("RPN on all anchors (no grad)"):
            rpn_mode = self.rpn.training
            self.rpn.eval()
            with torch.no_grad():
                logits, deltas = self.run_head(self.rpn, self.roi_features(rpn_map.detach(), None, inp, "rpn", rois))
            self.rpn.train(rpn_mode)
        with self._part("proposals + refinement targets"):
            props, _ = self.proposals(anchors, logits, deltas)
            if cfg.add_gt_proposals and len(gt):
                props = np.concatenate([props, gt], axis=0)
            if len(gt):
                iou = iou_bev_axis_aligned(to_axis_aligned(props), to_axis_aligned(gt))
                best = iou.argmax(axis=1)
                max_iou = iou[np.arange(len(props)), best]
                pos, neg = max_iou >= cfg.refine_pos_iou, max_iou < cfg.refine_neg_iou
            else:
                pos, neg = np.zeros(len(props), bool), np.ones(len(props), bool)
            pos_idx, neg_idx = _sample(pos, neg, cfg.refine_batch, cfg.refine_pos_fraction, rng)
            sel = np.concatenate([pos_idx, neg_idx])
            # ground truths slid along the left ray (depth errors the left image alone barely
            # shows): box regression rows only, each against its own ground truth; the
            # classification keeps the proposals' distribution
            jitter, jitter_gt = self.depth_jitter(gt, inp, rng)
            reg_boxes = np.concatenate([props[pos_idx], jitter], axis=0)
            reg_gt = np.concatenate([best[pos_idx] if len(gt) else np.zeros(0, np.int64), jitter_gt])
        if len(sel) == 0:
            losses.update(refine_cls=zero, refine_box=zero, refine_ori=zero)
            return losses
        with self._part("refinement RoIAlign + fusion"):
            x = self.roi_features(feat, np.concatenate([props[sel], jitter], axis=0), inp, "refine")
        with self._part("refinement head + loss"):
            cls, box, ori = self.run_head(self.refine, x)
            labels = torch.zeros(len(sel), dtype=torch.long, device=self.device)
            labels[: len(pos_idx)] = 1  # single class: index 1 = cfg.classes[0]
            losses["refine_cls"] = _balanced_ce(cls[: len(sel)], labels)
            if len(reg_boxes):
                t = torch.from_numpy(encode_refine(reg_boxes, gt[reg_gt], cfg.orientation)).float()
                t = t.to(self.device)
                # rows of x: the sampled positives first, the slid copies last
                rows = torch.from_numpy(np.concatenate([np.arange(len(pos_idx)), len(sel) + np.arange(len(jitter))]))
                rows = rows.to(self.device)
                losses["refine_box"] = REFINE_BOX_WEIGHT * _smooth_l1(box[rows], t[:, :6])
                losses["refine_ori"] = REFINE_ORI_WEIGHT * _smooth_l1(ori[rows], t[:, 6:])
            else:
                losses.update(refine_box=zero, refine_ori=zero)
        return losses

    def depth_jitter(self, gt: np.ndarray, inp: FrameInput, rng: np.random.Generator) -> tuple:
        """Training proposals that are ground truths at the wrong depth: ``refine_jitter_copies``
        per box, slid along the left camera's ray (the box looks the same in the left image)
        by a depth uniform in +-``refine_depth_jitter`` m, kept in front of the camera.

        Returns ((G * copies, 7) boxes, (G * copies,) index of each one's ground truth)."""
        cfg = self.cfg
        k = cfg.refine_jitter_copies
        if k == 0 or cfg.refine_depth_jitter <= 0 or len(gt) == 0:
            return np.zeros((0, 7)), np.zeros(0, np.int64)
        src = np.repeat(np.arange(len(gt)), k)
        dz = rng.uniform(-cfg.refine_depth_jitter, cfg.refine_depth_jitter, len(src))
        dz = np.maximum(dz, cfg.anchor_min_depth - gt[src, 2])  # never behind the nearest anchor depth
        return slide_along_ray(gt[src], inp.P2, dz), src

    @torch.no_grad()
    def predict(self, inp: FrameInput) -> dict:
        """Detections of one frame: dict of boxes (N, 7), scores (N,), and the stage outputs."""
        cfg = self.cfg
        with self._part("backbone"):
            pool5, feat, obj_logits = self.features(inp)
        with self._part("objectness + anchor filter"):
            prob = torch.softmax(obj_logits, 1)[0, 1].cpu().numpy()
            anchors = self.select_anchors(prob, inp)
        empty = {"boxes": np.zeros((0, 7)), "scores": np.zeros(0), "objectness": prob, "num_anchors": len(anchors),
                 "proposals": np.zeros((0, 7))}
        if len(anchors) == 0:
            return empty
        with self._part("RPN RoIAlign (+ fusion)"):
            x = self.roi_features(self.rpn_map(feat), anchors, inp, "rpn")
        with self._part("RPN head"):
            logits, deltas = self.run_head(self.rpn, x)
        with self._part("RPN decoding + NMS + top K"):
            props, _ = self.proposals(anchors, logits, deltas)
        if len(props) == 0:
            return empty
        with self._part("refinement RoIAlign (+ fusion)"):
            x = self.roi_features(feat, props, inp, "refine")
        with self._part("refinement head + decoding + NMS"):
            cls, box, ori = self.run_head(self.refine, x)
            scores = torch.softmax(cls, 1)[:, 1].cpu()
            deltas = torch.cat([box, ori], 1).double().cpu().numpy()
            boxes = decode_refine(props, deltas, cfg.orientation)
            keep = nms_topk(torch.from_numpy(bev_extents(to_axis_aligned(boxes))).float(), scores, cfg.final_nms_iou,
                            cfg.final_topk).numpy()
            keep = keep[scores.numpy()[keep] >= cfg.score_threshold]
        return {"boxes": boxes[keep], "scores": scores.numpy()[keep].astype(np.float64), "objectness": prob,
                "num_anchors": len(anchors), "proposals": props}
