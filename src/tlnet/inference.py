"""Inference: checkpoints -> detections -> KITTI result files.

Result lines follow the KITTI format with 16 fields: the 2D box is the projection of
the 3D box clipped to the image, alpha the real observation angle, truncated and
occluded are written as -1 (the evaluator ignores them). Detections whose projection
lies entirely outside the image are dropped (the devkit's rule for result files).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .checkpoint import build_model, checkpoint_config, load_checkpoint_file, resolve_device
from .config import apply_inference_overrides, check_inference_overrides
from .data.dataset import KittiDataset
from .data.kitti import Objects, write_labels
from .errors import TLNetError
from .geometry import alpha_from_ry, project_box3d_to_2d
from .model.detector import make_input


def load_model(checkpoint, device: str = "auto", overrides=()):
    """(model in eval mode, Config) from a training checkpoint (mono or stereo).

    ``overrides``: ``model.KEY=value`` items for inference-only keys (thresholds, caps,
    NMS), see :data:`tlnet.config.INFERENCE_KEYS`, and ``train.precision`` /
    ``train.channels_last``. The model runs in the checkpoint's ``train.precision`` (fp32
    for checkpoints written before the setting existed) unless overridden.

    The file is read with ``weights_only=True`` (:mod:`tlnet.checkpoint`): a pickled
    object in a downloaded checkpoint is refused, never run. A bad device, an unreadable
    file or weights that do not fit the config raise a one-line :class:`TLNetError`.
    """
    check_inference_overrides(overrides)  # before the (slow) load
    target = resolve_device(device, "device")
    state = load_checkpoint_file(checkpoint)
    cfg = checkpoint_config(state, checkpoint)
    apply_inference_overrides(cfg, overrides)
    if cfg.model.stereo_align and cfg.model.mode != "stereo":
        print("tlnet: model.stereo_align has no effect on a mono checkpoint (it needs the right image)",
              file=sys.stderr)
    model = build_model(state, checkpoint, cfg)
    model.to(target).eval()
    model.set_precision(cfg.train.precision, cfg.train.channels_last)
    return model, cfg


# kept for callers of the old name: BatchNorm running statistics of old checkpoints are dropped


def to_objects(boxes: np.ndarray, scores: np.ndarray, P2, image_size, cls) -> Objects:
    """KITTI result :class:`Objects` of predicted 3D boxes in one image; ``cls`` is the class
    name of every box, or a sequence of one name per box."""
    if len(boxes) and not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise TLNetError("the model produced NaN or infinite boxes or scores")
    box2d, trunc = project_box3d_to_2d(boxes, P2, image_size)
    visible = np.isfinite(box2d).all(axis=1) & (trunc < 1.0) & (box2d[:, 2] > box2d[:, 0]) & (box2d[:, 3] > box2d[:, 1])
    names = [cls] * len(visible) if isinstance(cls, str) else list(cls)
    if len(names) != len(visible):
        raise ValueError(f"{len(names)} class names for {len(visible)} boxes")
    boxes, scores, box2d = boxes[visible], scores[visible], box2d[visible]
    n = len(boxes)
    return Objects(types=[t for t, v in zip(names, visible) if v], truncated=np.full(n, -1.0), occluded=np.full(n, -1, dtype=np.int64),
                   alpha=alpha_from_ry(boxes[:, 6], boxes[:, 0], boxes[:, 2]), box2d=box2d, boxes=boxes,
                   score=scores)


def predict_frame(model, frame) -> Objects:
    inp = make_input(frame, model.cfg)
    out = model.predict(inp)
    labels = out.get("labels", np.zeros(len(out["boxes"]), np.int64))  # a single-class predict may omit them
    names = [model.cfg.classes[k] for k in labels]
    return to_objects(out["boxes"], out["scores"], frame.P2, frame.image_size, names)


def predict_dataset(model, ds: KittiDataset, progress: bool = True):
    """Yield (frame_id, Objects) for every frame of ``ds``."""
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    try:
        for i in tqdm(range(len(ds)), desc="infer", unit="frame", disable=not progress, dynamic_ncols=True):
            frame = ds[i]
            yield frame.frame_id, predict_frame(model, frame)
    finally:
        model.train(was_training)


def run_inference(checkpoint, data_root, split: str, out_dir, device: str = "auto", progress: bool = True,
                  overwrite: bool = False, overrides=(), onnx_model=None) -> dict:
    """Write one KITTI result file per frame of the split (empty when nothing is detected).

    ``onnx_model``: an export folder of :mod:`tlnet.export`, run with onnxruntime instead of
    the checkpoint (``checkpoint`` is then ignored). Result files already in ``out_dir`` for
    frames of the split are never replaced unless ``overwrite`` is set: the call fails
    first, naming one of them.
    """
    if onnx_model is not None:
        from .export import load_onnx_model, read_export

        check_inference_overrides(overrides)
        checkpoint = read_export(onnx_model)[0]["checkpoint"]  # the run the export came from
        model, cfg = load_onnx_model(onnx_model, overrides)
    else:
        model, cfg = load_model(checkpoint, device, overrides)
    ds = KittiDataset(data_root, split, stereo=cfg.model.mode == "stereo", with_labels=False)
    out = Path(out_dir)
    if not overwrite and out.is_dir():
        taken = [fid for fid in ds.ids if (out / f"{fid}.txt").exists()]
        if taken:
            raise TLNetError(f"already holds results for {len(taken)} frames of the split (e.g. {taken[0]}.txt); "
                             "pass --force to replace them or choose another --out", out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    n_det = 0
    with torch.inference_mode():
        for fid, objects in predict_dataset(model, ds, progress):
            write_labels(out / f"{fid}.txt", objects)
            n_det += len(objects)
    seconds = time.time() - t0
    # what made these files: the evaluator finds the run through it (tlnet.provenance)
    import json

    from . import provenance
    from .atomic import atomic_write_text

    atomic_write_text(out / "inference.json", json.dumps({
        "checkpoint": os.fspath(Path(checkpoint).resolve()), "data": os.fspath(Path(data_root).resolve()),
        "runtime": "torch" if onnx_model is None else "onnx",
        **({} if onnx_model is None else {"onnx_model": os.fspath(Path(onnx_model).resolve())}),
        "split": split, "frames": len(ds), "detections": n_det, "seconds": round(seconds, 2),
        "overrides": list(overrides), "provenance": provenance.collect(model.device, model.precision)}, indent=2) + "\n")
    return {"frames": len(ds), "detections": n_det, "seconds": seconds, "seconds_per_frame": seconds / max(len(ds), 1),
            "mode": cfg.model.mode}
