"""Mono vs stereo (the paper's three tables) and the fusion ablation (its reweighting table).

Every row is trained with the same data, seed, preset and schedule, evaluated on the
same split with ``tlnet eval``'s code, and printed as Markdown tables (R11, as the paper):

    python benchmarks/experiments.py --data data/synth --out runs/exp \\
        --rows mono,stereo,add,concat [--seeds 0,1,2] [--preset cpu] [--split train]
        [--val-split val] [--threads N] [--set key=value ...]

With ``--seeds`` every row is trained once per seed (``RUN = OUT/ROW_sSEED``, ``--set
train.seed=SEED``) and the tables give each seed and the mean +- std (population std over
the seeds) of every cell, so that a difference between rows can be read against the
seed-to-seed spread (3-5 AP for one seed on synthetic data).

The ablation of the ``cpu`` preset (832x256, issue 15): ``mono_30`` (mono with the
``cpu`` preset's own mono schedule, 8,800 iterations: 30 minutes alone, equal wall time
with stereo), ``mono_eq`` (mono at stereo's 4,600 iterations: equal iterations),
``stereo``, ``stereo_official``, ``add``, ``concat`` (all at 4,600); ``stereo_align``: the
``stereo`` row's checkpoint evaluated with the stereo depth alignment on (beyond the paper;
it trains nothing, and trains ``stereo`` first when that row is missing). ``three`` (issue 18):
Car, Pedestrian and Cyclist in one stereo model, to hold against ``stereo`` (Car only);
when a row has other classes than Car, a table of every class at KITTI's thresholds
(moderate, R11 and R40) follows.

Older rows (measured with the 416x128 ``cpu`` preset of earlier versions): ``mono`` (baseline); ``stereo`` (TLNet, coherence reweighting); ``add`` and
``concat`` (stereo with plain addition / concatenation in both stages); ``stereo_s28``
(reweighting with s_i measured on 28x28 refinement crops, ``model.coherence_pool=1,4``);
``stereo_official`` (the official code's mean-centred, clamped coherence, reweighting the
mean-centred maps it feeds its heads); ``mono_long`` (mono with the 7,200 iterations its
30-minute budget holds beside another run; the other rows run 5,400); ``mono_12k`` (mono
alone on both cores, 12,000 iterations in its 30 minutes); ``stereo_seed1`` and
``stereo_seed2`` (``stereo`` with seeds 1 and 2, to see the seed-to-seed spread). The same
rows run on any dataset, e.g. the bent-road one (``tlnet synth --out data/hills2k --frames
2000 --seed 0 --road-grade 0.02``, ``--data data/hills2k --out runs/hills``) and the same
roads seen with a 1.6 m baseline (``tlnet synth --out data/hills2k_b16 --frames 2000 --seed
0 --road-grade 0.02 --baseline 1.6``: the disparity pixels of the paper's 1248-px input at
the small one; its left images and labels are those of ``hills2k``, so mono rows carry
over). A row whose ``RUN/final.pt`` and ``RUN/eval.json`` exist is reused, so the script
can be rerun after an interruption (training itself resumes with ``tlnet train --resume``).
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from tlnet.evaluation.report import build_report, class_table, paper_tables, seed_summary  # noqa: F401

import common  # benchmarks/ is on sys.path when run as a script

CPU_STEREO_ITERS = "400,800,3000,400"  # tlnet.config.CPU_STEREO_ITERS

ROWS = {  # the extra tlnet train arguments of each row
    "mono": ["--mode", "mono"],
    "mono_30": ["--mode", "mono"],  # the cpu preset gives mono its own 30-minute schedule
    "mono_eq": ["--mode", "mono", "--set", f"train.stage_iters={CPU_STEREO_ITERS}"],
    "stereo": ["--mode", "stereo"],
    "add": ["--mode", "stereo", "--set", "model.fusion_rpn=add", "--set", "model.fusion_refine=add"],
    "concat": ["--mode", "stereo", "--set", "model.fusion_rpn=concat", "--set", "model.fusion_refine=concat"],
    # reweighting with s_i measured on 28x28 refinement crops (the official code's finer grid);
    # more than twice the training time of the other rows on a CPU
    "stereo_s28": ["--mode", "stereo", "--set", "model.coherence_pool=1,4"],
    # TLNet with the official code's coherence (mean-centred per channel, clamped at 0) and the
    # mean-centred (RPN: unit-norm) maps it feeds its heads
    "stereo_official": ["--mode", "stereo", "--set", "model.coherence=official", "--set", "model.fused_maps=official"],
    # mono at equal *time* rather than equal iterations: a mono step costs less, so its
    # 30-minute budget holds 7,200 iterations (4.23 it/s even with another run on the other core)
    "mono_long": ["--mode", "mono", "--set", "train.stage_iters=650,1350,4550,650"],
    # mono alone on both cores: 12,000 iterations project to 25.6 min (benchmarks/train_speed.py)
    "mono_12k": ["--mode", "mono", "--set", "train.stage_iters=1100,2200,7600,1100"],
    # Car, Pedestrian and Cyclist in one model (issue 18); compare its Car AP with `stereo`
    "three": ["--mode", "stereo", "--set", "model.classes=Car,Pedestrian,Cyclist"],
    # the same TLNet row with another seed: how far one seed's AP can move
    "stereo_seed1": ["--mode", "stereo", "--set", "train.seed=1"],
    "stereo_seed2": ["--mode", "stereo", "--set", "train.seed=2"],
}

# rows that train nothing: another row's checkpoint inferred with other inference settings
# (RUN = OUT/ROW[_sSEED] holds results/ and eval.json; results/inference.json names the checkpoint)
DERIVED = {
    # TLNet with the stereo depth alignment (tlnet.model.alignment) at inference: the same weights
    "stereo_align": ("stereo", ["model.stereo_align=true"]),
}


def run(cmd: list) -> float:
    print("+ " + " ".join(cmd), flush=True)
    t = time.time()
    subprocess.run(cmd, check=True)
    return time.time() - t


def with_sources(runs: list) -> list:
    """(row, seed) pairs with each derived row's source row just before it (moved there when
    it is listed later, added when missing): the source's checkpoint must exist first."""
    runs = list(runs)
    for name, seed in list(runs):
        if name in DERIVED:
            source = (DERIVED[name][0], seed)
            if source in runs:
                runs.remove(source)
            runs.insert(runs.index((name, seed)), source)
    return runs


def evaluate(tlnet: list, args, run_dir: Path, ev: Path) -> None:
    run(tlnet + ["eval", "--label-dir", str(Path(args.data) / "training" / "label_2"),
                 "--result-dir", str(run_dir / "results"),
                 "--split", str(Path(args.data) / "ImageSets" / f"{args.val_split}.txt"), "--json", str(ev)])


def without_model_sets(argv: list) -> list:
    """``argv`` without its ``--set model.*`` pairs."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--set" and argv[i + 1].startswith("model."):
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main() -> None:
    ap = common.parser(__doc__)
    common.add_data(ap)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rows", type=common.comma_list(), default=["mono", "stereo"],
                    help=f"comma-separated rows of {', '.join([*ROWS, *DERIVED])} (default mono,stereo)")
    ap.add_argument("--seeds", type=common.comma_list(int), default=None,
                    help="comma-separated seeds: each row once per seed, mean +- std")
    common.add_preset(ap)
    common.add_split(ap, "train", "the training split (default train)")
    ap.add_argument("--val-split", default="val")
    common.add_sets(ap, "a config override of every row's training (repeatable)")
    common.add_threads(ap, "torch threads per training (0: default), e.g. 1 when two rows run side by side")
    args = ap.parse_args()
    unknown = [r for r in args.rows if r not in ROWS and r not in DERIVED]
    if unknown:
        ap.error(f"--rows: unknown row(s) {', '.join(unknown)}")
    tlnet = common.tlnet_command()
    out = Path(args.out)
    results, timing = {}, {}
    seeds = args.seeds or [None]
    runs = [(name, seed) for seed in seeds for name in args.rows]  # every row's seed 0 first
    runs = with_sources(runs)
    for name, seed in runs:
        key = name if seed is None else f"{name}_s{seed}"
        run_dir = out / key
        ckpt, ev = run_dir / "final.pt", run_dir / "eval.json"
        if name in DERIVED:
            source, settings = DERIVED[name]
            src = out / (source if seed is None else f"{source}_s{seed}") / "final.pt"
            # redone when the source was trained again since
            if not ev.exists() or ev.stat().st_mtime < src.stat().st_mtime:
                t_infer = run(tlnet + ["infer", "--checkpoint", str(src), "--data", args.data, "--split",
                                       args.val_split, "--out", str(run_dir / "results"), "--no-progress", "--force"]
                              + common.set_args(settings))
                evaluate(tlnet, args, run_dir, ev)
                timing[key] = {"infer_s": round(t_infer)}
            results[key] = json.loads(ev.read_text())
            continue
        if not (ckpt.exists() and ev.exists()):
            extra = common.set_args(args.overrides)
            if seed is not None:
                extra += ["--set", f"train.seed={seed}"]
            if args.threads:
                extra += ["--set", f"train.threads={args.threads}"]
            row = ROWS[name] + extra
            if (run_dir / "last.pt").exists():
                # the checkpoint holds the model settings; only train.* ones may be given again
                row = without_model_sets(row) + ["--resume"]
            t_train = run(tlnet + ["train", "--data", args.data, "--split", args.split, "--preset", args.preset,
                                   "--out", str(run_dir), "--no-progress"] + row)
            t_infer = run(tlnet + ["infer", "--checkpoint", str(ckpt), "--data", args.data, "--split", args.val_split,
                                   "--out", str(run_dir / "results"), "--no-progress", "--force"])
            evaluate(tlnet, args, run_dir, ev)
            timing[key] = {"train_s": round(t_train), "infer_s": round(t_infer)}
        results[key] = json.loads(ev.read_text())
    # the tables come from the run folders (tlnet.evaluation.report, as `tlnet report` prints them)
    print(f"\n{args.val_split} split\n")
    print(build_report([out / (name if seed is None else f"{name}_s{seed}") for name, seed in runs]) + "\n")
    if timing:
        print("wall time (s): " + json.dumps(timing))


if __name__ == "__main__":
    main()
