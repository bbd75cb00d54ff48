"""``tlnet demo``: synthetic scenes -> mono and stereo training -> inference -> evaluation -> report.

Everything lands in one folder (default ``runs/demo``)::

    data/                 the synthetic dataset (KITTI layout)
    plan.json             the schedule: measured on this machine, or replayed (--iterations)
    base/                 the first training: a mono model (final.pt)
    mono/                 mono continued from base's weights (final.pt), val results, eval.json
    stereo/               TLNet continued from mono's weights (final.pt), val results, eval.json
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
from .evaluation.report import paper_tables

MODES = ("mono", "stereo")
# evaluated rows: each mode's own model, and the stereo model once more with the stereo depth
# alignment switched on at inference (the same weights)
ROWS = {"mono": ("mono", ()), "stereo": ("stereo", ()),
        "stereo_align": ("stereo", ("model.stereo_align=true",))}
PICTURE_MIN_SCORE = 0.3  # predictions drawn in the pictures (all are evaluated)
# The trainings: a mono model first (`base`, the preset's staged schedule), then mono continues
# from its weights and TLNet from mono's (`tlnet train --init`: INIT_FROM), each for FINE_SHARE
# times base's iterations, in FINE_PROPORTIONS. The TLNet row is thus the mono row's model with
# the right image added and trained on: against TLNet continued from base like mono (three
# seeds, the same plan and time), AP_3D@0.5 moderate R11 3.90 -> 9.14 (docs/results.md, "The
# demo"). Against both trained from scratch in the same time the warm start lifts the aligned
# row's AP_3D@0.3 by 8 and its AP_2D@0.7 by 12, and a FINE_SHARE of 1 against 0.5 its AP_3D@0.5
# by 6. They skip the objectness-only stage (the objectness reads the left image alone in both)
# and the RPN-only one (base trained the RPN; joint training adapts TLNet's to the fused crops):
# against 0:1:4:1 in the same time (three seeds), mono 2.76 -> 5.10 and TLNet 4.13 -> 6.79
# AP_3D@0.5, the aligned row within its spread. Under a time budget, the runs continued from the
# base model are sized again once it is trained (:func:`replan_fine`), from its logged steps: a
# few steps' probe misjudges a long training's by up to a third.
FINE_SHARE = 1.0
FINE_PROPORTIONS = (0, 0, 5, 1)
TRAININGS = {"base": "mono", "mono": "mono", "stereo": "stereo"}  # run folder -> mode, in training order
INIT_FROM = {"mono": "base", "stereo": "mono"}  # run -> the run whose final weights it starts from
# TLNet's step against mono's, wherever the demo sizes a TLNet run: the backbone and the crops
# run on both images and the heads once, so about twice at most. The demo's runs, alone on the
# Zen 5, took 1.20-1.66x (bf16 and fp32). A few steps' probe of TLNet is not used: it said
# 1.08-2.2x, adding its noise to mono's probe's (docs/results.md, "The demo").
STEREO_STEP_COST = 1.75
FINE_MARGIN = 0.92  # the share of the time left that the runs after base are sized to


def run_demo(out="runs/demo", frames: int = 240, seed: int = 0, force: bool = False, progress: bool = True,
             overrides=(), minutes: float | None = None, iterations: int | None = None,
             fine_iterations: int | None = None) -> dict:
    """Run the whole demo; returns {"results": {mode: eval dict}, "seconds": ..., "report": path,
    "plan": the schedule plan or None}.

    The schedule: an explicit ``train.stage_iters`` override as it is, for mono and stereo
    from scratch; else ``iterations`` of the base model and ``fine_iterations`` (default
    :data:`FINE_SHARE` times as many) of the runs continued from it (:func:`stage_plan`); else
    the plan OUT/plan.json holds (a resumed demo); else, with ``minutes``, one sized on this
    machine so that the whole demo ends within them (:func:`plan_schedule`, then
    :func:`replan_fine`); else the preset's own, from scratch."""
    from .data.synth import generate_dataset

    t0 = time.time()
    out = Path(out)
    _clear_out(out, force)
    data = out / "data"
    if not (data / "ImageSets" / "val.txt").exists():
        generate_dataset(data, frames, seed=seed, force=data.exists(), progress=progress)
    timing = {}
    plan = _schedule(out, data, seed, overrides, minutes, iterations, t0, fine_iterations)
    plan = _train_models(out, data, overrides, progress, timing, seed, plan, t0)
    results = _evaluate_rows(out, data, progress, timing)
    pictures, coherence = _draw_pictures(out, data)
    report = out / "report.md"
    atomic_write_text(report, "\n".join(_report_lines(out, frames, seed, results, pictures, coherence, timing, t0,
                                                      plan)))
    return {"results": results, "seconds": time.time() - t0, "report": report, "timing": timing, "plan": plan}


def _schedule(out: Path, data: Path, seed: int, overrides, minutes, iterations, t0: float, fine_iterations=None):
    """The demo's schedule plan ({"stage_iters": {mode: stages}, ...}), or None where an
    explicit ``train.stage_iters`` override (or no budget) leaves the preset's; recorded in
    OUT/plan.json and printed."""
    from . import budget
    from .config import make_config

    if any(str(o).strip().startswith("train.stage_iters") for o in overrides):
        return None
    recorded = budget.read_plan(out / "plan.json")
    proportions = make_config("demo").train.stage_iters
    if recorded is not None and iterations is not None and \
            recorded["stage_iters"] != stage_plan(iterations, proportions, fine_iterations):
        # its models may be trained already: a second plan would no longer say what they are
        held = ", ".join(f"{m} {sum(s)}" for m, s in recorded["stage_iters"].items())
        raise TLNetError(f"the demo folder holds another plan ({held} iterations); --force starts over with "
                         "--iterations", out / "plan.json")
    if recorded is not None:
        plan = recorded
    elif iterations is not None or minutes is not None:
        if iterations is not None:
            plan = {"iterations": iterations, "stage_iters": stage_plan(iterations, proportions, fine_iterations)}
        else:
            plan = plan_schedule(out, data, seed, overrides, minutes, t0)
        budget.write_plan(out / "plan.json", plan)
    else:
        return None
    lines = plan_lines(plan)
    if "minutes" in plan and "fine_iterations" not in plan and "base" in plan["stage_iters"]:
        # sized again once base is trained (_train_models): only base's figure is final
        lines = lines[:1] + [f"mono (from base), stereo (from mono): about {sum(plan['stage_iters']['mono']):,} "
                             "iterations each; sized again once base is trained"]
    for line in lines:
        print(f"demo plan: {line}", flush=True)
    return plan


def plan_lines(plan: dict) -> list:
    """What a plan trains, one line a run, e.g. 'stereo: 434 iterations (0,72,290,72) at
    3.5 it/s, from mono'."""
    lines = plan.get("lines") or [f"{m}: {sum(s):,} iterations ({','.join(map(str, s))})"
                                  for m, s in plan["stage_iters"].items()]
    warm = "base" in plan["stage_iters"]
    return [line + next((f", from {INIT_FROM[r]}" for r in INIT_FROM if warm and line.startswith(f"{r}:")), "")
            for line in lines]


def stage_plan(iterations: int, proportions, fine_iterations: int | None = None) -> dict:
    """{run: stage_iters} of a demo whose base mono model trains ``iterations`` in
    ``proportions``, and whose mono and TLNet runs, started from it, ``fine_iterations``
    (default :data:`FINE_SHARE` times as many, at least :data:`tlnet.budget.MIN_ITERATIONS`)
    in :data:`FINE_PROPORTIONS`."""
    from . import budget

    if fine_iterations is None:
        fine_iterations = max(budget.MIN_ITERATIONS, round(FINE_SHARE * iterations))
    fine = budget.split_schedule(fine_iterations, FINE_PROPORTIONS)
    return {"base": budget.split_schedule(iterations, proportions), "mono": fine, "stereo": fine}


def replay_command(plan: dict) -> str:
    """The ``tlnet demo`` option that trains ``plan``'s runs again, e.g. '--iterations 968,1650'."""
    stages = plan["stage_iters"]
    if "base" not in stages:
        return f"--set train.stage_iters={','.join(map(str, stages['mono']))}"
    return f"--iterations {sum(stages['base'])},{sum(stages['mono'])}"


def plan_schedule(out: Path, data: Path, seed: int, overrides, minutes: float, t0: float) -> dict:
    """A schedule that ends the whole demo within ``minutes`` of ``t0`` on this machine: mono's
    training steps (:func:`tlnet.budget.probe_seconds`; TLNet's :data:`STEREO_STEP_COST` times
    those) and each row's inference
    (:func:`tlnet.budget.probe_inference_seconds`) are measured, and the time left after the
    inference, the pictures and a margin goes to the trainings of :func:`stage_plan`."""
    from . import budget
    from .config import make_config
    from .data.kitti import read_split

    cfgs = {m: make_config("demo", [f"train.seed={seed}", *overrides], mode=m) for m in MODES}
    proportions = tuple(cfgs["stereo"].train.stage_iters)
    mono = budget.probe_seconds(cfgs["mono"], data, "train")
    stage_seconds = {"mono": mono, "stereo": [STEREO_STEP_COST * x for x in mono]}
    n_val = len(read_split(data / "ImageSets" / "val.txt"))
    per_frame = {row: budget.probe_inference_seconds(cfgs[mode], data, "val", settings=settings)
                 for row, (mode, settings) in ROWS.items()}
    # inference of every val frame, the pictures' frames again, and evaluation, plots and report
    rest = sum(per_frame.values()) * (n_val + 3) + 20.0
    left = minutes * 60.0 - (time.time() - t0) - rest
    budget_s = 0.95 * left  # what the probes do not see (loading, checkpoints) takes the rest
    shares = {"base": (1.0, proportions), "mono": (FINE_SHARE, FINE_PROPORTIONS),
              "stereo": (FINE_SHARE, FINE_PROPORTIONS)}
    # seconds of the demo's trainings per iteration of the base model
    per_iteration = [share * budget.seconds_per_iteration(stage_seconds[TRAININGS[r]], props)
                     for r, (share, props) in shares.items()]
    stages = stage_plan(budget.plan_total(budget_s, per_iteration), proportions)
    return {"minutes": minutes, "stage_iters": stages, "stage_seconds": stage_seconds,
            "inference_seconds_per_frame": per_frame, "rest_seconds": rest,
            "lines": [budget.plan_line(r, stages[r], stage_seconds[TRAININGS[r]], shares[r][1]) for r in TRAININGS]}


def replan_fine(out: Path, data: Path, seed: int, overrides, plan: dict, t0: float) -> dict:
    """``plan`` with its mono and TLNet runs sized again once the base model is trained, to
    the time left of the budget after the inference ``plan`` set aside (both for the same
    iterations). Mono's steps are the base's own logged ones of the stages the runs train (a
    few steps' probe misjudged them by 0.70-1.11x on the Zen 5: a step's shapes change with
    its anchors and boxes, and the machine's speed drifts); TLNet's are
    :data:`STEREO_STEP_COST` times those. A base without a log (an older run) is probed from
    its weights instead. Recorded as ``fine_iterations`` and ``fine_stage_seconds``."""
    from . import budget
    from .config import make_config

    logged = budget.logged_seconds(out / "base" / "metrics.csv")
    if all(k + 1 in logged for k, share in enumerate(FINE_PROPORTIONS) if share > 0):
        mono = [logged.get(k + 1, 0.0) for k in range(4)]
    else:
        mono = budget.probe_seconds(make_config("demo", [f"train.seed={seed}", *overrides], mode="mono"), data,
                                    "train", init=out / "base" / "final.pt")
    seconds = {"mono": mono, "stereo": [STEREO_STEP_COST * x for x in mono]}
    # a plan recorded before the second sizing has no rest: a minute, about the demo's inference
    left = plan["minutes"] * 60.0 - (time.time() - t0) - plan.get("rest_seconds", 60.0)
    per_iteration = [budget.seconds_per_iteration(seconds[m], FINE_PROPORTIONS) for m in MODES]
    # the margin: the runs' steps came out up to 14 % dearer than the base's logged ones, and a
    # 0.95 plan ended a Zen 5 demo at 10 min 04 s
    fine = budget.plan_total(FINE_MARGIN * left, per_iteration)
    stages = budget.split_schedule(fine, FINE_PROPORTIONS)
    lines = [line for line in plan.get("lines", []) if line.startswith("base")]
    lines += [budget.plan_line(m, stages, seconds[m], FINE_PROPORTIONS) + f" (sized after base, {left:.0f} s left)"
              for m in MODES]
    return {**plan, "fine_iterations": fine, "fine_stage_seconds": seconds, "lines": lines,
            "stage_iters": {**plan["stage_iters"], "mono": stages, "stereo": stages}}


def _clear_out(out: Path, force: bool) -> None:
    """Create the demo folder; with ``force`` first delete it (only if it looks like one)."""
    if force and out.exists():
        if not (out / "report.md").exists() and not (out / "data").exists():
            raise TLNetError("refusing to delete a folder that does not look like a demo folder", out)
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _train_models(out: Path, data: Path, overrides, progress: bool, timing: dict, seed: int = 0,
                  plan: dict | None = None, t0: float | None = None) -> dict | None:
    """Train (or finish training) each run into OUT/RUN/final.pt, with ``train.seed`` = the
    demo's ``seed`` (so that a demo's seeds 0, 1, 2 are three seeds of data and training
    alike; an explicit ``--set train.seed`` wins); adds the seconds of each training done to
    ``timing``. ``plan``: the schedule of each run (:func:`_schedule`), also written to
    OUT/RUN/plan.json. A plan with a ``base`` run trains it first, starts mono from its weights
    and TLNet from mono's (:data:`INIT_FROM`); one without (recorded before, or None under an
    explicit ``train.stage_iters``) trains mono and TLNet from scratch. A measured plan
    (``minutes``) whose base model this call trained is sized again before mono and TLNet
    (:func:`replan_fine`, from the demo's start ``t0``); returns the plan as trained."""
    from . import budget
    from .config import make_config
    from .training import train

    runs = [r for r in TRAININGS if plan is not None and r in plan["stage_iters"]] or list(MODES)
    for run in runs:
        mode, run_dir = TRAININGS[run], out / run
        if run == "mono" and t0 is not None and plan is not None and "minutes" in plan and "fine_iterations" not in plan \
                and "train_base_s" in timing and not any((out / r / "last.pt").exists() for r in MODES):
            plan = replan_fine(out, data, seed, overrides, plan, t0)
            budget.write_plan(out / "plan.json", plan)
            for line in plan_lines(plan)[1:]:
                print(f"demo plan: {line}", flush=True)
        if not (run_dir / "final.pt").exists():
            t = time.time()
            planned = [] if plan is None else [f"train.stage_iters={','.join(map(str, plan['stage_iters'][run]))}"]
            cfg = make_config("demo", [f"train.seed={seed}", *overrides, *planned], mode=mode)
            if plan is not None:
                run_dir.mkdir(parents=True, exist_ok=True)
                budget.write_plan(run_dir / "plan.json", {**plan, "stage_iters": {run: plan["stage_iters"][run]}})
            resume = (run_dir / "last.pt").exists()
            init = out / INIT_FROM[run] / "final.pt" if "base" in runs and run != "base" and not resume else None
            train(cfg, data, "train", run_dir, resume=resume, progress=progress, init=init)
            timing[f"train_{run}_s"] = round(time.time() - t, 1)
    return plan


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
                  t0: float, plan: dict | None = None) -> list:
    """The lines of OUT/report.md (paths in it relative to ``out``)."""
    schedule = []
    if plan is not None:
        how = (f"sized to end the demo within {plan['minutes']:g} minutes on this machine" if "minutes" in plan
               else f"{plan['iterations']} iterations of the first model, as asked")
        warm = (" A mono model is trained first (`base/`); mono continues from its weights, then TLNet "
                "from mono's for the same iterations: the stereo row is the mono row's model with the right "
                "image added and trained on."
                if "base" in plan["stage_iters"] else "")
        schedule = [f"Schedule ({how}; recorded in plan.json, replayed by `tlnet demo {replay_command(plan)}`): "
                    + "; ".join(plan_lines(plan)) + "." + warm, ""]
    lines = ["# tlnet demo report", "",
             f"Synthetic scenes: {frames} frames (seed {seed}), half for training and half for evaluation; "
             "`demo` preset (416x128 input, short staged schedule); evaluation on the val half, Car, "
             "KITTI protocol, AP|R11 (the paper's metric). AP_LOC is the paper's centre-distance metric "
             "(not an official KITTI number). `stereo_align` is the stereo model's detections moved in "
             "depth by the stereo depth alignment (`model.stereo_align`, beyond the paper: each box slid "
             "along its left ray to where the right image matches the left one, then rescored, suppressed "
             "once more and voted among the aligned boxes; same weights).", "",
             *schedule,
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
