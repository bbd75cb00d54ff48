"""Evaluation from KITTI label / result folders, and the JSON writer."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..atomic import atomic_write_text
from ..data.kitti import Objects, read_labels, read_split
from ..errors import TLNetError
from .kitti import evaluate_with_curves


def _txt_ids(folder: Path) -> list[str]:
    """Frame ids of the ``ID.txt`` files in ``folder``, without hidden files: a writer
    killed mid-file (tlnet.atomic) leaves ``.ID.txt.tmpPID.txt``, which is no frame."""
    return [n[:-4] for n in os.listdir(folder) if n.endswith(".txt") and not n.startswith(".")]


def _frame_ids(label_dir: Path, split) -> tuple[list[str], str]:
    if split is None:
        ids = sorted(_txt_ids(label_dir))
        if not ids:
            raise TLNetError("no label files (*.txt) found", label_dir)
        return ids, f"all {len(ids)} label files"
    if isinstance(split, (str, os.PathLike)):
        return read_split(split), os.fspath(split)
    ids = [str(i) for i in split]
    if not ids:
        raise TLNetError("the split lists no frames")
    return ids, f"{len(ids)} frames given"


def _result_folder(result_dir: Path) -> Path:
    """The folder holding the result .txt files: result_dir itself, or its data/
    subfolder (the layout the KITTI devkit expects) when only that has them."""
    if not result_dir.is_dir():
        raise TLNetError("result folder not found", result_dir)
    data = result_dir / "data"
    if data.is_dir() and not _txt_ids(result_dir):
        return data
    return result_dir


def load_folders(label_dir, result_dir, split=None):
    """Read the ground truth and results of every frame of a split.

    Args:
        label_dir: folder of ground-truth ``ID.txt`` (15 or 16 fields per line).
        result_dir: folder of result ``ID.txt`` (16 fields, score last), or a folder
            whose ``data/`` subfolder holds them.
        split: split file, list of ids, or None for every label file.

    Returns:
        ``(ids, gt, dets, info)``: frame ids, one Objects per frame each, and a dict
        with ``missing`` (ids without a result file, counted as no detections),
        ``extra_result_files`` (result files outside the split), ``split``,
        ``result_dir``.

    Raises:
        TLNetError: a split frame without a label file, or any malformed line (file:line).
    """
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise TLNetError("label folder not found", label_dir)
    res_dir = _result_folder(Path(result_dir))
    ids, split_desc = _frame_ids(label_dir, split)
    # one listing instead of 3,769 stat calls
    present = set(_txt_ids(res_dir))
    gt, dets, missing = [], [], []
    for fid in ids:
        path = label_dir / f"{fid}.txt"
        try:
            gt.append(read_labels(path, allow_score=True))
        except TLNetError as exc:
            if exc.problem == "file not found":
                raise TLNetError(f"split frame {fid} has no label file", path) from None
            raise
        if fid in present:
            dets.append(read_labels(res_dir / f"{fid}.txt", require_score=True))
        else:
            missing.append(fid)
            dets.append(Objects())
    info = {"missing": missing, "extra_result_files": len(present - set(ids)), "split": split_desc,
            "result_dir": os.fspath(res_dir)}
    return ids, gt, dets, info


def classes_in(gt) -> tuple:
    """The evaluated classes (Car, Pedestrian, Cyclist, in that order) with at least one
    ground truth in ``gt`` (a sequence of Objects); ("Car",) when none has any."""
    from .kitti import CLASSES

    present = {t for g in gt for t in g.types}
    return tuple(c for c in CLASSES if c in present) or ("Car",)


def evaluate_folders(label_dir, result_dir, split=None, classes=("Car",), strict: bool = False,
                     iou_2d=None, iou_bev=None, iou_3d=None, loc_dist=None, return_curves: bool = False):
    """Evaluate a result folder against a label folder (see :func:`tlnet.evaluation.evaluate`).

    ``classes=None``: every class of Car, Pedestrian and Cyclist that the labels hold.
    A split frame without a result file counts as a frame with no detections; the
    ``meta`` entry reports how many (``missing_result_files``). ``strict=True`` makes
    that an error.

    Returns:
        The result dict (with ``meta``), or ``(result, curves)`` with ``return_curves``.
    """
    t0 = time.perf_counter()
    ids, gt, dets, info = load_folders(label_dir, result_dir, split)
    if strict and info["missing"]:
        first = Path(info["result_dir"]) / f"{info['missing'][0]}.txt"
        raise TLNetError(f"no result file for {len(info['missing'])} of {len(ids)} frames "
                         f"(first: {info['missing'][0]}); --strict forbids that", first)
    if classes is None:
        classes = classes_in(gt)
    result, curves = evaluate_with_curves(gt, dets, classes, iou_2d, iou_bev, iou_3d, loc_dist)
    meta = result["meta"]
    meta.update({
        "missing_result_files": len(info["missing"]),
        "missing_result_ids": info["missing"][:20],
        "extra_result_files": info["extra_result_files"],
        "label_dir": os.fspath(Path(label_dir).resolve()),
        "result_dir": os.fspath(Path(info["result_dir"]).resolve()),
        "split": info["split"],
        "wall_time_s": round(time.perf_counter() - t0, 4),
    })
    return (result, curves) if return_curves else result


def write_json(path, result: dict) -> None:
    """Write the result dict as JSON, atomically (temporary file + rename)."""
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
