"""Typed configuration with named presets, command-line overrides and strict keys.

A configuration is a :class:`Config` of nested frozen-free dataclasses
(``model``, ``train``). Presets are functions returning a full Config:

* ``paper``: the paper's setup (VGG-16 widths, 384x1248 input, K = 1024,
  20k/40k/60k/20k iterations, Adam 1e-4 then SGD, L2 5e-3) — a GPU job;
* ``cpu``: reduced widths at 832x256 (two thirds of the paper's width, so two thirds of
  its disparity pixels), with the longest schedule a stereo run trains in 30 minutes on a
  2-core CPU, and for ``--mode mono`` a longer schedule of its own that also fills 30
  minutes (:data:`MODE_SCHEDULES`);
* ``demo``: the ``cpu`` model with a short schedule, for ``tlnet demo``;
* ``tiny``: a few-second configuration for tests.

Overrides are ``section.key=value`` strings (``--set train.lr=3e-4``); unknown keys raise
:class:`TLNetError` listing the valid ones, and values are parsed to the field's type.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from .errors import TLNetError

PRECISIONS = ("fp32", "bf16", "fp16")  # train.precision (tlnet.model.precision)


@dataclass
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
    objectness_rule: str = "paper"  # "paper": dist to projected 3D centre < radius*cell; "official": central 2D-box region
    objectness_radius: float = 1.8  # in cell widths (paper rule)
    objectness_box_fraction: float = 0.25  # half-extent of the central region (official rule)
    objectness_threshold: float = 0.3  # keep anchors whose cell probability passes it
    objectness_fallback: float = 0.01  # threshold used when no anchor passes
    # -- 3D anchors on the ground plane
    classes: tuple = ("Car",)
    anchor_stride: float = 0.25
    anchor_depth: tuple = (0.0, 70.0)
    anchor_lateral: tuple = (-40.0, 40.0)  # x range before the frustum test
    anchor_min_depth: float = 1.0  # anchors nearer than this (centre depth) are dropped
    anchor_size: tuple = (1.53, 1.63, 3.88)  # (h, w, l) class mean; recomputed from the training labels
    max_anchors: int = 60000  # cap after the objectness filter (highest probability first)
    # -- RPN
    rpn_roi_size: int = 5
    roi_sampling: int = 2  # RoIAlign sampling points per bin and axis (both stages)
    rpn_fc: int = 256
    rpn_pos_iou: float = 0.5  # BEV IoU (axis-aligned, GT ortho-rotated) for positives
    rpn_neg_iou: float = 0.4  # and below this for negatives
    rpn_batch: int = 512
    rpn_pos_fraction: float = 0.5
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
    # tenths of a metre off, and learns no depth correction (docs/results.md, depth probe).
    refine_jitter_copies: int = 4
    refine_depth_jitter: float = 2.0
    orientation: str = "local"  # "local": vector of alpha (paper); "global": of ry (official code)
    final_nms_iou: float = 0.01  # axis-aligned BEV IoU, as the official code
    final_topk: int = 100
    score_threshold: float = 0.05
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


@dataclass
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


@dataclass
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
    m.objectness_radius = 1.2
    m.anchor_stride = 0.5
    m.dropout = 0.2  # short schedules learn faster with less dropout
    # s_i on the heads' own crops: finer crops (e.g. 1,4 = 28x28 for refinement) scored higher
    # on synthetic data but more than double a training step on this CPU (RoIAlign backward),
    # which breaks the 30-minute budget (docs/results.md)
    m.coherence_pool = (1, 1)
    t = c.train
    t.stage_iters = CPU_STEREO_ITERS  # stereo alone on 2 cores: 30 min (docs/results.md)
    t.lr = 1e-3
    t.sgd_lr = 1e-3
    t.weight_decay = 1e-5
    t.checkpoint_every = 500
    t.val_frames = 100
    # 1,000 synthetic frames seen a few times each: mirrored frames halve the overfitting
    # (the official code meant to flip too; docs/results.md)
    t.flip = 0.5
    return c


# The cpu schedules, from benchmarks/train_speed.py at 832x256 bf16 on the 2-core machine
# (docs/results.md, "The cpu preset"): stereo projects to 26 min of steps, mono's own one
# to 27 (the rest of the 30 minutes goes to loading, checkpoints and validation).
CPU_STEREO_ITERS = (400, 800, 3000, 400)
CPU_MONO_ITERS = (800, 1600, 5600, 800)
# preset -> mode -> stage_iters that replace the preset's own for that mode (before overrides)
MODE_SCHEDULES = {"cpu": {"mono": CPU_MONO_ITERS}}


def _tiny() -> Config:
    c = _cpu()
    c.preset = "tiny"
    m = c.model
    m.objectness_radius = 0.8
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
    c.model.objectness_radius = 0.8
    c.train.stage_iters = (100, 200, 500, 100)
    c.train.checkpoint_every = 200
    return c


PRESETS = {"paper": _paper, "cpu": _cpu, "demo": _demo, "tiny": _tiny}


def make_config(preset: str = "cpu", overrides=(), mode: str | None = None) -> Config:
    """Build a Config from a preset name, then apply ``section.key=value`` overrides."""
    if preset not in PRESETS:
        raise TLNetError(f"unknown preset '{preset}' (valid: {', '.join(PRESETS)})")
    cfg = PRESETS[preset]()
    if mode is not None:
        apply_override(cfg, f"model.mode={mode}")
    if cfg.model.mode in MODE_SCHEDULES.get(preset, {}):
        cfg.train.stage_iters = MODE_SCHEDULES[preset][cfg.model.mode]
    for item in overrides:
        apply_override(cfg, item)
    validate(cfg)
    return cfg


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


def apply_override(cfg: Config, item: str) -> None:
    """Apply one ``section.key=value`` override in place; unknown keys are rejected."""
    if "=" not in item:
        raise TLNetError(f"override {item!r} is not of the form section.key=value")
    key, value = item.split("=", 1)
    key = key.strip()
    sections = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(getattr(cfg, f.name))}
    valid = [f"{s}.{f.name}" for s, obj in sections.items() for f in dataclasses.fields(obj)]
    if "." not in key or key.split(".", 1)[0] not in sections:
        raise TLNetError(f"unknown config key '{key}' (valid: {', '.join(valid)})")
    sec, name = key.split(".", 1)
    obj = sections[sec]
    if name not in {f.name for f in dataclasses.fields(obj)}:
        raise TLNetError(f"unknown config key '{key}' (valid: {', '.join(valid)})")
    setattr(obj, name, _parse(value.strip(), getattr(obj, name), key))


def validate(cfg: Config) -> None:
    m = cfg.model
    choices = {
        "model.mode": (m.mode, ("mono", "stereo")),
        "model.objectness_rule": (m.objectness_rule, ("paper", "official")),
        "model.orientation": (m.orientation, ("local", "global")),
        "model.fusion_rpn": (m.fusion_rpn, ("reweight", "add", "concat")),
        "model.fusion_refine": (m.fusion_refine, ("reweight", "add", "concat")),
        "model.coherence": (m.coherence, ("cosine", "official")),
        "model.fused_maps": (m.fused_maps, ("raw", "official")),
    }
    for key, (val, allowed) in choices.items():
        if val not in allowed:
            raise TLNetError(f"{key} must be one of {', '.join(allowed)}, got '{val}'")
    if len(m.coherence_pool) != 2 or min(m.coherence_pool) < 1:
        raise TLNetError(f"model.coherence_pool needs 2 entries >= 1 (RPN, refinement), got {m.coherence_pool}")
    if m.refine_jitter_copies < 0 or m.refine_depth_jitter < 0:
        raise TLNetError("model.refine_jitter_copies and model.refine_depth_jitter must be >= 0, got "
                         f"{m.refine_jitter_copies} and {m.refine_depth_jitter}")
    for key in ("roi_sampling", "max_anchors", "rpn_pre_nms", "rpn_topk", "final_topk"):
        if getattr(m, key) < 1:
            raise TLNetError(f"model.{key} must be >= 1, got {getattr(m, key)}")
    for key in ("rpn_nms_iou", "final_nms_iou", "objectness_threshold", "objectness_fallback"):
        if not 0.0 <= getattr(m, key) <= 1.0:
            raise TLNetError(f"model.{key} must lie in [0, 1], got {getattr(m, key)}")
    if m.score_threshold < 0:
        raise TLNetError(f"model.score_threshold must be >= 0, got {m.score_threshold}")
    if not 0.0 <= cfg.train.flip <= 1.0:
        raise TLNetError(f"train.flip is a probability in [0, 1], got {cfg.train.flip}")
    if len(m.widths) != 5 or len(m.convs_per_block) != 5:
        raise TLNetError("model.widths and model.convs_per_block need 5 entries (conv1..conv5)")
    if m.image_height % 32 or m.image_width % 32:
        raise TLNetError(f"model.image_height/width must be multiples of 32, got {m.image_height}x{m.image_width}")
    if cfg.train.precision not in PRECISIONS:
        raise TLNetError(f"train.precision must be one of {', '.join(PRECISIONS)}, got '{cfg.train.precision}'")
    if cfg.train.workers < 0:
        raise TLNetError(f"train.workers must be >= 0, got {cfg.train.workers}")
    if len(cfg.train.stage_iters) != 4:
        raise TLNetError("train.stage_iters needs 4 entries (objectness, rpn, refinement, sgd)")


# Settings added after checkpoints were first written: a checkpoint that lacks one was
# trained with this value (not with today's default).
LEGACY_VALUES = {"model": {"coherence_pool": (1, 1), "roi_sampling": 2, "fused_maps": "raw",
                           "refine_jitter_copies": 0, "refine_depth_jitter": 0.0},
                 "train": {"flip": 0.0, "precision": "fp32", "channels_last": False}}

# Model settings that only steer inference (no parameter depends on them): the ones
# ``tlnet infer --set`` may change on a trained checkpoint.
INFERENCE_KEYS = ("objectness_threshold", "objectness_fallback", "max_anchors", "roi_sampling", "rpn_nms_iou",
                  "rpn_pre_nms", "rpn_topk", "final_nms_iou", "final_topk", "score_threshold")
# Run settings that inference honours too: the numeric precision and the memory layout.
INFERENCE_TRAIN_KEYS = ("precision", "channels_last")


def check_inference_overrides(overrides) -> None:
    """Refuse any override that is not ``model.KEY=value`` of :data:`INFERENCE_KEYS` or
    ``train.KEY=value`` of :data:`INFERENCE_TRAIN_KEYS`."""
    allowed = [f"model.{k}" for k in INFERENCE_KEYS] + [f"train.{k}" for k in INFERENCE_TRAIN_KEYS]
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key not in allowed:
            raise TLNetError(f"'{key}' cannot change at inference; only these settings can: {', '.join(allowed)}")


def apply_inference_overrides(cfg: Config, overrides) -> None:
    """Apply inference-only overrides (:func:`check_inference_overrides`) to a checkpoint's config."""
    check_inference_overrides(overrides)
    if not overrides:
        return  # a checkpoint's own config is taken as it was saved
    for item in overrides:
        apply_override(cfg, item)
    validate(cfg)


def config_from_dict(d: dict) -> Config:
    """Rebuild a Config saved with :meth:`Config.to_dict` (e.g. from a checkpoint)."""
    def build(cls, values, section):
        kwargs = dict(LEGACY_VALUES.get(section, {}))
        for f in dataclasses.fields(cls):
            if f.name in values:
                v = values[f.name]
                kwargs[f.name] = tuple(v) if isinstance(v, list) else v
        return cls(**kwargs)
    return Config(model=build(ModelConfig, d.get("model", {}), "model"),
                  train=build(TrainConfig, d.get("train", {}), "train"),
                  preset=d.get("preset", "custom"))
