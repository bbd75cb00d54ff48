"""``tlnet demo``: synthetic scenes -> mono and stereo training -> inference -> evaluation -> report.

Everything lands in one folder (default ``runs/demo``)::

    data/                 the synthetic dataset (KITTI layout)
    mono/, stereo/        training runs (final.pt), val results, eval.json
    stereo_align/         the stereo model's val results and eval.json with the stereo depth
                          alignment on (tlnet.model.alignment; beyond the paper, no training)
    report.md             paper-style tables, curves and pictures
    curves/, pictures/    recall-precision PNGs/CSVs, boxes on images + bird's-eye view

Each step is skipped when its output already exists (``--force`` redoes everything), so an
interrupted demo continues where it stopped.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from .atomic import atomic_write_text
from .errors import TLNetError

MODES = ("mono", "stereo")
# evaluated rows: each mode's own model, and the stereo model once more with the stereo depth
# alignment switched on at inference (the same weights)
ROWS = {"mono": ("mono", ()), "stereo": ("stereo", ()),
        "stereo_align": ("stereo", ("model.stereo_align=true",))}
PICTURE_MIN_SCORE = 0.3  # predictions drawn in the pictures (all are evaluated)
from .evaluation.report import paper_tables


def run_demo(out="runs/demo", frames: int = 240, seed: int = 0, force: bool = False, progress: bool = True,
             overrides=()) -> dict:
    """Run the whole demo; returns {"results": {mode: eval dict}, "seconds": ..., "report": path}."""
    from .data.synth import generate_dataset

    t0 = time.time()
    out = Path(out)
    _clear_out(out, force)
    data = out / "data"
    if not (data / "ImageSets" / "val.txt").exists():
        generate_dataset(data, frames, seed=seed, force=data.exists(), progress=progress)
    timing = {}
    _train_models(out, data, overrides, progress, timing)
    results = _evaluate_rows(out, data, progress, timing)
    pictures, coherence = _draw_pictures(out, data)
    report = out / "report.md"
    atomic_write_text(report, "\n".join(_report_lines(out, frames, seed, results, pictures, coherence, timing, t0)))
    return {"results": results, "seconds": time.time() - t0, "report": report, "timing": timing}


def _clear_out(out: Path, force: bool) -> None:
    """Create the demo folder; with ``force`` first delete it (only if it looks like one)."""
    if force and out.exists():
        if not (out / "report.md").exists() and not (out / "data").exists():
            raise TLNetError("refusing to delete a folder that does not look like a demo folder", out)
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _train_models(out: Path, data: Path, overrides, progress: bool, timing: dict) -> None:
    """Train (or finish training) each mode's model into OUT/MODE/final.pt; adds the
    seconds of each training done to ``timing``."""
    from .config import make_config
    from .training import train

    for mode in MODES:
        run_dir = out / mode
        ckpt = run_dir / "final.pt"
        if not ckpt.exists():
            t = time.time()
            cfg = make_config("demo", list(overrides), mode=mode)
            train(cfg, data, "train", run_dir, resume=(run_dir / "last.pt").exists(), progress=progress)
            timing[f"train_{mode}_s"] = round(time.time() - t, 1)


def _evaluate_rows(out: Path, data: Path, progress: bool, timing: dict) -> dict:
    """Infer and evaluate each row of ``ROWS`` on the val split (OUT/ROW/eval.json and
    OUT/curves/ROW); returns {row: eval dict}; adds the seconds of each inference done to
    ``timing``."""
    import json

    from .evaluation import evaluate_folders, write_json
    from .evaluation.plots import write_curve_plots
    from .inference import run_inference

    results = {}
    for row, (mode, settings) in ROWS.items():
        row_dir = out / row
        ev = row_dir / "eval.json"
        # a row inferred from another mode's model is redone when that model was trained again
        if not ev.exists() or ev.stat().st_mtime < (out / mode / "final.pt").stat().st_mtime:
            t = time.time()
            run_inference(out / mode / "final.pt", data, "val", row_dir / "results", progress=progress,
                          overwrite=True, overrides=settings)
            timing[f"infer_{row}_s"] = round(time.time() - t, 1)
            res, curves = evaluate_folders(data / "training" / "label_2", row_dir / "results",
                                           split=data / "ImageSets" / "val.txt", return_curves=True)
            write_json(ev, res)
            write_curve_plots(curves, out / "curves" / row)
        results[row] = json.loads(ev.read_text())
    return results


def _draw_pictures(out: Path, data: Path) -> tuple:
    """Qualitative pictures: the first few val frames with cars, every row's model; returns
    (picture paths, the coherence figure's path or None)."""
    from .data.dataset import KittiDataset
    from .inference import load_model

    pictures = []
    ds = KittiDataset(data, "val", stereo=True)
    models = {row: load_model(out / mode / "final.pt", "cpu", settings)[0] for row, (mode, settings) in ROWS.items()}
    shown, first_frame = 0, None
    for i in range(len(ds)):
        frame = ds[i]
        gt = frame.labels.of_type("Car").boxes
        if len(gt) < 2:
            continue
        pictures += _frame_pictures(out, frame, gt, models)
        if first_frame is None:
            first_frame = frame
        shown += 1
        if shown == 3:
            break
    return pictures, _coherence_picture(out, first_frame, models)


def _frame_pictures(out: Path, frame, gt, models: dict) -> list:
    """OUT/pictures/FRAME_ROW.png for each row's model: its confident boxes against the
    ground truth ``gt`` (N, 7) on both images and in a bird's-eye view; returns the paths."""
    from .inference import predict_frame
    from .viz import save_detection_figure

    paths = []
    for mode, model in models.items():
        pred = predict_frame(model, frame)
        confident = pred.score >= PICTURE_MIN_SCORE
        path = out / "pictures" / f"{frame.frame_id}_{mode}.png"
        save_detection_figure(path, frame.left, frame.P2, frame.right, frame.P3, gt, pred.boxes[confident],
                              pred.score[confident],
                              title=f"{frame.frame_id} {mode} (green: ground truth, orange: prediction)")
        paths.append(path)
    return paths


def _coherence_picture(out: Path, first_frame, models: dict):
    """The paper's channel figure for the stereo model's best box on ``first_frame``;
    its path, or None (no frame, or no proposal on it)."""
    if first_frame is None:
        return None
    from .model.detector import make_input
    from .viz import save_coherence_figure

    try:
        coherence = out / "pictures" / f"{first_frame.frame_id}_coherence.png"
        save_coherence_figure(coherence, models["stereo"], make_input(first_frame, models["stereo"].cfg))
    except ValueError:  # no proposal on the frame (an untrained toy model)
        coherence = None
    return coherence


def _report_lines(out: Path, frames: int, seed: int, results: dict, pictures: list, coherence, timing: dict,
                  t0: float) -> list:
    """The lines of OUT/report.md (paths in it relative to ``out``)."""
    lines = ["# tlnet demo report", "",
             f"Synthetic scenes: {frames} frames (seed {seed}), half for training and half for evaluation; "
             "`demo` preset (416x128 input, short staged schedule); evaluation on the val half, Car, "
             "KITTI protocol, AP|R11 (the paper's metric). AP_LOC is the paper's centre-distance metric "
             "(not an official KITTI number). `stereo_align` is the stereo model's detections moved in "
             "depth by the stereo depth alignment (`model.stereo_align`, beyond the paper: each box slid "
             "along its left ray to where the right image matches the left one, then rescored, suppressed "
             "once more and voted among the aligned boxes; same weights).", "",
             paper_tables(results), "",
             "AP|R40 of the same runs:", "", paper_tables(results, "R40"), "",
             "## Recall-precision curves", ""]
    for mode in ROWS:
        # hidden names are temporary files of an interrupted earlier run (tlnet.atomic)
        for png in sorted(p for p in (out / "curves" / mode).glob("*.png") if not p.name.startswith(".")):
            lines.append(f"![{mode} {png.stem}]({png.relative_to(out)})")
    lines += ["", "## Pictures", "",
              "Boxes on the left and right images and a bird's-eye view with the camera frustum "
              "(green: ground truth, orange: predictions scoring at least "
              f"{PICTURE_MIN_SCORE}).", ""] + [f"![{p.stem}]({p.relative_to(out)})" for p in pictures]
    if coherence is not None:
        lines += ["", "Left (top) and right (bottom) refinement RoI of the stereo model's best box, a few "
                  "channels with their coherence score s_i (the paper's channel figure):", "",
                  f"![coherence]({coherence.relative_to(out)})"]
    lines += ["", f"Wall time of this invocation: {time.time() - t0:.0f} s; steps: {timing or 'all reused'}", ""]
    return lines
