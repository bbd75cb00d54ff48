"""Overfit check: train on a few frames and evaluate on the same frames.

If a model cannot memorise a handful of frames, targets, decoding or export disagree and
no other figure can be trusted. KITTI's R11 rule caps AP when a split holds few ground
truths (docs/evaluation.md), so the check takes the training frames with the most
*moderate* cars.

Usage:
    python benchmarks/overfit.py --data ROOT --out RUN [--split train] [--frames 16] [--mode mono]
        [--preset cpu] [--set train.stage_iters=100,200,3000,1200 ...]

Prints the chosen frame ids, the validation AP logged during training (RUN/val.csv) and
the final paper-style tables on those frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tlnet import provenance
from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.demo import paper_tables
from tlnet.evaluation import evaluate
from tlnet.evaluation.kitti import objects_in_difficulty
from tlnet.inference import load_model, predict_dataset
from tlnet.atomic import atomic_write_text
from tlnet.training import train

import common  # benchmarks/ is on sys.path when run as a script

# memorising needs no regularisation; the flip would show every frame two ways
DEFAULTS = ["model.dropout=0.0", "train.flip=0.0", "train.stage_iters=100,200,3000,1200", "train.val_every=800"]


def moderate_count(objects, cls="Car") -> int:
    o = objects.of_type(cls)
    return int(objects_in_difficulty(o, "moderate").sum())


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    common.add_data(ap)
    ap.add_argument("--out", required=True, help="the run folder (reused when it holds final.pt)")
    common.add_split(ap, "train")
    common.add_frames(ap, 16, "frames trained on and evaluated (those with the most moderate cars; default 16)")
    common.add_mode(ap, "mono")
    common.add_preset(ap)
    common.add_sets(ap)
    args = ap.parse_args(argv)
    ds = KittiDataset(args.data, args.split)
    counts = np.array([moderate_count(ds.labels(fid)) for fid in ds.ids])
    chosen = sorted(ds.ids[i] for i in np.argsort(-counts, kind="stable")[: args.frames])
    print(f"{len(chosen)} frames with {int(np.sort(counts)[::-1][: args.frames].sum())} moderate cars: "
          + " ".join(chosen))
    out = Path(args.out)
    cfg = make_config(args.preset, DEFAULTS + [f"train.val_frames={len(chosen)}"] + args.overrides, mode=args.mode)
    provenance.use_threads(cfg.train.threads)  # --set train.threads=N; training pins the same count
    print(provenance.describe())
    if not (out / "final.pt").exists():
        train(cfg, args.data, chosen, out, resume=(out / "last.pt").exists(), val_split=chosen)
    model, _ = load_model(out / "final.pt", "cpu")
    eval_ds = KittiDataset(args.data, chosen, stereo=args.mode == "stereo")
    gts, dets = [], []
    for fid, objects in predict_dataset(model, eval_ds, progress=False):
        gts.append(eval_ds.labels(fid))
        dets.append(objects)
    res = evaluate(gts, dets)
    atomic_write_text(out / "overfit_eval.json", json.dumps(res, indent=1, default=float))
    print((out / "val.csv").read_text() if (out / "val.csv").exists() else "")
    print(paper_tables({f"{args.mode} on its {len(chosen)} training frames": res}))


if __name__ == "__main__":
    main()
