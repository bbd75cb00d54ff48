"""Time-budgeted schedules: measure a training step of each stage on the machine that will
run it, then size the staged schedule, in its preset's proportions, to fit some minutes.

Why: a fixed schedule sized on one CPU leaves most of a budget unused on a faster one and
overruns it on a slower one (bf16 against fp32 alone is 2-3x). The plan is recorded
(``plan.json``, and the run's own ``config.json``), and replaying it (``--iterations N``, or a
resumed run) gives the same schedule on any machine, so a figure stays reproducible.
"""

from __future__ import annotations

import copy
import csv
import json
import statistics
import tempfile
import time
from pathlib import Path

from .atomic import atomic_write_text
from .config import Config
from .errors import TLNetError

# timed iterations of each of stages 1-3 (the first one of the probe, and each stage's first
# interval, are not counted): with 4 a stage, TLNet's step against mono's came out 1.0-1.3x off
# from one demo to the next on the Zen 5
PROBE_STEPS = 8
MIN_ITERATIONS = 40  # a plan never trains fewer: the staged schedule needs a few steps a stage


def probe_seconds(cfg: Config, data_root, split: str = "train", steps: int = PROBE_STEPS, init=None) -> list:
    """Seconds per iteration of each of the 4 stages of ``cfg``'s training on this machine.

    A short real training (``steps`` iterations of stages 1-3, from the run's own seed, in a
    temporary folder) is timed iteration by iteration (``metrics.csv``); each stage's figure
    is the median, the first iteration (model set-up, first batch) left out. SGD (stage 4)
    costs what stage 3 does. An untrained model keeps more anchors than a trained one, so
    stages 2-4 are, if anything, overestimated: a plan ends early rather than late. ``init``:
    a checkpoint the probe starts from (``tlnet train --init``), for the cost of a trained
    model's steps."""
    from .training import train

    probe = copy.deepcopy(cfg)
    probe.train.stage_iters = (steps + 1, steps, steps, 0)
    probe.train.log_every = 1
    probe.train.checkpoint_every = 10 ** 9  # only the final checkpoint
    probe.train.val_every = 0
    with tempfile.TemporaryDirectory(prefix="tlnet-probe-") as tmp:
        train(probe, data_root, split, tmp, progress=False, init=init)
        per_stage = logged_seconds(Path(tmp) / "metrics.csv")
    out = [per_stage.get(k, 0.0) for k in (1, 2, 3)]
    return [max(s, 1e-3) for s in out] + [max(out[2], 1e-3)]


def logged_seconds(metrics_csv) -> dict:
    """{stage: median seconds per iteration} of a training from its ``metrics.csv``, over the
    intervals between logged rows of the same stage (the first row, the set-up, and each
    stage's change are left out); {} where the file is missing or says nothing."""
    try:
        with open(metrics_csv, newline="") as f:
            rows = [(int(r["iteration"]), int(r["stage"]), float(r["seconds"])) for r in csv.DictReader(f)]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    per_stage = {}
    for (i0, s0, t0), (i1, s1, t1) in zip(rows, rows[1:]):
        if s0 == s1 and i1 > i0 and t1 > t0:  # a resumed run restarts its clock
            per_stage.setdefault(s1, []).append((t1 - t0) / (i1 - i0))
    return {k: statistics.median(v) for k, v in per_stage.items()}


def split_schedule(total: int, proportions) -> tuple:
    """``total`` iterations cut into stages in ``proportions`` (largest remainder, so the
    stages sum to ``total``; a stage with a share keeps at least one iteration)."""
    weights = [max(float(p), 0.0) for p in proportions]
    if total < 1 or sum(weights) <= 0:
        raise TLNetError(f"a schedule needs at least 1 iteration and a stage with a share, got {total}, "
                         f"{tuple(proportions)}")
    exact = [total * w / sum(weights) for w in weights]
    stages = [int(x) for x in exact]
    for i in sorted(range(len(stages)), key=lambda i: exact[i] - stages[i], reverse=True)[: total - sum(stages)]:
        stages[i] += 1
    for i, w in enumerate(weights):  # a stage the preset trains is never skipped
        if w > 0 and stages[i] == 0:
            stages[i] = 1
            stages[max(range(len(stages)), key=lambda j: stages[j])] -= 1
    return tuple(stages)


def seconds_per_iteration(stage_seconds, proportions) -> float:
    """Mean seconds of one iteration of a schedule in ``proportions`` whose stages cost
    ``stage_seconds`` each."""
    return sum(s * p for s, p in zip(stage_seconds, proportions)) / sum(proportions)


def plan_total(budget_s: float, per_iteration: list) -> int:
    """Iterations of each model (the same for all, so that their rows compare at equal
    iterations) that ``budget_s`` seconds train when one iteration of each costs
    ``per_iteration`` seconds; at least :data:`MIN_ITERATIONS`."""
    return max(MIN_ITERATIONS, int(budget_s / sum(per_iteration)))


def write_plan(path, plan: dict) -> None:
    """Write a plan as JSON, atomically (its stage tuples become lists; :func:`read_plan`
    reads them back as tuples)."""
    atomic_write_text(Path(path), json.dumps(plan, indent=2) + "\n")


def read_plan(path) -> dict | None:
    """A recorded plan, or None where there is none; a malformed one is one line naming it."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        plan = json.loads(path.read_text(encoding="utf-8"))
        stages = {m: tuple(int(x) for x in s) for m, s in plan["stage_iters"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise TLNetError(f"unreadable schedule plan ({type(exc).__name__}); delete it to plan again", path) from None
    return {**plan, "stage_iters": stages}


def plan_line(mode: str, stages, stage_seconds, proportions) -> str:
    """e.g. 'stereo: 2,100 iterations (210,420,1,050,210) at 8.9 it/s'."""
    rate = 1.0 / seconds_per_iteration(stage_seconds, proportions)
    return f"{mode}: {sum(stages):,} iterations ({','.join(str(s) for s in stages)}) at {rate:.1f} it/s"


def train_plan(cfg: Config, data_root, split: str, minutes: float) -> dict:
    """The schedule ``tlnet train --minutes`` gives ``cfg``: its preset's stage proportions,
    sized so that training takes about ``minutes`` on this machine. Returns the plan
    (``stage_iters``, the probe's seconds per stage, the line to print)."""
    t0 = time.time()
    stage_seconds = probe_seconds(cfg, data_root, split)
    proportions = tuple(cfg.train.stage_iters)
    budget = minutes * 60.0 - (time.time() - t0)
    total = plan_total(budget, [seconds_per_iteration(stage_seconds, proportions)])
    stages = split_schedule(total, proportions)
    mode = cfg.model.mode
    return {"minutes": minutes, "stage_iters": {mode: stages}, "stage_seconds": {mode: stage_seconds},
            "line": plan_line(mode, stages, stage_seconds, proportions)}


def probe_inference_seconds(cfg: Config, data_root, split: str = "val", frames: int = 2,
                            settings=()) -> float:
    """Seconds per frame of inference of an untrained model of ``cfg`` (with the
    inference-only ``settings``, e.g. the stereo alignment) on the first ``frames`` frames
    of a split. An untrained model keeps more anchors and boxes than a trained one: an
    overestimate, as the training probe's."""
    import torch

    from .config import apply_inference_overrides
    from .data.dataset import KittiDataset
    from .inference import predict_frame
    from .model.detector import TLNet

    c = copy.deepcopy(cfg)
    apply_inference_overrides(c, list(settings))
    ds = KittiDataset(data_root, split, stereo=c.model.mode == "stereo")
    model = TLNet(c.model).eval()
    model.set_precision(c.train.precision, c.train.channels_last, notice=False)
    n = max(1, min(frames, len(ds)))
    with torch.inference_mode():
        predict_frame(model, ds[0])  # the first call sets up the anchor pool and the kernels
        t = time.time()
        for i in range(n):
            predict_frame(model, ds[i])
    return (time.time() - t) / n
