"""One-command check of a GPU: training speed (fp32, bf16), inference speed, peak memory, and
whether the device computes the same losses as the CPU.

Usage (on a machine with one NVIDIA GPU; nothing but torch, torchvision, numpy, Pillow,
matplotlib, tqdm and PyYAML is needed, and the project need not be installed)::

    PYTHONPATH=src python benchmarks/gpu_check.py [--json out.json] [--budget-s 420]
        [--frames 8] [--iters 200] [--compare-iters 4] [--rtol 0.05] [--work DIR]

    PYTHONPATH=src python benchmarks/gpu_check.py --device cpu --tiny   # smoke run, seconds

What it does, one printed line per phase (``[  12.3 s] ...``, seconds since the start):

1. **synth**: ``--frames`` synthetic stereo frames (``tlnet.data.synth``, KITTI size
   1242x375, ``--seed``) in KITTI layout under a temporary folder (or ``--work DIR``).
2. **train fp32, train bf16**: the ``paper`` preset (VGG-16, 384x1248 stereo; ``--tiny``:
   the ``tiny`` preset at 64x192) trained from scratch for ``--iters`` iterations spread
   evenly over the four stages (objectness; + RPN; + refinement; SGD), once with
   ``train.precision=fp32`` and once with ``bf16``, through ``tlnet.training.train`` (the
   code ``tlnet train`` runs; ``train.workers=0``, no flip). Each stage is one ``train``
   call (the later ones resume the run's checkpoint), so that the time budget is checked
   between stages. Reported per stage: ms per iteration *in steady state* (from the
   timestamps of ``RUN/metrics.csv``, leaving out the first logged block of each stage:
   CUDA/cuDNN warm-up, first PNG decodes); ``it/s`` is the steady throughput over the whole
   schedule, ``wall it/s`` the iterations over the seconds ``train`` itself reports (warm-up
   and the checkpoint written at the end of each stage included). A precision the device
   has no fast path for falls back to fp32 (the summary says which ran).
3. **inference**: the trained checkpoint (``tlnet.inference.load_model``; the finished fp32
   run's, else the bf16 run's, else the last one saved) predicts every frame
   (``predict_dataset``), in fp32 and in bf16; ms/frame is the mean over all frames
   but the first (warm-up), with ``torch.cuda.synchronize()`` around each, and includes
   reading and preprocessing the frame, as ``tlnet infer`` does. Detections are summed over
   all frames (after a few hundred iterations they mean little; the count shows the
   post-processing ran).
4. **loss check**: the same configuration (fp32, ``model.dropout=0``, no flip, same seed and
   frames) trained for ``--compare-iters`` iterations on the CPU and on the device, with
   ``train.stage_iters`` spread so that every stage is reached (4 iterations: 1,1,1,1). The
   per-iteration losses are read back from both runs' ``RUN/metrics.csv`` and compared term
   by term (only the terms the stage trains: objectness from stage 1, rpn_* from 2,
   refine_* from 3). A pair agrees when ``|device - cpu| <= atol + rtol * |cpu|``.
5. **summary**: a Markdown table (device, torch, it/s, ms/frame, peak memory, loss check,
   wall time), also written as JSON to ``--json PATH``.

Why a relative tolerance (default 5 %) and not exact agreement: the CPU (oneDNN) and the GPU
(cuDNN) pick different convolution algorithms (implicit GEMM, Winograd, FFT) that sum in
different orders (TF32 is switched off for the loss check, so both sides compute in
float32; the timing runs keep torch's default, which lets cuDNN use TF32, and the summary
prints that flag). The differences grow through the 13 VGG layers and are then amplified by discrete steps: the
objectness threshold and the anchor cap keep the highest-probability anchors, and NMS and
the top-K proposals are selections, so a score a hair apart can swap an anchor or proposal
and with it the sampled boxes; after the first update Adam divides by the root of tiny
second moments. A real device bug (a tensor left on the wrong device, a CUDA-only code
path, a missed synchronisation, an uninitialised buffer) shows as a loss off by a factor or
a non-finite value, not by a few percent. The absolute floor (``--atol``, default 1e-3)
covers near-zero terms (few positives) and the 5 decimals ``metrics.csv`` keeps. With
``--device cpu`` both runs are on the CPU and must agree exactly (CPU training is
deterministic run to run on one machine), whatever ``--rtol``.

Time budget: every phase, and every stage of the two training runs, first estimates its
cost from what has been measured so far and is skipped, with a printed note, when it would
end past ``--budget-s`` (default 420 s), counting the estimated cost of the phases still to
come after it (inference, loss check), so that the timing phases do not crowd out the loss
check. The CPU half of the loss check on the paper preset is estimated at
``CPU_SECONDS_PER_ITERATION`` (a 16-core host; the project's 2-core CPU takes about 7.5 s for
one paper forward pass). Skipped phases are listed in the summary and the JSON.

Reading the output: the phase lines show where it is and what each stage measured; the
loss check prints a table of every compared value (CPU, device, relative difference,
agree); the summary's ``train`` rows give steady and wall it/s, the iterations run (marked
incomplete when the budget or an error stopped the run early), the precision that really
ran, and ms/it per stage (stage 1 is the backbone and objectness alone, stage 3 adds the
RPN on every anchor and the refinement head, usually the slowest); ``peak GPU memory`` is
``torch.cuda.max_memory_allocated`` per phase (reset before each), not what ``nvidia-smi``
shows (the caching allocator holds more); ``skipped`` and ``errors`` list what did not run.

The last line says PASS, FAIL or INCOMPLETE (the loss check was skipped for the budget).
Exit status: 0 when every phase that ran succeeded and the loss check passed (or was
skipped for the budget); 1 when the loss check failed or a phase raised (its traceback is
printed and the remaining phases still run); 2 when the device is not available (one line,
e.g. ``--device cuda`` on a machine without CUDA) or ``--work`` is not empty.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

_T0 = time.perf_counter()  # the wall time and the budget count the imports too

import torch

from tlnet.atomic import atomic_write_text
from tlnet.checkpoint import resolve_device
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.data.synth.generate import generate_dataset
from tlnet.errors import TLNetError
from tlnet.inference import load_model, predict_dataset
from tlnet.provenance import cpu_name
from tlnet.training import STAGE_NAMES, train

LOSS_TERMS = ("objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box", "refine_ori")
# the first stage whose loss includes each term (tlnet.model.detector.TLNet.forward_train)
ACTIVE_FROM = {"objectness": 1, "rpn_cls": 2, "rpn_reg": 2, "refine_cls": 3, "refine_box": 3, "refine_ori": 3}
# budget estimates for what has not been measured yet (seconds per training iteration):
# the CPU half of the loss check on a GPU host, and a first device iteration
CPU_SECONDS_PER_ITERATION = {"paper": 15.0, "tiny": 0.5}
FIRST_DEVICE_SECONDS_PER_ITERATION = {"paper": 1.0, "tiny": 0.5}
CALL_OVERHEAD_S = {"paper": 5.0, "tiny": 1.0}  # model build, checkpoint load and save, per train() call
# a stage's cost per iteration relative to the one before it (RPN; refinement; SGD)
STAGE_GROWTH = {2: 2.0, 3: 3.0, 4: 1.2}
PRECISIONS = ("fp32", "bf16")


def spread(total: int, parts: int = 4) -> tuple:
    """``total`` iterations over ``parts`` stages, as evenly as possible, the earlier stages
    taking the remainder (4 -> 1,1,1,1; 6 -> 2,2,1,1; 200 -> 50,50,50,50)."""
    base, extra = divmod(int(total), parts)
    return tuple(base + (1 if k < extra else 0) for k in range(parts))


def read_metrics(path) -> list:
    """Rows of a run's metrics.csv as dicts (empty when the file is missing)."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _float(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def compare_losses(cpu_rows: list, dev_rows: list, iterations: int, rtol: float, atol: float) -> dict:
    """Compare two runs' per-iteration losses (metrics.csv rows, ``train.log_every=1``).

    Iterations 1..``iterations`` must be in both logs at the same stage; each term the
    stage trains (:data:`ACTIVE_FROM`) must be finite in both and agree within
    ``|dev - cpu| <= atol + rtol * |cpu|``. Returns a dict with ``passed``, the compared
    ``rows`` (iteration, stage, term, cpu, device, abs_diff, rel_diff, ok), the number of
    ``iterations_compared``, ``max_rel_diff`` (over the terms above ``atol``, whose relative
    error means something), ``max_abs_diff`` and the ``problems`` found."""
    by_it = [{int(_float(r.get("iteration"))): r for r in rows if math.isfinite(_float(r.get("iteration")))}
             for rows in (cpu_rows, dev_rows)]
    rows, problems, compared = [], [], 0
    for it in range(1, int(iterations) + 1):
        a, b = by_it[0].get(it), by_it[1].get(it)
        if a is None or b is None:
            problems.append(f"iteration {it} missing from the {'CPU' if a is None else 'device'} log")
            continue
        stage = int(_float(a.get("stage"))) if math.isfinite(_float(a.get("stage"))) else 0
        if a.get("stage") != b.get("stage"):
            problems.append(f"iteration {it}: stage {a.get('stage')} on the CPU, {b.get('stage')} on the device")
        terms = [t for t in LOSS_TERMS if ACTIVE_FROM[t] <= stage and t in a and t in b]
        if not terms:
            problems.append(f"iteration {it}: no loss column to compare")
            continue
        compared += 1
        for term in terms:
            x, y = _float(a[term]), _float(b[term])
            diff = abs(x - y)
            finite = math.isfinite(x) and math.isfinite(y)
            ok = finite and diff <= atol + rtol * abs(x)
            rel_diff = diff / abs(x) if finite and x != 0 else (0.0 if finite and diff == 0 else math.inf)
            rows.append({"iteration": it, "stage": stage, "term": term, "cpu": x, "device": y,
                         "abs_diff": diff if finite else math.inf, "rel_diff": rel_diff, "ok": ok})
            if not ok:
                problems.append(f"iteration {it} {term}: cpu {x:.5f}, device {y:.5f}"
                                + ("" if finite else " (not finite)"))
    # relative differences of near-zero terms (|cpu| <= atol, judged by the floor) say nothing
    rel = [r["rel_diff"] for r in rows if abs(r["cpu"]) > atol or not math.isfinite(r["cpu"])]
    return {"passed": not problems and compared == int(iterations), "rows": rows, "iterations_asked": int(iterations),
            "iterations_compared": compared, "values_compared": len(rows),
            "max_rel_diff": max(rel, default=None),
            "max_abs_diff": max((r["abs_diff"] for r in rows), default=None), "problems": problems}


class Clock:
    """Elapsed time against the budget; records the phases it turned away."""

    def __init__(self, budget_s: float, t0: float | None = None):
        self.t0 = time.perf_counter() if t0 is None else t0
        self.budget = float(budget_s)
        self.skipped = []

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def say(self, text: str) -> None:
        print(f"[{self.elapsed():7.1f} s] {text}", flush=True)

    def allows(self, phase: str, estimate_s: float, later_s: float = 0.0) -> bool:
        """Whether ``phase`` (about ``estimate_s``) and the phases after it (``later_s``) fit."""
        left = self.budget - self.elapsed()
        if estimate_s + later_s <= left:
            return True
        later = f" + {later_s:.0f} s for the phases after it" if later_s else ""
        self.say(f"SKIP {phase}: needs about {estimate_s:.0f} s{later}, {max(left, 0):.0f} s of the "
                 f"{self.budget:.0f} s budget left (--budget-s)")
        self.skipped.append(phase)
        return False


class Check:
    """The state of one run of the check: arguments, device, measurements, results."""

    def __init__(self, args, device: torch.device, work: Path):
        self.args, self.device, self.work = args, device, work
        self.cuda = device.type == "cuda"
        self.preset = "tiny" if args.tiny else "paper"
        self.clock = Clock(args.budget_s, _T0)
        self.data = work / "data"
        self.errors = []
        self.train = {}
        self.inference = {}
        self.loss_check = {"status": "SKIPPED", "passed": None}
        self.peak = {}
        self.overhead = CALL_OVERHEAD_S[self.preset]

    # -- helpers
    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)

    def reset_peak(self) -> None:
        if self.cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(self.device)

    def record_peak(self, phase: str) -> None:
        if self.cuda:
            self.peak[phase] = torch.cuda.max_memory_allocated(self.device) / 2 ** 30

    def overrides(self, device: str) -> list:
        a = self.args
        return [f"train.device={device}", "train.workers=0", "train.checkpoint_every=1000000000", "train.flip=0",
                f"train.seed={a.seed}", f"train.threads={a.threads}", "train.val_every=0"]

    def run_phase(self, name: str, fn, *fn_args):
        """Run one phase; an exception is printed and recorded, and the check goes on."""
        try:
            return fn(*fn_args)
        except Exception as exc:  # noqa: BLE001 -- a GPU check reports every failure it can
            traceback.print_exc()
            line = str(exc).splitlines()[0] if str(exc) else ""
            self.errors.append(f"{name}: {type(exc).__name__}: {line}")
            self.clock.say(f"ERROR in {name}: {type(exc).__name__}: {line}")
            return None

    def device_seconds_per_it(self) -> float:
        """The slowest measured stage on the device (seconds per iteration), else a guess."""
        seen = [s["steady_ms_per_it"] / 1000 for run in self.train.values() for s in run["stages"]]
        return max(seen) if seen else FIRST_DEVICE_SECONDS_PER_ITERATION[self.preset]

    def compare_estimate(self) -> float:
        n = self.args.compare_iters
        dev = self.device_seconds_per_it()
        cpu = dev if self.device.type == "cpu" else CPU_SECONDS_PER_ITERATION[self.preset]
        return n * (cpu + dev) + 2 * self.overhead

    def inference_estimate(self) -> float:
        return 2 * (self.args.frames * self.device_seconds_per_it() + self.overhead)

    def stage_estimate(self, precision: str, stage: int, n: int) -> float:
        fp32 = self.train.get("fp32", {}).get("stages", [])
        same = [s for s in fp32 if s["stage"] == stage]
        mine = self.train.get(precision, {}).get("stages", [])
        if precision != "fp32" and same:  # bf16 is not expected to be slower than fp32
            per_it = same[0]["steady_ms_per_it"] / 1000
        elif mine:
            per_it = mine[-1]["steady_ms_per_it"] / 1000 * STAGE_GROWTH.get(stage, 1.0)
        else:
            per_it = FIRST_DEVICE_SECONDS_PER_ITERATION[self.preset]
        return n * per_it + self.overhead

    # -- phases
    def synth(self) -> bool:
        a = self.args
        self.clock.say(f"synth: {a.frames} frames (1242x375, seed {a.seed}) -> {self.data}")
        t = time.perf_counter()
        stats = generate_dataset(self.data, a.frames, seed=a.seed, val_fraction=0.0,
                                 workers=min(os.cpu_count() or 1, max(1, a.frames // 2)), progress=False,
                                 contact_sheet=False)
        self.clock.say(f"synth: done in {time.perf_counter() - t:.1f} s ({stats.get('cars_per_frame')} cars per frame, "
                       f"{stats.get('frames_without_cars')} frames without cars)")
        return True

    def train_run(self, precision: str) -> None:
        a = self.args
        stages = spread(a.iters)
        log_every = max(1, min(n for n in stages if n) // 5)
        sets = self.overrides(a.device) + [f"train.precision={precision}",
                                           f"train.stage_iters={','.join(map(str, stages))}",
                                           f"train.log_every={log_every}"]
        out = self.work / f"train_{precision}"
        run = {"requested": precision, "precision": None, "stages": [], "iterations": 0, "seconds": 0.0,
               "complete": False, "run": str(out)}
        self.train[precision] = run
        self.reset_peak()
        start = 0
        for stage, n in enumerate(stages, 1):
            if n == 0:
                continue
            later = self.inference_estimate() + self.compare_estimate()
            estimate = self.stage_estimate(precision, stage, n)
            if not self.clock.allows(f"train {precision} stage {stage} and later", estimate, later):
                break
            self.clock.say(f"train {precision}: stage {stage}/4 ({STAGE_NAMES[stage - 1]}), {n} iterations")
            cfg = make_config(self.preset, sets, mode="stereo")
            t = time.perf_counter()
            res = train(cfg, self.data, "train", out, resume=start > 0, progress=False, max_iterations=n)
            wall = time.perf_counter() - t
            self.sync()
            done = int(res["iterations"])
            rows = [r for r in read_metrics(out / "metrics.csv") if start < _float(r.get("iteration")) <= start + done]
            steady = res["seconds"] / max(done, 1)
            if len(rows) >= 2:
                di = _float(rows[-1]["iteration"]) - _float(rows[0]["iteration"])
                ds = _float(rows[-1]["seconds"]) - _float(rows[0]["seconds"])
                if di > 0 and ds > 0:
                    steady = ds / di
            self.overhead = max(wall - res["seconds"], 0.0)
            run["stages"].append({"stage": stage, "name": STAGE_NAMES[stage - 1], "iterations": done,
                                  "seconds": res["seconds"], "wall_seconds": wall,
                                  "steady_ms_per_it": 1000 * steady})
            run["precision"] = res.get("precision")
            run["iterations"] += done
            run["seconds"] += res["seconds"]
            start += done
            # totals after every stage: a later stage that fails or is skipped leaves them valid
            steady_s = sum(s["iterations"] * s["steady_ms_per_it"] / 1000 for s in run["stages"])
            run.update(complete=start == sum(stages), it_per_s=run["iterations"] / max(steady_s, 1e-9),
                       wall_it_per_s=run["iterations"] / max(run["seconds"], 1e-9))
            self.record_peak(f"train {precision}")
            run["peak_memory_gib"] = self.peak.get(f"train {precision}")
            self.clock.say(f"train {precision}: stage {stage} {1000 * steady:.1f} ms/it steady "
                           f"({done} it in {res['seconds']:.1f} s, ran as {run['precision']})")

    def checkpoint(self):
        """The checkpoint inference uses: a finished run's (fp32 first), else the last one saved."""
        for name in ("final.pt", "last.pt"):
            for precision in PRECISIONS:
                path = self.work / f"train_{precision}" / name
                if path.exists():
                    return path
        return None

    def infer(self, precision: str) -> None:
        ckpt = self.checkpoint()
        if ckpt is None:
            self.clock.say(f"SKIP inference {precision}: no training checkpoint")
            self.clock.skipped.append(f"inference {precision}")
            return
        if not self.clock.allows(f"inference {precision}", self.inference_estimate() / 2, self.compare_estimate()):
            return
        self.clock.say(f"inference {precision}: {ckpt.parent.name}/{ckpt.name} on {self.args.frames} frames")
        self.reset_peak()
        model, cfg = load_model(ckpt, device=self.args.device, overrides=(f"train.precision={precision}",))
        ds = KittiDataset(self.data, "trainval", stereo=cfg.model.mode == "stereo", with_labels=False)
        times, detections = [], 0
        with torch.inference_mode():
            self.sync()
            t = time.perf_counter()
            for _, objects in predict_dataset(model, ds, progress=False):
                self.sync()
                now = time.perf_counter()
                times.append(now - t)
                t = now
                detections += len(objects)
        timed = times[1:] if len(times) > 1 else times  # the first frame warms up (cuDNN, allocator)
        res = {"requested": precision, "precision": model.precision, "checkpoint": str(ckpt), "frames": len(times),
               "timed_frames": len(timed), "ms_per_frame": 1000 * sum(timed) / max(len(timed), 1),
               "first_frame_ms": 1000 * times[0] if times else None, "detections": detections}
        del model
        self.record_peak(f"inference {precision}")
        if f"inference {precision}" in self.peak:
            res["peak_memory_gib"] = self.peak[f"inference {precision}"]
        self.inference[precision] = res
        self.clock.say(f"inference {precision}: {res['ms_per_frame']:.1f} ms/frame over {len(timed)} frames "
                       f"(first {res['first_frame_ms']:.0f} ms), {detections} detections, ran as {res['precision']}")

    def compare(self) -> None:
        a = self.args
        if not self.clock.allows("loss check", self.compare_estimate()):
            self.loss_check = {"status": "SKIPPED", "passed": None, "reason": "budget"}
            return
        stages = spread(a.compare_iters)
        same = self.device.type == "cpu"
        rtol, atol = (0.0, 0.0) if same else (a.rtol, a.atol)
        sets = ["train.precision=fp32", "model.dropout=0", f"train.stage_iters={','.join(map(str, stages))}",
                "train.log_every=1"]
        runs = {}
        # TF32 off for the comparison: it is a float32-vs-float32 check (the timing runs keep torch's default)
        tf32 = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
        torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
        try:
            self._compare_runs(runs, stages, sets)
        finally:
            torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = tf32
        self._report_compare(runs, same, rtol, atol)

    def _compare_runs(self, runs: dict, stages, sets) -> None:
        a = self.args
        for where, dev in (("cpu", "cpu"), ("device", a.device)):
            out = self.work / f"compare_{where}"
            self.clock.say(f"loss check: {where} run, {a.compare_iters} iterations (stages "
                           f"{','.join(map(str, stages))}) on {dev}")
            cfg = make_config(self.preset, self.overrides(dev) + sets, mode="stereo")
            if where == "device":
                self.reset_peak()
            train(cfg, self.data, "train", out, progress=False)
            if where == "device":
                self.record_peak("loss check")
            runs[where] = read_metrics(out / "metrics.csv")

    def _report_compare(self, runs: dict, same: bool, rtol: float, atol: float) -> None:
        a = self.args
        res = compare_losses(runs["cpu"], runs["device"], a.compare_iters, rtol, atol)
        res.update(status="PASS" if res["passed"] else "FAIL", rtol=rtol, atol=atol, same_device=same)
        self.loss_check = res
        print(f"\nloss check, CPU vs {a.device} (agree: |dev - cpu| <= {atol:g} + {rtol:g} * |cpu|"
              + (", same device: exactly" if same else "") + ")\n")
        print("| iteration | stage | term | cpu | device | rel. diff | agree |\n|---|---|---|---|---|---|---|")
        for r in res["rows"]:
            print(f"| {r['iteration']} | {r['stage']} | {r['term']} | {r['cpu']:.5f} | {r['device']:.5f} | "
                  f"{100 * r['rel_diff']:.3f} % | {'yes' if r['ok'] else 'NO'} |")
        for p in res["problems"]:
            print(f"problem: {p}")
        print(flush=True)
        self.clock.say(f"loss check: {res['status']} ({res['iterations_compared']}/{a.compare_iters} iterations, "
                       f"{res['values_compared']} values)")


def environment(device: torch.device) -> dict:
    env = {"device": str(device), "torch": torch.__version__, "python": platform.python_version(),
           "cpu": cpu_name(), "cpu_threads": torch.get_num_threads()}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(device_name=torch.cuda.get_device_name(device), cuda=torch.version.cuda,
                   cudnn=torch.backends.cudnn.version(), gpu_memory_gib=props.total_memory / 2 ** 30,
                   capability=f"{props.major}.{props.minor}")
        try:
            env["cudnn_allow_tf32"] = bool(torch.backends.cudnn.allow_tf32)
            env["matmul_precision"] = torch.get_float32_matmul_precision()
        except (AttributeError, RuntimeError):
            pass
    else:
        env["device_name"] = f"CPU ({env['cpu']}, {env['cpu_threads']} torch threads)"
    return env


def _fmt(value, spec=".1f", unit=""):
    return "-" if value is None else f"{value:{spec}}{unit}"


def summary(check: Check, env: dict) -> dict:
    a = check.args
    lc = {k: v for k, v in check.loss_check.items()}
    out = {**env, "preset": check.preset, "frames": a.frames, "iters": a.iters, "compare_iters": a.compare_iters,
           "budget_s": a.budget_s, "seed": a.seed,
           "it_per_s_fp32": check.train.get("fp32", {}).get("it_per_s"),
           "it_per_s_bf16": check.train.get("bf16", {}).get("it_per_s"),
           "ms_per_frame_fp32": check.inference.get("fp32", {}).get("ms_per_frame"),
           "ms_per_frame_bf16": check.inference.get("bf16", {}).get("ms_per_frame"),
           "peak_memory_gib": max(check.peak.values()) if check.peak else None,
           "peak_memory_gib_by_phase": dict(check.peak), "train": check.train, "inference": check.inference,
           "loss_check": lc, "skipped": list(check.clock.skipped), "errors": list(check.errors),
           "wall_seconds": check.clock.elapsed()}
    return out


def print_summary(s: dict) -> None:
    cuda = s["device"].startswith("cuda")
    dev = f"{s['device_name']} ({s['device']}" + (f", CUDA {s.get('cuda')}, cuDNN {s.get('cudnn')}, "
                                                 f"{s.get('gpu_memory_gib', 0):.0f} GiB" if cuda else "") + ")"
    lines = ["| item | value |", "|---|---|", f"| device | {dev} |", f"| torch | {s['torch']} |",
             f"| preset | {s['preset']} (stereo), {s['frames']} synthetic frames |"]
    if cuda and "cudnn_allow_tf32" in s:
        lines.append(f"| float32 convs in TF32 (cuDNN) | {s['cudnn_allow_tf32']}; matmul precision "
                     f"{s.get('matmul_precision')} |")
    for p in PRECISIONS:
        run = s["train"].get(p)
        if not run or not run["stages"]:
            lines.append(f"| train {p} | - (not run) |")
            continue
        per_stage = " / ".join(f"{st['steady_ms_per_it']:.1f}" for st in run["stages"])
        lines.append(f"| train {p} (ran as {run['precision']}) | {run['it_per_s']:.2f} it/s steady, "
                     f"{run['wall_it_per_s']:.2f} it/s wall, {run['iterations']} it"
                     f"{'' if run['complete'] else ' (incomplete)'}; ms/it per stage {per_stage} |")
    for p in PRECISIONS:
        inf = s["inference"].get(p)
        lines.append(f"| inference {p} | " + ("- (not run)" if not inf else
                     f"{inf['ms_per_frame']:.1f} ms/frame (ran as {inf['precision']}), {inf['detections']} detections "
                     f"on {inf['frames']} frames") + " |")
    by = ", ".join(f"{k} {v:.2f}" for k, v in s["peak_memory_gib_by_phase"].items())
    lines.append(f"| peak GPU memory | {_fmt(s['peak_memory_gib'], '.2f', ' GiB')}" + (f" ({by})" if by else "")
                 + " |")
    lc = s["loss_check"]
    if "rows" in lc:
        rel = lc.get("max_rel_diff")
        lines.append(f"| loss check (CPU vs {s['device']}) | {lc['status']}: {lc['iterations_compared']}/"
                     f"{lc['iterations_asked']} iterations, {lc['values_compared']} values, max rel. diff "
                     f"{_fmt(None if rel is None else 100 * rel, '.3f', ' %')}, max abs. diff "
                     f"{_fmt(lc.get('max_abs_diff'), '.5f')} (rtol {lc['rtol']:g}, atol {lc['atol']:g}) |")
    else:
        lines.append(f"| loss check | {lc.get('status', 'SKIPPED')} ({lc.get('reason', 'not run')}) |")
    lines.append(f"| wall time | {s['wall_seconds']:.1f} s (budget {s['budget_s']:g} s) |")
    lines.append(f"| skipped | {'; '.join(s['skipped']) or '-'} |")
    lines.append(f"| errors | {'; '.join(s['errors']) or '-'} |")
    print("\n## TLNet GPU check\n")
    print("\n".join(lines), flush=True)


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="device to check: cuda (default), cuda:N, or cpu (smoke run)")
    ap.add_argument("--tiny", action="store_true",
                    help="the tiny preset (64x192) with 3 frames and 8 iterations: a smoke run of seconds")
    ap.add_argument("--frames", type=int, default=None, help="synthetic frames (default 8; --tiny: 3)")
    ap.add_argument("--iters", type=int, default=None,
                    help="training iterations per precision, spread over the 4 stages (default 200; --tiny: 8)")
    ap.add_argument("--compare-iters", type=int, default=4,
                    help="iterations of the CPU-vs-device loss check (default 4: one per stage)")
    ap.add_argument("--rtol", type=float, default=0.05, help="relative tolerance of the loss check (default 0.05)")
    ap.add_argument("--atol", type=float, default=1e-3, help="absolute floor of the loss check (default 1e-3)")
    ap.add_argument("--budget-s", type=float, default=420.0, help="wall-clock budget in seconds (default 420)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the frames and of training (default 0)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: the CPUs this process may use; 0: torch's default)")
    ap.add_argument("--work", default=None, help="folder for frames and runs (must be empty or new; kept); "
                                                 "default: a temporary folder, removed at the end")
    ap.add_argument("--json", default=None, help="also write the summary as JSON to this file")
    args = ap.parse_args(argv)
    args.frames = (3 if args.tiny else 8) if args.frames is None else args.frames
    args.iters = (8 if args.tiny else 200) if args.iters is None else args.iters
    for name in ("frames", "iters", "compare_iters"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.threads is None:  # a container's CPU quota, not the host's core count
        args.threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if args.rtol < 0 or args.atol < 0 or args.budget_s <= 0 or args.threads < 0:
        ap.error("--rtol, --atol and --threads must be >= 0, --budget-s > 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        device = resolve_device(args.device, "--device")
    except TLNetError as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    args.device = str(device)  # "CUDA" -> "cuda", "auto" -> what it resolved to: train.device takes this
    if args.work is not None:
        work = Path(args.work)
        if work.exists() and (not work.is_dir() or any(work.iterdir())):
            print(f"gpu_check: --work {work} is not an empty folder", file=sys.stderr)
            return 2
        work.mkdir(parents=True, exist_ok=True)
    else:
        work = Path(tempfile.mkdtemp(prefix="tlnet-gpu-check-"))
    if args.threads:
        torch.set_num_threads(args.threads)
    check = Check(args, device, work)
    check.clock.say(f"gpu check on {device}, torch {torch.__version__}, preset {check.preset}, "
                    f"budget {args.budget_s:g} s, work folder {work}")
    env = {"device": str(device), "torch": torch.__version__, "device_name": "unknown"}
    try:
        # the frames first: the generator forks its workers, which is safer before CUDA starts
        have_frames = check.run_phase("synth", check.synth)
        env = check.run_phase("device", environment, device) or {
            "device": str(device), "torch": torch.__version__, "device_name": "unknown (see the error)"}
        check.clock.say(f"device: {env['device_name']}")
        if not have_frames:
            check.clock.say("no frames: nothing else can run")
        else:
            for precision in PRECISIONS:
                check.run_phase(f"train {precision}", check.train_run, precision)
            for precision in PRECISIONS:
                check.run_phase(f"inference {precision}", check.infer, precision)
            check.run_phase("loss check", check.compare)
            if "loss check" in [e.split(":")[0] for e in check.errors]:
                check.loss_check = {"status": "FAIL", "passed": False, "reason": "error"}
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    s = summary(check, env)
    print_summary(s)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(_json_safe(s), indent=2, default=str) + "\n")
        print(f"\nwrote {path}")
    failed = check.loss_check.get("status") == "FAIL" or bool(check.errors)
    verdict = "FAIL" if failed else ("PASS" if check.loss_check.get("status") == "PASS" else "INCOMPLETE")
    print(f"\n{verdict}" + (f" ({len(check.errors)} error(s))" if check.errors else "")
          + (f"; skipped: {', '.join(check.clock.skipped)}" if check.clock.skipped else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
