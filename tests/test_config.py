import dataclasses
import functools
import re

import pytest

from tlnet.config import (LEGACY_VALUES, MOVED_KEYS, PRESETS, REMOVED_IN, REMOVED_KEYS, RULES, Config, ModelConfig,
                          removed_in,
                          TrainConfig, apply_inference_overrides, canonical_key, config_from_dict, config_items, make_config,
                          validate)
from tlnet.errors import TLNetError


def test_presets_and_overrides():
    paper = make_config("paper")
    assert paper.model.widths == (64, 128, 256, 512, 512) and paper.model.image_height == 384
    assert paper.train.stage_iters == (20000, 40000, 60000, 20000) and paper.model.rpn_topk == 1024
    cfg = make_config("cpu", ["train.lr=3e-4", "model.batchnorm=false", "model.widths=8,8,16,16,16"], mode="mono")
    assert cfg.train.lr == 3e-4 and cfg.model.batchnorm is False and cfg.model.widths == (8, 8, 16, 16, 16)
    assert cfg.model.mode == "mono"
    assert config_from_dict(cfg.to_dict()) == cfg


def test_unknown_key_lists_valid_ones():
    with pytest.raises(TLNetError) as err:
        make_config("cpu", ["train.learning_rate=1"])
    assert "unknown config key 'train.learning_rate'" in str(err.value) and "train.lr" in str(err.value)
    with pytest.raises(TLNetError, match="unknown preset 'gpu'"):
        make_config("gpu")


def test_bad_values_rejected():
    with pytest.raises(TLNetError, match="bad value 'fast' for train.lr"):
        make_config("cpu", ["train.lr=fast"])
    with pytest.raises(TLNetError, match="model.fusion_rpn must be one of reweight, add, concat"):
        make_config("cpu", ["model.fusion_rpn=mean"])
    with pytest.raises(TLNetError, match="model.image_height must be a multiple of 32"):
        make_config("cpu", ["model.image_height=100"])


def test_checkpoints_without_newer_keys_keep_the_behaviour_they_were_trained_with():
    from tlnet.config import config_from_dict

    cfg = config_from_dict({"model": {"mode": "stereo"}, "train": {}})
    assert cfg.model.coherence_pool == (1, 1) and cfg.train.flip == 0.0 and cfg.model.roi_sampling == 2
    assert cfg.model.fused_maps == "raw"
    assert config_from_dict(make_config("paper").to_dict()).model.coherence_pool == (3, 4)


def test_bad_flip_probability_and_coherence_pool_are_rejected():
    with pytest.raises(TLNetError, match="train.flip"):
        make_config("cpu", ["train.flip=1.5"])
    with pytest.raises(TLNetError, match="coherence_pool"):
        make_config("cpu", ["model.coherence_pool=0,4"])
    for bad, key in (("model.rpn_topk=0", "rpn_topk"), ("model.final_nms_iou=1.5", "final_nms_iou"),
                     ("model.score_threshold=-1", "score_threshold"), ("model.fused_maps=centred", "fused_maps")):
        with pytest.raises(TLNetError, match=key):
            make_config("cpu", [bad])


def test_cpu_preset_gives_mono_its_own_30_minute_schedule():
    from tlnet.config import CPU_MONO_ITERS, CPU_STEREO_ITERS

    stereo, mono = make_config("cpu", mode="stereo"), make_config("cpu", mode="mono")
    assert (stereo.model.image_width, stereo.model.image_height) == (832, 256)
    assert stereo.train.stage_iters == CPU_STEREO_ITERS and mono.train.stage_iters == CPU_MONO_ITERS
    assert sum(CPU_MONO_ITERS) > sum(CPU_STEREO_ITERS)
    # an explicit schedule wins (mono at stereo's iteration count), and other presets are untouched
    eq = make_config("cpu", ["train.stage_iters=400,800,3000,400"], mode="mono")
    assert eq.train.stage_iters == CPU_STEREO_ITERS
    assert make_config("demo", mode="mono").train.stage_iters == make_config("demo", mode="stereo").train.stage_iters
    assert make_config("demo").model.image_width == 416


# ----------------------------------------------------------------------------- every value validated

BAD_VALUES = [
    # (override, fragment of the message)
    ("model.dropout=2", "model.dropout must be in [0, 1), got 2.0"),
    ("model.dropout=1", "model.dropout must be in [0, 1)"),
    ("model.dropout=-0.1", "model.dropout must be in [0, 1)"),
    ("model.anchor_stride=0", "model.anchor_stride must be a number > 0"),
    ("model.anchor_stride=nan", "model.anchor_stride must be a number > 0, got nan"),
    ("model.anchor_depth=70,0", "model.anchor_depth must be (near, far) metres with 0 <= near < far"),
    ("model.anchor_depth=-5,70", "model.anchor_depth must be (near, far)"),
    ("model.anchor_depth=0,70,80", "model.anchor_depth must be (near, far)"),
    ("model.anchor_lateral=40,-40", "model.anchor_lateral must be (left, right) metres with left < right"),
    ("model.anchor_size=1.5,0,3.9", "model.anchor_size must be 3 numbers > 0"),
    ("model.anchor_size=1.5,1.6", "model.anchor_size must be 3 numbers > 0"),
    ("model.anchor_min_depth=0", "model.anchor_min_depth must be a number > 0"),
    ("model.anchor_min_depth=70", "model.anchor_min_depth must be below the far end of model.anchor_depth"),
    ("model.pixel_mean=90,90", "model.pixel_mean must be 3 numbers in [0, 255]"),
    ("model.pixel_mean=300,90,90", "model.pixel_mean must be 3 numbers in [0, 255]"),
    ("model.classes=Truck", "model.classes must be 1 to 3 different classes of Car, Pedestrian, Cyclist"),
    ("model.classes=car", "model.classes must be 1 to 3 different classes of"),
    ("model.classes=Car,Car", "model.classes must be 1 to 3 different classes of"),
    ("model.classes=Car,Pedestrian,Cyclist,Car", "model.classes must be 1 to 3 different classes of"),
    ("model.classes=", "model.classes must be 1 to 3 different classes of"),
    ("model.anchor_size=1.5,1.6", "model.anchor_size must be 3 numbers > 0 per class"),
    ("model.anchor_size=1.5,1.6,3.9,1.7,0.6,0.8", "model.anchor_size must hold 3 numbers (h, w, l) for each of the 1"),
    ("model.anchor_stride_small=-0.1", "model.anchor_stride_small must be"),
    ("model.widths=8,8,0,16,16", "model.widths must be 5 integers >= 1"),
    ("model.widths=8,8,16,16", "model.widths must be 5 integers >= 1"),
    ("model.convs_per_block=1,1,0,1,1", "model.convs_per_block must be 5 integers >= 1"),
    ("model.pyramid_channels=0", "model.pyramid_channels must be an integer >= 1"),
    ("model.rpn_channels=0", "model.rpn_channels must be an integer >= 1"),
    ("model.image_width=0", "model.image_width must be a multiple of 32"),
    ("model.image_height=-64", "model.image_height must be a multiple of 32"),
    ("model.objectness.radius=0", "model.objectness.radius must be a number > 0"),
    ("model.objectness.box_fraction=0.6", "model.objectness.box_fraction must be in [0, 0.5]"),
    ("model.objectness.threshold=1.5", "model.objectness.threshold must be in [0, 1]"),
    ("model.objectness.fallback=-0.1", "model.objectness.fallback must be in [0, 1]"),
    ("model.max_anchors=0", "model.max_anchors must be an integer >= 1"),
    ("model.rpn_roi_size=0", "model.rpn_roi_size must be an integer >= 1"),
    ("model.refine_roi_size=0", "model.refine_roi_size must be an integer >= 1"),
    ("model.roi_sampling=0", "model.roi_sampling must be an integer >= 1"),
    ("model.rpn_fc=0", "model.rpn_fc must be an integer >= 1"),
    ("model.refine_fc=0", "model.refine_fc must be an integer >= 1"),
    ("model.refine_fc_layers=0", "model.refine_fc_layers must be an integer >= 1"),
    ("model.rpn_batch=0", "model.rpn_batch must be an integer >= 1"),
    ("model.refine_batch=0", "model.refine_batch must be an integer >= 1"),
    ("model.rpn_pos_iou=1.01", "model.rpn_pos_iou must be in [0, 1]"),
    ("model.refine_pos_iou=1.01", "model.refine_pos_iou must be in [0, 1]"),
    ("model.rpn_neg_iou=0.6", "model.rpn_neg_iou must be <= model.rpn_pos_iou, got 0.6 > 0.5"),
    ("model.refine_neg_iou=0.7", "model.refine_neg_iou must be <= model.refine_pos_iou, got 0.7 > 0.6"),
    ("model.rpn_pos_fraction=-0.1", "model.rpn_pos_fraction must be in [0, 1]"),
    ("model.refine_pos_fraction=1.5", "model.refine_pos_fraction must be in [0, 1]"),
    ("model.rpn_nms_iou=2", "model.rpn_nms_iou must be in [0, 1]"),
    ("model.rpn_pre_nms=0", "model.rpn_pre_nms must be an integer >= 1"),
    ("model.final_topk=0", "model.final_topk must be an integer >= 1"),
    ("model.score_threshold=1.5", "model.score_threshold must be in [0, 1]"),
    ("model.align.vote_iou=-0.1", "model.align.vote_iou must be in [0, 1], got -0.1"),
    ("model.align_vote_iou=-0.1", "model.align.vote_iou must be in [0, 1], got -0.1"),  # the old key
    ("model.align.steps=2", "model.align.steps must be an integer >= 3"),
    ("model.objectness.rule=box", "model.objectness.rule must be one of paper, official, got 'box'"),
    ("model.refine_jitter_copies=-1", "model.refine_jitter_copies must be an integer >= 0"),
    ("model.refine_depth_jitter=-0.5", "model.refine_depth_jitter must be a number >= 0"),
    ("model.coherence_pool=1,1,1", "model.coherence_pool must be 2 integers >= 1"),
    ("model.orientation=yaw", "model.orientation must be one of local, global, got 'yaw'"),
    ("train.lr=-1", "train.lr must be a number > 0, got -1.0"),
    ("train.lr=0", "train.lr must be a number > 0"),
    ("train.lr=inf", "train.lr must be a number > 0"),
    ("train.sgd_lr=0", "train.sgd_lr must be a number > 0"),
    ("train.sgd_momentum=1", "train.sgd_momentum must be in [0, 1)"),
    ("train.weight_decay=-1e-5", "train.weight_decay must be a number >= 0"),
    ("train.grad_clip=-1", "train.grad_clip must be a number >= 0"),
    ("train.seed=-1", "train.seed must be an integer in [0, 2**64)"),
    ("train.seed=18446744073709551616", "train.seed must be an integer in [0, 2**64)"),
    ("train.log_every=0", "train.log_every must be an integer >= 1, got 0"),
    ("train.checkpoint_every=0", "train.checkpoint_every must be an integer >= 1, got 0"),
    ("train.val_every=-1", "train.val_every must be an integer >= 0"),
    ("train.val_frames=-1", "train.val_frames must be an integer >= 0"),
    ("train.flip=-0.5", "train.flip must be in [0, 1]"),
    ("train.stage_iters=0,0,0,0", "train.stage_iters must total at least 1 iteration"),
    ("train.stage_iters=1,-1,1,1", "train.stage_iters must be 4 integers >= 0"),
    ("train.stage_iters=1,1,1", "train.stage_iters must be 4 integers >= 0"),
    ("train.device=gpu", "train.device must be auto, cpu, cuda, cuda:N or mps, got 'gpu'"),
    ("train.device=cuda:", "train.device must be auto, cpu, cuda, cuda:N or mps"),
    ("train.device=cuda:x", "train.device must be auto, cpu, cuda, cuda:N or mps"),
    ("train.device=CPU", "train.device must be auto, cpu, cuda, cuda:N or mps"),
    ("train.threads=-1", "train.threads must be an integer >= 0"),
    ("train.workers=-1", "train.workers must be an integer >= 0"),
    ("train.precision=fp64", "train.precision must be one of fp32, bf16, fp16"),
]


@pytest.mark.parametrize("override, fragment", BAD_VALUES, ids=[o for o, _ in BAD_VALUES])
def test_every_bad_value_is_refused_naming_the_key(override, fragment):
    with pytest.raises(TLNetError) as err:
        make_config("tiny", [override])
    message = str(err.value)
    assert fragment in message
    assert message.startswith(canonical_key(override.split("=")[0]) + " ")  # the key (today's name) comes first
    assert "\n" not in message


@pytest.mark.parametrize("mode", ["mono", "stereo"])
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_validates_and_survives_a_round_trip(preset, mode):
    cfg = make_config(preset, mode=mode)
    validate(cfg)
    assert config_from_dict(cfg.to_dict()) == cfg
    assert config_from_dict(cfg.to_dict()).to_json() == cfg.to_json()


@pytest.mark.parametrize("override", [
    "model.dropout=0", "model.dropout=0.99", "train.flip=0", "train.flip=1", "train.val_every=0", "train.val_frames=0",
    "train.grad_clip=0", "train.weight_decay=0", "train.sgd_momentum=0", "train.seed=0", "train.threads=0",
    "train.workers=0", "train.stage_iters=0,0,1,0", "train.device=cpu", "train.device=cuda", "train.device=cuda:1",
    "train.device=auto", "model.rpn_pos_iou=0.4", "model.refine_neg_iou=0.6", "model.rpn_nms_iou=1",
    "model.final_nms_iou=0", "model.score_threshold=0", "model.score_threshold=1", "model.objectness.threshold=0",
    "model.objectness.box_fraction=0", "model.objectness.box_fraction=0.5", "model.refine_jitter_copies=0",
    "model.refine_depth_jitter=0", "model.rpn_pos_fraction=1", "model.refine_pos_fraction=0",
    "model.classes=Pedestrian", "model.classes=Cyclist", "model.classes=Car,Pedestrian,Cyclist",
    "model.classes=Cyclist,Car", "model.anchor_lateral=-100,-50",
    "model.anchor_depth=0.5,1.5", "model.anchor_min_depth=1.49", "model.pixel_mean=0,0,0",
    "model.pixel_mean=255,255,255", "model.image_height=32", "model.coherence_pool=1,1", "model.roi_sampling=1",
    "train.checkpoint_every=1", "train.log_every=1", "model.widths=1,1,1,1,1",
])
def test_boundary_values_are_accepted(override):
    make_config("tiny", [override])


def test_rpn_and_refine_iou_may_meet():
    make_config("tiny", ["model.rpn_pos_iou=0.5", "model.rpn_neg_iou=0.5", "model.refine_neg_iou=0.6"])


def test_every_field_has_a_rule():
    keys = {key for key, _ in config_items(make_config("paper"))}
    assert set(RULES) == keys
    # the components' own fields are there, and no component appears as a setting itself
    assert {"model.align.vote_iou", "model.objectness.threshold"} <= keys
    assert not keys & {"model.align", "model.objectness"}


def test_the_model_config_stays_lean():
    # options that were measured and not adopted leave the code (docs/experiments.md); the
    # stereo alignment and the objectness filter keep their settings in their own dataclasses
    assert len(dataclasses.fields(ModelConfig)) <= 55
    assert len(dataclasses.fields(TrainConfig)) <= 20


@pytest.mark.parametrize("key", sorted(REMOVED_KEYS))
def test_a_removed_option_is_refused_naming_the_last_commit_that_has_it(key):
    value = {bool: "true", int: "2", float: "0.3", str: "score"}[type(REMOVED_KEYS[key])]
    with pytest.raises(TLNetError) as err:
        make_config("tiny", [f"{key}={value}"])
    assert str(err.value) == (f"'{key}' was removed (tried, not adopted: docs/experiments.md); the last commit "
                              f"that has it is {removed_in(key)}")


def test_a_checkpoint_holding_a_removed_option_loads_only_at_its_old_default():
    d = make_config("tiny").to_dict()
    for key, off in REMOVED_KEYS.items():
        section, name = key.split(".", 1)
        d[section][name] = off
    assert config_from_dict(d) == make_config("tiny")  # every removed key at its "off" value: dropped
    d["model"]["refine_iterate"] = "score"
    with pytest.raises(TLNetError) as err:
        config_from_dict(d)
    assert str(err.value) == ("checkpoint config sets model.refine_iterate='score': 'model.refine_iterate' was "
                              f"removed (tried, not adopted: docs/experiments.md); the last commit that has it is "
                              f"{REMOVED_IN}")


def test_a_checkpoint_with_the_flat_keys_of_before_the_components_loads_them_in_place():
    cfg = make_config("demo", ["model.align.vote_iou=0.3", "model.objectness.threshold=0.2"])
    d = cfg.to_dict()
    for component in ("align", "objectness"):
        for k, v in d["model"].pop(component).items():
            if f"model.{component}.{k}" in MOVED_KEYS.values():  # a later key is absent: its default
                d["model"][f"{component}_{k}"] = list(v) if isinstance(v, tuple) else v
    assert config_from_dict(d) == cfg
    components = {k for k, _ in config_items(cfg) if k.startswith(("model.align.", "model.objectness."))}
    assert components - set(MOVED_KEYS.values()) == {"model.align.rescore_weight"}  # added after the move
    assert set(MOVED_KEYS.values()) <= components


# Numeric fields for which a large negative value can be valid, and why.
NEGATIVE_OK = {
    "model.anchor_lateral",  # (left, right): left of the camera is negative x
}


def _set(cfg, key: str, value) -> None:
    """Set a dotted key (``model.align.range``) on a Config, bypassing the override parser."""
    *path, name = key.split(".")
    setattr(functools.reduce(getattr, path, cfg), name, value)


def _numeric_fields():
    for key, default in config_items(Config()):
        entries = default if isinstance(default, tuple) else (default,)
        if entries and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in entries):
            yield key, default


def test_walk_every_numeric_field_an_absurd_value_is_refused():
    """A field added later without a range in RULES fails here: each numeric field (or the
    first entry of a numeric tuple) set to -1e9 must be refused, unless NEGATIVE_OK."""
    walked = []
    for key, default in _numeric_fields():
        if key in NEGATIVE_OK:
            continue

        def absurd(x):
            return -10 ** 9 if isinstance(x, int) else -1e9  # keep the type: test the range, not the type
        value = (absurd(default[0]),) + default[1:] if isinstance(default, tuple) else absurd(default)
        cfg = make_config("tiny")
        _set(cfg, key, value)
        with pytest.raises(TLNetError, match=re.escape(key)):
            validate(cfg)
        walked.append(key)
    assert len(walked) > 50 and {"model.dropout", "model.anchor_size", "model.align.range"} <= set(walked)


def test_walk_every_field_a_value_of_the_wrong_type_is_refused():
    for key, default in config_items(Config()):
        wrong = 3 if isinstance(default, str) else "3"  # a string where a number, flag or tuple belongs
        cfg = make_config("tiny")
        _set(cfg, key, wrong)
        with pytest.raises(TLNetError, match=re.escape(f"{key} must be")):
            validate(cfg)
    # flags are not integers and integers are not flags
    cfg = make_config("tiny")
    cfg.model.batchnorm = 1
    with pytest.raises(TLNetError, match="model.batchnorm must be true or false"):
        validate(cfg)
    cfg = make_config("tiny")
    cfg.model.rpn_topk = True
    with pytest.raises(TLNetError, match="model.rpn_topk must be an integer"):
        validate(cfg)


def test_evaluated_classes_match_the_evaluator():
    from tlnet.config import EVALUATED_CLASSES
    from tlnet.evaluation.kitti import CLASSES

    assert EVALUATED_CLASSES == CLASSES


def test_inference_overrides_are_validated():
    cfg = make_config("tiny")
    with pytest.raises(TLNetError, match=re.escape("model.score_threshold must be in [0, 1]")):
        apply_inference_overrides(cfg, ["model.score_threshold=2"])
    cfg = make_config("tiny")
    with pytest.raises(TLNetError, match="model.rpn_topk must be an integer >= 1"):
        apply_inference_overrides(cfg, ["model.rpn_topk=0"])
    cfg = make_config("tiny")
    apply_inference_overrides(cfg, ["model.score_threshold=1", "train.precision=bf16"])
    assert cfg.model.score_threshold == 1.0 and cfg.train.precision == "bf16"
    # the alignment's settings are inference settings, by their new keys and their old ones
    cfg = make_config("tiny")
    assert (cfg.model.align.vote_iou, cfg.model.objectness.threshold) == (0.5, 0.3)
    apply_inference_overrides(cfg, ["model.align.vote_iou=0.3", "model.objectness_threshold=0.2",
                                    "model.align_steps=11"])
    assert (cfg.model.align.vote_iou, cfg.model.objectness.threshold, cfg.model.align.steps) == (0.3, 0.2, 11)
    with pytest.raises(TLNetError, match="'model.objectness.rule' cannot change at inference"):
        apply_inference_overrides(make_config("tiny"), ["model.objectness.rule=official"])
    cfg.train.lr = -1.0  # even without overrides the config is checked
    with pytest.raises(TLNetError, match="train.lr"):
        apply_inference_overrides(cfg, [])


# ----------------------------------------------------------------------------- config_from_dict

def test_config_from_dict_refuses_unknown_keys_naming_them():
    d = make_config("tiny").to_dict()
    d["model"]["foo"] = 1
    d["train"]["bar"] = 2
    with pytest.raises(TLNetError) as err:
        config_from_dict(d)
    assert "checkpoint config has unknown key(s) model.foo, train.bar (written by a newer tlnet?)" in str(err.value)
    d = make_config("tiny").to_dict()
    d["optimizer"] = {}
    with pytest.raises(TLNetError, match=r"unknown key\(s\) optimizer "):
        config_from_dict(d)


@pytest.mark.parametrize("section, key, value, fragment", [
    ("model", "anchor_stride", [0.5], "model.anchor_stride must be a number > 0, got (0.5,)"),
    ("train", "lr", "1e-3", "train.lr must be a number > 0, got '1e-3'"),
    ("model", "rpn_topk", 64.0, "model.rpn_topk must be an integer >= 1, got 64.0"),
    ("model", "batchnorm", "yes", "model.batchnorm must be true or false"),
    ("model", "widths", [8, 8, "16", 16, 16], "model.widths must be 5 integers >= 1"),
    ("model", "classes", "Car", "model.classes must be 1 to 3 different classes of"),
    ("train", "device", None, "train.device must be auto, cpu, cuda, cuda:N or mps, got None"),
    ("model", "dropout", 2.0, "model.dropout must be in [0, 1), got 2.0"),
])
def test_config_from_dict_refuses_wrong_values_naming_the_key(section, key, value, fragment):
    d = make_config("tiny").to_dict()
    d[section][key] = value
    with pytest.raises(TLNetError) as err:
        config_from_dict(d)
    assert fragment in str(err.value)
    assert str(err.value).startswith(f"checkpoint config: {section}.{key} must be")


def test_config_from_dict_refuses_a_malformed_section():
    with pytest.raises(TLNetError, match="checkpoint config section 'model' must be a mapping, got list"):
        config_from_dict({"model": [1, 2], "train": {}})
    with pytest.raises(TLNetError, match="checkpoint config must be a mapping, got str"):
        config_from_dict("paper")


def test_old_checkpoint_dict_rebuilds_with_the_legacy_values():
    saved = make_config("cpu").to_dict()
    for section, values in LEGACY_VALUES.items():
        for key in values:
            del saved[section][key]
    del saved["train"]["workers"]  # newer than checkpoints, not in LEGACY_VALUES: today's default
    cfg = config_from_dict(saved)
    for section, values in LEGACY_VALUES.items():
        for key, value in values.items():
            assert getattr(getattr(cfg, section), key) == value, key
    assert cfg.train.workers == TrainConfig().workers
    assert cfg.model.widths == make_config("cpu").model.widths and cfg.preset == "cpu"
    # the oldest dicts: no preset, lists where tuples belong
    cfg = config_from_dict({"model": {"mode": "mono", "widths": [8, 8, 16, 16, 16]}, "train": {}})
    assert cfg.preset == "custom" and cfg.model.widths == (8, 8, 16, 16, 16) and isinstance(cfg, Config)


def test_numpy_scalars_are_refused_because_checkpoints_could_not_hold_them():
    import numpy as np

    from tlnet.config import validate

    for key, value in (("lr", np.float64(1e-3)), ("log_every", np.int64(20))):
        cfg = make_config("cpu")
        setattr(cfg.train, key, value)
        with pytest.raises(TLNetError, match=f"train.{key}"):
            validate(cfg)
