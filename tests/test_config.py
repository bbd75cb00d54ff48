import pytest

from tlnet.config import config_from_dict, make_config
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
    with pytest.raises(TLNetError, match="multiples of 32"):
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
