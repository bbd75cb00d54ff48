"""Frames per second of one process at several batch sizes, and of torchrun processes.

Usage:
    python benchmarks/scale_speed.py --data ROOT [--preset cpu] [--mode stereo]
        [--steps 40] [--layouts 1x1,1x2,2x1] [--threads-per-machine 2] [--set key=value ...]
        [--json OUT.json]

Each layout ``KxB`` is a real ``tlnet train`` run of K processes (torchrun, gloo on the
CPU, nccl on CUDA) with ``train.batch_size=B``, over the same first ``--steps`` steps
of the schedule (stage_iters scaled down, all four stages: objectness, + RPN, +
refinement, SGD), from scratch, in a fresh run folder. The CPU threads of the machine
(``--threads-per-machine``) are split evenly over the K processes, so 1x1 and 2x1 use
the same cores. Reported: steps/s and frames/s (steps x K x B / seconds, the training
loop's own clock: model construction and data indexing excluded, PNG decoding of the
first frames included), and the speed-up over the first layout. Prints each layout's figures
as it finishes, then a Markdown table of all (``| layout (processes x frames) | threads each |
steps/s | frames/s | vs 1x1 |``); ``--json`` also writes the rows and the arguments.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tlnet import provenance

import common  # benchmarks/ is on sys.path when run as a script

LINE = re.compile(r"trained (\d+) iterations in (\d+) s \(([\d.]+) it/s, ([\d.]+) frames/s")


def run_layout(data, procs: int, batch: int, steps: int, preset: str, mode: str, threads: int, extra: list,
               work: Path) -> dict:
    out = work / f"{procs}x{batch}"
    quarter = max(1, steps // 4)
    sets = [f"train.stage_iters={quarter},{quarter},{steps - 3 * quarter},{quarter}", f"train.batch_size={batch}",
            f"train.threads={threads}", "train.checkpoint_every=100000", "train.log_every=10"] + extra
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"] \
        if procs > 1 else [sys.executable]
    cmd = launcher + ["-m", "tlnet", "train", "--data", str(data), "--out", str(out), "--preset", preset, "--mode",
                      mode, "--no-progress"] + common.set_args(sets)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    print("+ " + " ".join(cmd), flush=True)
    t = time.time()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.time() - t
    if done.returncode != 0:
        sys.exit(f"layout {procs}x{batch} failed:\n{done.stderr[-2000:]}")
    m = LINE.search(done.stdout)
    if not m:
        sys.exit(f"layout {procs}x{batch}: no summary line in the output:\n{done.stdout[-2000:]}")
    n = int(m.group(1))
    seconds = n / float(m.group(3))
    return {"layout": f"{procs}x{batch}", "processes": procs, "batch_size": batch, "threads_per_process": threads,
            "steps": n, "seconds": round(seconds, 2), "steps_per_s": round(n / seconds, 3),
            "frames_per_s": round(n * procs * batch / seconds, 3), "wall_s": round(wall, 1)}


def parse_layout(text: str) -> tuple:
    """"KxB" -> (K processes, B frames each)."""
    procs, batch = (int(v) for v in text.lower().split("x"))
    if procs < 1 or batch < 1:
        raise ValueError(text)
    return procs, batch


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    common.add_data(ap)
    common.add_preset(ap)
    common.add_mode(ap)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--layouts", default="1x1,1x2,2x1", help="KxB: K processes of B frames each")
    ap.add_argument("--threads-per-machine", type=int, default=os.cpu_count() or 1)
    common.add_sets(ap)
    common.add_json(ap, "also write the rows and the arguments as JSON to this file")
    args = ap.parse_args(argv)
    try:
        layouts = [parse_layout(v) for v in args.layouts.split(",")]
    except ValueError:
        ap.error(f"--layouts {args.layouts}: comma-separated KxB, e.g. 1x1,1x2,2x1")
    rows = []
    with tempfile.TemporaryDirectory(prefix="tlnet_scale_") as tmp:
        for procs, batch in layouts:
            threads = max(1, args.threads_per_machine // procs)
            rows.append(run_layout(args.data, procs, batch, args.steps, args.preset, args.mode, threads,
                                   args.overrides, Path(tmp)))
            print(rows[-1], flush=True)
    base = rows[0]["frames_per_s"]
    print(f"\n{provenance.cpu_name()}, {os.cpu_count()} CPUs; preset {args.preset}, "
          f"{args.mode}, {args.steps} steps from scratch\n")
    print("| layout (processes x frames) | threads each | steps/s | frames/s | vs " + rows[0]["layout"] + " |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['layout']} | {r['threads_per_process']} | {r['steps_per_s']:.3f} | {r['frames_per_s']:.3f} | "
              f"{r['frames_per_s'] / base:.2f}x |")
    if args.json:
        from tlnet.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps({"rows": rows, "args": vars(args)}, indent=2))


if __name__ == "__main__":
    main()
