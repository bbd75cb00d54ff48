"""Typed configuration with named presets, command-line overrides and strict keys.

A configuration is a :class:`Config` of nested dataclasses: ``model`` (with the components
that have settings of their own, ``model.objectness`` and ``model.align``) and ``train``.
Presets are functions returning a full Config:

* ``paper``: the paper's setup (VGG-16 widths, 384x1248 input, K = 1024,
  20k/40k/60k/20k iterations, Adam 1e-4 then SGD, L2 5e-3) — a GPU job;
* ``cpu``: reduced widths at 832x256 (two thirds of the paper's width, so two thirds of
  its disparity pixels), with the longest schedule a stereo run trains in 30 minutes on a
  2-core CPU, and for ``--mode mono`` a longer schedule of its own that also fills 30
  minutes (:data:`MODE_SCHEDULES`);
* ``demo``: the ``cpu`` model with a short schedule, for ``tlnet demo``;
* ``tiny``: a few-second configuration for tests.

Overrides are ``section.key=value`` strings (``--set train.lr=3e-4``,
``--set model.align.range=3``); unknown keys raise :class:`TLNetError` listing the valid
ones, and values are parsed to the field's type. Keys that moved into a component
(:data:`MOVED_KEYS`) are still read at their old names; options that were removed
(:data:`REMOVED_KEYS`) are refused with the last commit that has them.
Every value is then checked by :func:`validate` (type, range or choices: :data:`RULES`), as
is a checkpoint's config when :func:`config_from_dict` rebuilds it (which also refuses keys
this version does not know).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, field

from .errors import TLNetError

PRECISIONS = ("fp32", "bf16", "fp16")  # train.precision (tlnet.model.precision)


@dataclass(slots=True)
class ObjectnessConfig:
    """The front-view objectness on the pool5 grid: its training target, and which anchors
    it lets through to the RPN (``model.objectness.*``)."""
    # "paper": a cell is an object's when it lies within radius cells of the projected 3D
    # centre; "official": the central region of the object's 2D box
    rule: str = "paper"
    radius: float = 1.8  # in cell widths (paper rule)
    box_fraction: float = 0.25  # half-extent of the central region (official rule)
    threshold: float = 0.3  # keep anchors whose cell probability passes it
    fallback: float = 0.01  # threshold used when no anchor passes


@dataclass(slots=True)
class AlignConfig:
    """Beyond the paper: the stereo depth alignment (:mod:`tlnet.model.alignment`,
    ``model.align.*``; switched on by ``model.stereo_align``). Each final box is slid along its
    left ray to the depth at which the right image matches the left one over the box;
    inference only (no parameter depends on it), stereo only."""
    range: float = 2.0  # the depth search spans +-max(range m, range_frac * depth)
    range_frac: float = 0.1
    steps: int = 41  # candidate depths in that span
    # then this many headings over 180 degrees are tried at the depth found (0: none); a box
    # turns only where that lowers the photometric cost by yaw_gain (a fraction)
    yaws: int = 8
    yaw_gain: float = 0.1
    # each aligned box's score becomes score^(1 - w) * contrast^w (w: rescore_weight), its
    # alignment contrast being how clearly the right image confirms the box at some depth (0
    # where it cannot), so that boxes stereo cannot confirm rank lower. On four demo models 0.25
    # scored +3.2 AP_3D@0.3 and +2.1 AP_2D@0.7 over the geometric mean (0.5, before), AP_3D@0.5
    # within the seeds' spread (docs/results.md, "Rescoring after the alignment")
    rescore: bool = True
    rescore_weight: float = 0.25
    # BEV NMS once more after the alignment (per class, at this IoU; 1: none): two detections of
    # one car found at different depths can meet where the car is
    nms_iou: float = 0.5
    # then box voting among the aligned boxes (per class, at this BEV IoU; 0: none): each box
    # the NMS keeps becomes the score-weighted mean of the aligned boxes of its class that
    # overlap it. The NMS keeps the better-scored box of two that met, which is often the worse
    # placed: +0.2 to +3.0 AP_3D@0.5 (R40) on five models (docs/results.md, "Box voting after the stereo alignment")
    vote_iou: float = 0.5
    # the rays meet a pedestrian's box shrunk to 0.3 of its width and length and a cyclist's to
    # 0.2 of its width, where the body and bicycle are (tlnet.model.alignment.SURFACE); off: the
    # whole box, as for a car (which, with it, found those classes 0.35 m too far)
    surface: bool = True


@dataclass(slots=True)
class ModelConfig:
    mode: str = "stereo"  # "mono" (left image only) or "stereo" (TLNet)
    # -- backbone: VGG-16 without FC; widths of conv1..conv5, convs per block
    widths: tuple = (64, 128, 256, 512, 512)
    convs_per_block: tuple = (2, 2, 3, 3, 3)
    batchnorm: bool = False  # True: the official code's BN variant
    pyramid_channels: int = 32  # channels of the full-resolution feature map (RoI stages)
    rpn_channels: int = 4  # 1x1 bottleneck before the RPN RoIAlign (paper: 4)
    image_height: int = 384
    image_width: int = 1248
    pixel_mean: tuple = (92.8403, 97.7996, 93.5843)  # RGB, subtracted from 0..255 pixels
    # -- front-view objectness (pool5 grid)
    objectness: ObjectnessConfig = field(default_factory=ObjectnessConfig)
    # -- 3D anchors on the ground plane
    # one model detects 1-3 of Car, Pedestrian, Cyclist (the paper: Car only)
    classes: tuple = ("Car",)
    anchor_stride: float = 0.25
    # anchor stride of Pedestrian and Cyclist; 0: anchor_stride. A footprint of 0.66 x 0.84 m
    # needs a finer grid than a car's: half a metre off is a BEV IoU near 0.2
    anchor_stride_small: float = 0.0
    anchor_depth: tuple = (0.0, 70.0)
    anchor_lateral: tuple = (-40.0, 40.0)  # x range before the frustum test
    anchor_min_depth: float = 1.0  # anchors nearer than this (centre depth) are dropped
    # (h, w, l) class mean per class, in the order of classes (3 numbers per class); recomputed
    # from the training labels
    anchor_size: tuple = (1.53, 1.63, 3.88)
    max_anchors: int = 60000  # cap per class after the objectness filter (highest probability first)
    # beyond the paper: a class on a finer grid (anchor_stride_small) gets the cap times
    # (anchor_stride / its stride)^2, so every class's cap covers the same ground. With one
    # cap for all, the 0.25 m pedestrian and cyclist pools of the cpu preset were cut to a tenth
    # and lost the anchors of two thirds of those objects (docs/results.md, "The anchor caps and
    # the RPN's sample per class").
    # False: every class capped at max_anchors (checkpoints written before this setting)
    anchor_cap_by_area: bool = True
    # -- RPN
    rpn_roi_size: int = 5
    roi_sampling: int = 2  # RoIAlign sampling points per bin and axis (both stages)
    rpn_fc: int = 256
    rpn_pos_iou: float = 0.5  # BEV IoU (axis-aligned, GT ortho-rotated) for positives
    rpn_neg_iou: float = 0.4  # and below this for negatives
    rpn_batch: int = 512
    rpn_pos_fraction: float = 0.5
    # beyond the paper (models of several classes): the RPN's mini-batch is shared equally
    # by the classes that have anchors in the frame, each balanced on its own. Drawn from
    # all anchors at once, the negatives follow the anchor counts: with the caps by area the
    # pedestrian and cyclist pools are four times the car pool and left cars a tenth of the
    # negatives (docs/results.md, "The anchor caps and the RPN's sample per class"). False: one
    # draw over all anchors (checkpoints written before this setting)
    rpn_sample_per_class: bool = True
    rpn_nms_iou: float = 0.8
    rpn_pre_nms: int = 6000  # best-scoring boxes entering the RPN NMS
    rpn_topk: int = 1024  # K proposals, training and inference (paper)
    # -- refinement
    refine_roi_size: int = 7
    refine_fc: int = 2048
    refine_fc_layers: int = 3
    refine_pos_iou: float = 0.6
    refine_neg_iou: float = 0.5
    refine_batch: int = 1024
    refine_pos_fraction: float = 0.5
    add_gt_proposals: bool = True  # training: ground truths join the proposals
    # training: each ground truth also joins the proposals this many times slid along the
    # left camera's ray by a depth drawn uniformly from +-refine_depth_jitter metres, and the
    # box regression always learns to bring these back (whatever their IoU). Without them the
    # regression sees only proposals of IoU >= refine_pos_iou, whose depth is at most a few
    # tenths of a metre off, and learns no depth correction (docs/results.md, "Depth probe").
    refine_jitter_copies: int = 4
    refine_depth_jitter: float = 2.0
    # beyond the paper: the refinement's FC layers also read each box's geometry (log of its
    # h, w, l and depth, and of its left RoI's width and height in input pixels;
    # tlnet.model.heads.box_geometry). RoIAlign resamples every RoI to the same square, so
    # the crops alone do not say how large or how long the box is: the size that tells a
    # cyclist (1.76 m long) from a pedestrian (0.84 m). Off: crops only (the paper)
    refine_geometry: bool = False
    # beyond the paper: the refinement also reads a second crop of each box's RoI grown by
    # this factor about its centre (in each view; fused like the tight crop, its channels
    # joined to the tight crop's). A 7 x 7 crop of a small box shows only the box: a cyclist's
    # wheels look like a car's, and what tells them apart (a rider above, a car's body
    # around) lies outside it (docs/results.md, "Pedestrians and cyclists"). 0: off (the paper);
    # else >= 1
    refine_context: float = 0.0
    orientation: str = "local"  # "local": vector of alpha (paper); "global": of ry (official code)
    final_nms_iou: float = 0.01  # axis-aligned BEV IoU, as the official code
    final_topk: int = 100
    score_threshold: float = 0.05
    # beyond the paper (several classes only): which classes a refined proposal is output as.
    # "every": one box per class, scored by that class's probability (Faster R-CNN); "best":
    # one box, of its most probable non-background class (the official AVOD-based code). On
    # held-out scenes the two differed by at most 0.25 AP in any class (docs/experiments.md, "Each
    # proposal once, as its most probable class (`model.class_assign=best`)")
    class_assign: str = "every"
    dropout: float = 0.5
    # -- TLNet stereo fusion
    fusion_rpn: str = "reweight"  # "reweight" | "add" | "concat"
    fusion_refine: str = "reweight"
    coherence: str = "cosine"  # s_i: "cosine" (paper) | "official" (mean-centred, clamped at 0)
    # what reweighting scales by s_i: "raw" RoI features (paper) | "official": the mean-centred
    # maps (unit-norm in the RPN) the official code feeds its heads (tlnet.model.coherence)
    fused_maps: str = "raw"
    # (RPN, refinement): s_i is measured on RoI crops this many times finer than the head's
    # 5x5 / 7x7 input, which are then average-pooled (the paper does not say; the official
    # code measures on 16x16 and 32x32 crops). 1: on the head's input itself.
    coherence_pool: tuple = (3, 4)
    # -- beyond the paper: the stereo depth alignment of the final boxes (inference only)
    stereo_align: bool = False
    align: AlignConfig = field(default_factory=AlignConfig)

@dataclass(slots=True)
class TrainConfig:
    stage_iters: tuple = (20000, 40000, 60000, 20000)  # objectness, +RPN, +refinement, SGD
    lr: float = 1e-4
    sgd_lr: float = 1e-4
    sgd_momentum: float = 0.9
    weight_decay: float = 5e-3  # L2 on all parameters (paper)
    grad_clip: float = 0.0  # per-tensor norm clip (official: 1.0); 0 disables
    seed: int = 0
    checkpoint_every: int = 2000
    log_every: int = 20
    val_every: int = 0  # 0: only at the end
    val_frames: int = 200
    flip: float = 0.0  # probability of the horizontal-flip augmentation per iteration (paper and official: none)
    skip_empty: bool = True  # skip frames without ground-truth objects of the classes (official)
    device: str = "auto"  # "auto": CUDA when present
    threads: int = 0  # torch CPU threads, 0: default
    # "fp32" | "bf16" | "fp16": the CNN and heads under autocast (tlnet.model.precision);
    # falls back to fp32 with a notice where the device has no fast path. Weights and
    # checkpoints stay float32. Also used by validation, `tlnet infer` and `tlnet detect`.
    precision: str = "bf16"
    channels_last: bool = True  # NHWC convolutions (faster with oneDNN and cuDNN)
    workers: int = 1  # DataLoader processes decoding and resizing frames ahead of the step; 0: in the step
    # frames per step and process (the paper: 1). The losses are averaged over the step's frames;
    # under torchrun a step takes batch_size frames on each of the K processes. stage_iters
    # counts steps, and lr is not scaled by the batch (README, "Several frames per step")
    batch_size: int = 1
    # decay of an exponential moving average of the weights, which final.pt then holds (0: none,
    # final.pt the last step's weights, as the paper)
    ema: float = 0.0


@dataclass(slots=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    preset: str = "paper"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _paper() -> Config:
    return Config(preset="paper")


def _cpu() -> Config:
    c = Config(preset="cpu")
    m = c.model
    m.widths = (16, 32, 64, 96, 96)
    m.convs_per_block = (1, 1, 2, 2, 2)
    m.batchnorm = True
    m.pyramid_channels = 16
    m.image_height, m.image_width = 256, 832
    m.rpn_topk = 256
    m.rpn_pre_nms = 2000
    m.rpn_fc = 128
    m.refine_fc = 256
    m.refine_fc_layers = 2
    m.refine_batch = 256
    m.rpn_batch = 256
    m.max_anchors = 12000
    # the paper's 1.8-cell radius is 57.6 px at 384x1248, i.e. 1.2 cells of the 8x26 grid at
    # 832x256 (the same radius in original-image pixels). A 0.5 m anchor stride keeps the
    # anchors that pass the filter under the cap.
    m.objectness.radius = 1.2
    m.anchor_stride = 0.5
    m.anchor_stride_small = 0.25
    m.dropout = 0.2  # short schedules learn faster with less dropout
    # s_i on the heads' own crops: finer crops (e.g. 1,4 = 28x28 for refinement) scored higher
    # on synthetic data but more than double a training step on this CPU (RoIAlign backward),
    # which breaks the 30-minute budget (docs/experiments.md, "Coherence on finer crops for the
    # `cpu` preset (`model.coherence_pool=1,4`)")
    m.coherence_pool = (1, 1)
    t = c.train
    t.stage_iters = CPU_STEREO_ITERS  # stereo alone on 2 cores: 30 min (see below)
    t.lr = 1e-3
    t.sgd_lr = 1e-3
    t.weight_decay = 1e-5
    t.checkpoint_every = 500
    t.val_frames = 100
    # 1,000 synthetic frames seen a few times each: mirrored frames double their variety (the
    # official code meant to flip too; every `cpu` figure of docs/results.md is with it)
    t.flip = 0.5
    return c


# The cpu schedules, from benchmarks/train_speed.py at 832x256 bf16 on the 2-core machine
# (docs/results.md, "The `cpu` preset's schedules"): stereo projects to 26 min of steps, mono's own one
# to 27 (the rest of the 30 minutes goes to loading, checkpoints and validation).
CPU_STEREO_ITERS = (400, 800, 3000, 400)
CPU_MONO_ITERS = (800, 1600, 5600, 800)
# preset -> mode -> stage_iters that replace the preset's own for that mode (before overrides)
MODE_SCHEDULES = {"cpu": {"mono": CPU_MONO_ITERS}}


def _tiny() -> Config:
    c = _cpu()
    c.preset = "tiny"
    m = c.model
    m.objectness.radius = 0.8
    m.widths = (8, 8, 16, 16, 16)
    m.convs_per_block = (1, 1, 1, 1, 1)
    m.pyramid_channels = 8
    m.image_height, m.image_width = 64, 192
    m.rpn_topk = 64
    m.rpn_fc = 32
    m.refine_fc = 32
    m.refine_batch = 64
    m.rpn_batch = 64
    m.max_anchors = 2000
    c.train.stage_iters = (2, 2, 2, 2)
    c.train.checkpoint_every = 4
    c.train.log_every = 1
    c.train.val_frames = 4
    c.train.precision = "fp32"  # tests compare against float64 references; bf16 has its own tests
    c.train.workers = 0
    return c


def _demo() -> Config:
    c = _cpu()
    c.preset = "demo"
    # the small input: mono and stereo both train within the demo's 10 minutes
    c.model.image_height, c.model.image_width = 128, 416
    # at 416x128 the paper's radius would be 0.6 cells of the 4x13 grid; 0.8 is the smallest
    # that always reaches the cell holding the centre (0.71 cells away at most)
    c.model.objectness.radius = 0.8
    # the stereo depth alignment searches +-3 m rather than 2: at 416 px a box's depth error
    # is larger (measured on 4 demo models and held-out scenes; docs/results.md, "The alignment's span");
    # inference only
    c.model.align.range = 3.0
    c.train.stage_iters = (100, 200, 500, 100)
    c.train.checkpoint_every = 200
    # each run's final.pt the average of its last few hundred steps (a horizon of about 200):
    # three demo seeds at one plan, AP_3D@0.5 mono 5.59 -> 6.11, TLNet 6.12 -> 8.50, aligned
    # 28.84 -> 31.35, and R40 higher on every row (docs/results.md, "The demo")
    c.train.ema = 0.995
    return c


PRESETS = {"paper": _paper, "cpu": _cpu, "demo": _demo, "tiny": _tiny}


def make_config(preset: str = "cpu", overrides=(), mode: str | None = None) -> Config:
    """Build a Config from a preset name, then apply ``section.key=value`` overrides."""
    if preset not in PRESETS:
        raise TLNetError(f"unknown preset '{preset}' (valid: {', '.join(PRESETS)})")
    cfg = PRESETS[preset]()
    preset_classes = tuple(cfg.model.classes)
    if mode is not None:
        apply_override(cfg, f"model.mode={mode}")
    if cfg.model.mode in MODE_SCHEDULES.get(preset, {}):
        cfg.train.stage_iters = MODE_SCHEDULES[preset][cfg.model.mode]
    for item in overrides:
        apply_override(cfg, item)
    if tuple(cfg.model.classes) != preset_classes and \
            not any(str(item).strip().startswith("model.anchor_size") for item in overrides):
        # other classes than the preset's: KITTI's class means until training measures its own
        cfg.model.anchor_size = tuple(v for c in cfg.model.classes for v in KITTI_MEAN_SIZES.get(c, (1.0, 1.0, 1.0)))
    validate(cfg)
    return cfg


# KITTI training-set means (h, w, l), metres: the anchor sizes a config starts from
KITTI_MEAN_SIZES = {"Car": (1.53, 1.63, 3.88), "Pedestrian": (1.76, 0.66, 0.84), "Cyclist": (1.74, 0.60, 1.76)}
SMALL_CLASSES = ("Pedestrian", "Cyclist")  # anchors at model.anchor_stride_small


def class_sizes(m) -> list:
    """[(h, w, l), ...] of a ModelConfig's classes, from its flat anchor_size."""
    a = tuple(m.anchor_size)
    return [tuple(a[3 * k: 3 * k + 3]) for k in range(len(a) // 3)]


def class_stride(m, cls: str) -> float:
    """The anchor stride of one class."""
    return m.anchor_stride_small if cls in SMALL_CLASSES and m.anchor_stride_small > 0 else m.anchor_stride


def class_anchor_cap(m, cls: str) -> int:
    """How many anchors of one class the objectness filter may keep in a frame."""
    if not m.anchor_cap_by_area:
        return m.max_anchors
    return int(round(m.max_anchors * (m.anchor_stride / class_stride(m, cls)) ** 2))


def _parse(text: str, current, name: str):
    try:
        if isinstance(current, bool):
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, tuple):
            parts = [p for p in text.replace("(", "").replace(")", "").split(",") if p.strip()]
            kind = type(current[0]) if current else str
            return tuple(kind(p.strip()) if kind is not str else p.strip() for p in parts)
        return text
    except ValueError:
        raise TLNetError(f"bad value {text!r} for {name} (expected {type(current).__name__})") from None


# Settings that moved into a component's own dataclass: old checkpoints and ``--set`` lines
# still say the old key.
MOVED_KEYS = {**{f"model.objectness_{k}": f"model.objectness.{k}"
                 for k in ("rule", "radius", "box_fraction", "threshold", "fallback")},
              **{f"model.align_{k}": f"model.align.{k}"
                 for k in ("range", "range_frac", "steps", "yaws", "yaw_gain", "rescore", "nms_iou", "vote_iou",
                           "surface")}}

# Options that were measured, not adopted, and removed with their code paths
# (docs/experiments.md): key -> the value that meant "off". A checkpoint holding that value
# loads (the key is dropped); any other value is refused, naming REMOVED_IN.
REMOVED_KEYS = {"model.rpn_class_outputs": False, "model.refine_centre_radius": 0.0, "model.refine_gt_copies": 0,
                "model.refine_gt_shift": 0.15, "model.refine_class_balance": False,
                "model.refine_pos_iou_small": 0.0, "model.refine_neg_iou_small": 0.0,
                "model.refine_iterate": "off", "model.final_vote_iou": 0.0, "model.align_occlusion": False,
                "train.photometric": 0.0, "train.zoom": 1.0, "train.lr_decay": "none"}
REMOVED_IN = "55461c6"  # the last commit that has the options of REMOVED_KEYS, but for:
REMOVED_LATER = {"train.photometric": "ac2ce19", "train.zoom": "d7cc35f", "train.lr_decay": "fe73a29"}


def removed_in(key: str) -> str:
    """The last commit that has the removed option ``key``."""
    return REMOVED_LATER.get(key, REMOVED_IN)


def _removed(key: str) -> TLNetError:
    return TLNetError(f"'{key}' was removed (tried, not adopted: docs/experiments.md); the last commit that has "
                      f"it is {removed_in(key)}")


def canonical_key(key: str) -> str:
    """Today's name of a ``section.key`` (a moved key's new place); a removed option raises
    :class:`TLNetError` naming the last commit that has it."""
    key = key.strip()
    if key in REMOVED_KEYS:
        raise _removed(key)
    return MOVED_KEYS.get(key, key)


def _sections(cfg: Config) -> dict:
    """Dotted prefix -> the dataclass holding that prefix's settings: model, its components
    (model.objectness, model.align), train."""
    out = {}

    def walk(prefix, obj):
        out[prefix] = obj
        for f in dataclasses.fields(obj):
            if dataclasses.is_dataclass(getattr(obj, f.name)):
                walk(f"{prefix}.{f.name}", getattr(obj, f.name))
    walk("model", cfg.model)
    walk("train", cfg.train)
    return out


def config_items(cfg: Config) -> list:
    """[(dotted key, value)] of every setting of a Config (its components' fields included)."""
    return [(f"{prefix}.{f.name}", getattr(obj, f.name)) for prefix, obj in _sections(cfg).items()
            for f in dataclasses.fields(obj) if not dataclasses.is_dataclass(getattr(obj, f.name))]


def apply_override(cfg: Config, item: str) -> None:
    """Apply one ``section.key=value`` override in place (``model.align.range=3``); unknown
    keys are rejected, moved ones (:data:`MOVED_KEYS`) are taken at their new place."""
    if "=" not in item:
        raise TLNetError(f"override {item!r} is not of the form section.key=value")
    key, value = item.split("=", 1)
    key = canonical_key(key)
    sections = _sections(cfg)
    prefix, _, name = key.rpartition(".")
    obj = sections.get(prefix)
    if obj is None or name not in {f.name for f in dataclasses.fields(obj)} or dataclasses.is_dataclass(
            getattr(obj, name)):
        raise TLNetError(f"unknown config key '{key}' (valid: {', '.join(k for k, _ in config_items(cfg))})")
    setattr(obj, name, _parse(value.strip(), getattr(obj, name), key))


# ----------------------------------------------------------------------------- validation
# Every field of ModelConfig and TrainConfig has one rule, (check, description): check(value)
# is True for a valid value, and a failure reads "KEY must be DESCRIPTION, got VALUE". The
# checks test the type as well as the range: _parse types command-line overrides, but a
# checkpoint's saved dict (config_from_dict) or code can hold anything.


# exact Python types: a numpy scalar would pass isinstance but is refused by the
# weights_only checkpoint reader, so a config holding one could never be loaded back
def _is_int(v) -> bool:
    return type(v) is int


def _is_number(v) -> bool:  # finite: nan passes no comparison and inf no sensible range
    return type(v) in (int, float) and math.isfinite(v)


def _integer(lo: int, note: str = ""):
    return (lambda v: _is_int(v) and v >= lo), f"an integer >= {lo}{note}"


def _positive():
    return (lambda v: _is_number(v) and v > 0), "a number > 0"


def _non_negative(note: str = ""):
    return (lambda v: _is_number(v) and v >= 0), f"a number >= 0{note}"


def _between(lo, hi, *, below_hi: bool = False, note: str = ""):
    """A number in [lo, hi], or in [lo, hi) with ``below_hi``."""
    if below_hi:
        return (lambda v: _is_number(v) and lo <= v < hi), f"in [{lo}, {hi}){note}"
    return (lambda v: _is_number(v) and lo <= v <= hi), f"in [{lo}, {hi}]{note}"


def _one_of(*options):
    return (lambda v: isinstance(v, str) and v in options), f"one of {', '.join(options)}"


def _entries(n: int, entry_ok, description: str, pair_ok=None):
    """A tuple (or a list) of ``n`` entries passing ``entry_ok`` (and, for pairs, ``pair_ok``)."""
    def ok(v):
        return (isinstance(v, (tuple, list)) and len(v) == n and all(entry_ok(x) for x in v)
                and (pair_ok is None or pair_ok(*v)))
    return ok, description


_FLAG = ((lambda v: isinstance(v, bool)), "true or false")
_FRACTION = _between(0, 1)
_IOU = _between(0, 1)
# The classes the KITTI evaluation scores (tlnet.evaluation.kitti.CLASSES, kept equal by
# tests/test_config.py; not imported, so that this module loads without the evaluator).
# Another KITTI type (Van, Truck, ...) would train but could never be evaluated.
EVALUATED_CLASSES = ("Car", "Pedestrian", "Cyclist")

MODEL_RULES = {
    "mode": _one_of("mono", "stereo"),
    "widths": _entries(5, lambda x: _is_int(x) and x >= 1, "5 integers >= 1 (conv1..conv5 channels)"),
    "convs_per_block": _entries(5, lambda x: _is_int(x) and x >= 1, "5 integers >= 1 (conv1..conv5)"),
    "batchnorm": _FLAG,
    "pyramid_channels": _integer(1),
    "rpn_channels": _integer(1),
    # the backbone downsamples by 32 (pool5): the objectness grid needs whole cells
    "image_height": ((lambda v: _is_int(v) and v >= 32 and v % 32 == 0), "a multiple of 32 (>= 32)"),
    "image_width": ((lambda v: _is_int(v) and v >= 32 and v % 32 == 0), "a multiple of 32 (>= 32)"),
    "pixel_mean": _entries(3, lambda x: _is_number(x) and 0 <= x <= 255, "3 numbers in [0, 255] (RGB)"),
    "objectness.rule": _one_of("paper", "official"),
    "objectness.radius": _positive(),
    # a half-extent as a fraction of the 2D box: 0.5 is the whole box, 0 the centre cell only
    "objectness.box_fraction": _between(0, 0.5),
    "objectness.threshold": _FRACTION,
    "objectness.fallback": _FRACTION,
    "classes": ((lambda v: isinstance(v, (tuple, list)) and 1 <= len(v) <= len(EVALUATED_CLASSES)
                 and len(set(v)) == len(v) and all(x in EVALUATED_CLASSES for x in v)),
                f"1 to 3 different classes of {', '.join(EVALUATED_CLASSES)} (the classes the KITTI evaluation "
                "scores)"),
    "anchor_stride": _positive(),
    "anchor_stride_small": _non_negative(" (0: model.anchor_stride)"),
    "anchor_depth": _entries(2, _is_number, "(near, far) metres with 0 <= near < far",
                             pair_ok=lambda near, far: 0 <= near < far),
    # x is lateral: left of the camera is negative
    "anchor_lateral": _entries(2, _is_number, "(left, right) metres with left < right",
                               pair_ok=lambda left, right: left < right),
    # 0 or less would keep anchors on or behind the camera, whose projections are meaningless
    "anchor_min_depth": _positive(),
    # the count per class is checked against model.classes in validate()
    "anchor_size": ((lambda v: isinstance(v, (tuple, list)) and len(v) >= 3 and len(v) % 3 == 0
                     and all(_is_number(x) and x > 0 for x in v)),
                    "3 numbers > 0 per class ((h, w, l) metres, classes in order)"),
    "max_anchors": _integer(1),
    "anchor_cap_by_area": _FLAG,
    "rpn_sample_per_class": _FLAG,
    "rpn_roi_size": _integer(1),
    "roi_sampling": _integer(1),
    "rpn_fc": _integer(1),
    "rpn_pos_iou": _IOU,
    "rpn_neg_iou": _IOU,
    "rpn_batch": _integer(1),
    "rpn_pos_fraction": _FRACTION,
    "rpn_nms_iou": _IOU,
    "rpn_pre_nms": _integer(1),
    "rpn_topk": _integer(1),
    "refine_roi_size": _integer(1),
    "refine_fc": _integer(1),
    "refine_fc_layers": _integer(1),  # the heads sit on the trunk's last layer
    "refine_pos_iou": _IOU,
    "refine_neg_iou": _IOU,
    "refine_batch": _integer(1),
    "refine_pos_fraction": _FRACTION,
    "add_gt_proposals": _FLAG,
    "refine_jitter_copies": _integer(0, " (0: none)"),
    "refine_depth_jitter": _non_negative(),
    "refine_geometry": _FLAG,
    "refine_context": ((lambda v: _is_number(v) and (v == 0 or v >= 1)), "0 (off) or a number >= 1"),
    "orientation": _one_of("local", "global"),
    "final_nms_iou": _IOU,
    "final_topk": _integer(1),
    "score_threshold": _between(0, 1),
    "class_assign": _one_of("every", "best"),
    "dropout": _between(0, 1, below_hi=True),  # 1 would zero every activation
    "fusion_rpn": _one_of("reweight", "add", "concat"),
    "fusion_refine": _one_of("reweight", "add", "concat"),
    "coherence": _one_of("cosine", "official"),
    "fused_maps": _one_of("raw", "official"),
    "coherence_pool": _entries(2, lambda x: _is_int(x) and x >= 1, "2 integers >= 1 (RPN, refinement)"),
    "stereo_align": _FLAG,
    "align.range": _positive(),
    "align.range_frac": _between(0, 1),
    "align.steps": _integer(3),
    "align.yaws": _integer(0, " (0: the heading is kept)"),
    "align.yaw_gain": _between(0, 1),
    "align.rescore": _FLAG,
    "align.rescore_weight": _between(0, 1),
    "align.nms_iou": _IOU,
    "align.vote_iou": _IOU,
    "align.surface": _FLAG,
}

TRAIN_RULES = {
    # a stage may be skipped (0), but a run trains at least one iteration (total checked below)
    "stage_iters": _entries(4, lambda x: _is_int(x) and x >= 0,
                            "4 integers >= 0 (objectness, rpn, refinement, sgd)"),
    "lr": _positive(),
    "sgd_lr": _positive(),
    "sgd_momentum": _between(0, 1, below_hi=True),
    "weight_decay": _non_negative(),
    "grad_clip": _non_negative(" (0: no clipping)"),
    # torch.manual_seed takes at most 64 bits; numpy's generators no negative seed
    "seed": ((lambda v: _is_int(v) and 0 <= v < 2 ** 64), "an integer in [0, 2**64)"),
    "checkpoint_every": _integer(1),  # training takes iterations modulo these two
    "log_every": _integer(1),
    "val_every": _integer(0, " (0: only at the end)"),
    "val_frames": _integer(0, " (0: every frame of the split)"),  # tlnet.training._validate
    "flip": _between(0, 1, note=" (a probability)"),
    "skip_empty": _FLAG,
    # the syntax only: whether the device exists is checked when the run starts
    "device": ((lambda v: isinstance(v, str) and re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", v) is not None),
               "auto, cpu, cuda, cuda:N or mps"),
    "threads": _integer(0, " (0: torch's default)"),
    "precision": _one_of(*PRECISIONS),
    "channels_last": _FLAG,
    "workers": _integer(0, " (0: frames load in the training step)"),
    "batch_size": _integer(1, " (frames per step and process)"),
    "ema": _between(0, 1, below_hi=True, note=" (0: no average)"),
}

RULES = {**{f"model.{k}": r for k, r in MODEL_RULES.items()}, **{f"train.{k}": r for k, r in TRAIN_RULES.items()}}


def validate(cfg: Config) -> None:
    """Raise :class:`TLNetError` naming the first invalid setting and its valid range."""
    if not isinstance(cfg.preset, str):
        raise TLNetError(f"preset must be a name, got {cfg.preset!r}")
    for key, value in config_items(cfg):
        ok, description = RULES[key]  # a KeyError here: a new field without a rule
        if not ok(value):
            raise TLNetError(f"{key} must be {description}, got {value!r}")
    # rules between fields (each is valid on its own by now)
    m, t = cfg.model, cfg.train
    for stage in ("rpn", "refine"):
        pos, neg = getattr(m, f"{stage}_pos_iou"), getattr(m, f"{stage}_neg_iou")
        if neg > pos:  # a box between the two would be a positive and a negative at once
            raise TLNetError(f"model.{stage}_neg_iou must be <= model.{stage}_pos_iou, got {neg} > {pos}")
    if len(m.anchor_size) != 3 * len(m.classes):
        raise TLNetError(f"model.anchor_size must hold 3 numbers (h, w, l) for each of the {len(m.classes)} "
                         f"classes {','.join(m.classes)}, got {len(m.anchor_size)}")
    if m.anchor_min_depth >= m.anchor_depth[1]:
        raise TLNetError(f"model.anchor_min_depth must be below the far end of model.anchor_depth (no anchor would "
                         f"be left), got {m.anchor_min_depth} >= {m.anchor_depth[1]}")
    if sum(t.stage_iters) < 1:
        raise TLNetError(f"train.stage_iters must total at least 1 iteration, got {tuple(t.stage_iters)}")


# Settings added after checkpoints were first written: a checkpoint that lacks one was
# trained with this value (not with today's default).
LEGACY_VALUES = {"model": {"coherence_pool": (1, 1), "roi_sampling": 2, "fused_maps": "raw",
                           "refine_jitter_copies": 0, "refine_depth_jitter": 0.0, "anchor_stride_small": 0.0,
                           "anchor_cap_by_area": False, "rpn_sample_per_class": False,
                           "refine_geometry": False,
                           "refine_context": 0.0},
                 "train": {"flip": 0.0, "precision": "fp32", "channels_last": False}}

# Model settings that only steer inference (no parameter depends on them): the ones
# ``tlnet infer --set`` may change on a trained checkpoint.
INFERENCE_KEYS = ("objectness.threshold", "objectness.fallback", "max_anchors", "anchor_cap_by_area",
                  "roi_sampling", "rpn_nms_iou", "rpn_pre_nms", "rpn_topk",
                  "final_nms_iou", "final_topk", "score_threshold", "class_assign", "stereo_align",
                  *(f"align.{f.name}" for f in dataclasses.fields(AlignConfig)))
# Run settings that inference honours too: the numeric precision and the memory layout.
INFERENCE_TRAIN_KEYS = ("precision", "channels_last")


def check_inference_overrides(overrides) -> None:
    """Refuse any override that is not ``model.KEY=value`` of :data:`INFERENCE_KEYS` or
    ``train.KEY=value`` of :data:`INFERENCE_TRAIN_KEYS`."""
    allowed = [f"model.{k}" for k in INFERENCE_KEYS] + [f"train.{k}" for k in INFERENCE_TRAIN_KEYS]
    for item in overrides:
        key = canonical_key(item.split("=", 1)[0])
        if key not in allowed:
            raise TLNetError(f"'{key}' cannot change at inference; only these settings can: {', '.join(allowed)}")


def apply_inference_overrides(cfg: Config, overrides) -> None:
    """Apply inference-only overrides (:func:`check_inference_overrides`) to a checkpoint's config."""
    check_inference_overrides(overrides)
    for item in overrides:
        apply_override(cfg, item)
    validate(cfg)


def _saved_items(d: dict):
    """(dotted key, value) of a saved config's model and train sections, nested mappings
    (the components' sections) walked into."""
    def walk(prefix, values):
        for k, v in values.items():
            if isinstance(v, dict):
                yield from walk(f"{prefix}.{k}", v)
            else:
                yield f"{prefix}.{k}", v
    for section in ("model", "train"):
        yield from walk(section, d.get(section, {}))


def config_from_dict(d: dict) -> Config:
    """Rebuild a Config saved with :meth:`Config.to_dict` (e.g. from a checkpoint).

    A key an old checkpoint lacks gets its :data:`LEGACY_VALUES` entry (else today's
    default); a moved key (:data:`MOVED_KEYS`) is read at its new place; a removed option
    (:data:`REMOVED_KEYS`) is dropped where it holds its "off" value. A key this version does
    not know, a removed option switched on, or a value :func:`validate` refuses, raises
    :class:`TLNetError` (the caller adds the file)."""
    if not isinstance(d, dict):
        raise TLNetError(f"checkpoint config must be a mapping, got {type(d).__name__}")
    for section in ("model", "train"):
        if not isinstance(d.get(section, {}), dict):
            raise TLNetError(f"checkpoint config section '{section}' must be a mapping, "
                             f"got {type(d[section]).__name__}")
    cfg = Config(preset=d.get("preset", "custom"))
    for section, values in LEGACY_VALUES.items():
        for k, v in values.items():
            setattr(getattr(cfg, section), k, v)
    sections = _sections(cfg)
    unknown = [str(k) for k in d if k not in ("model", "train", "preset")]
    for key, value in _saved_items(d):
        value = tuple(value) if isinstance(value, list) else value  # JSON and old pickles hold lists
        if key in REMOVED_KEYS:
            if value == REMOVED_KEYS[key]:
                continue
            raise TLNetError(f"checkpoint config sets {key}={value!r}: {_removed(key).problem}")
        key = MOVED_KEYS.get(key, key)
        prefix, _, name = key.rpartition(".")
        obj = sections.get(prefix)
        if obj is None or name not in {f.name for f in dataclasses.fields(obj)} or dataclasses.is_dataclass(
                getattr(obj, name)):
            unknown.append(key)
            continue
        setattr(obj, name, value)
    if unknown:
        # a setting this version would silently ignore could change what the weights mean
        raise TLNetError(f"checkpoint config has unknown key(s) {', '.join(unknown)} (written by a newer tlnet?)")
    try:
        validate(cfg)
    except TLNetError as exc:
        raise TLNetError(f"checkpoint config: {exc.problem}") from None
    return cfg
