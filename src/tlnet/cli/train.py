"""``tlnet train``: staged training of the monocular baseline or TLNet stereo."""

from __future__ import annotations

import os
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("train", help="train a mono or stereo detector with the paper's staged schedule",
                       description="Stages: objectness only, + 3D RPN, + refinement (Adam), then SGD fine-tuning. "
                                   "Checkpoints (atomic) go to RUN/last.pt every train.checkpoint_every iterations "
                                   "and RUN/final.pt at the end; --resume continues exactly. Several processes: "
                                   "torchrun --standalone --nproc_per_node=K -m tlnet train ... (gloo on the CPU, "
                                   "nccl on CUDA; each step takes K x train.batch_size frames).")
    p.add_argument("--data", required=True, help="dataset root (KITTI layout)")
    p.add_argument("--split", default="train", help="training split (default: train)")
    p.add_argument("--val-split", default=None, help="split for validation AP (e.g. val); none by default")
    p.add_argument("--mode", choices=("mono", "stereo"), default="stereo")
    p.add_argument("--preset", default="cpu", help="configuration preset: paper, cpu, tiny (default: cpu)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from last.pt with its saved config (--set may still change train.* "
                        "settings, e.g. a longer train.stage_iters)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.lr=3e-4 (repeatable)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from another checkpoint's weights (every tensor whose name and shape match, e.g. "
                        "TLNet from a mono model); the schedule, optimiser and random state start fresh, and "
                        "RUN/provenance.json records it")
    p.add_argument("--minutes", type=float, default=None,
                   help="size the schedule (the preset's stage proportions) so that training takes about this many "
                        "minutes on this machine, measured by a short probe first; an explicit train.stage_iters "
                        "wins; the plan is printed and kept in RUN/plan.json, and --resume keeps it")
    p.add_argument("--max-iterations", type=int, default=None, help="stop after this many iterations (schedule unchanged)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..checkpoint import resolve_device
    from ..config import make_config
    from ..distributed import launched_rank
    from ..training import train

    main = launched_rank() == 0  # under torchrun only rank 0 prints

    # on --resume the checkpoint's configuration is used (this one only supplies --mode, which must match
    # the checkpoint's); --set may change train.* settings only
    cfg = make_config(args.preset, [] if args.resume else args.overrides, mode=args.mode)
    plan = None
    if not args.resume:
        resolve_device(cfg.train.device, "train.device")  # before printing the config and loading data
        plan = _plan(cfg, args, main)
        if main:
            print("resolved config:\n" + cfg.to_json())
    if plan is not None and main:
        from ..budget import write_plan

        Path(args.out).mkdir(parents=True, exist_ok=True)
        write_plan(Path(args.out) / "plan.json", plan)
    res = train(cfg, args.data, args.split, args.out, resume=args.resume, val_split=args.val_split,
                progress=not args.no_progress, max_iterations=args.max_iterations,
                resume_overrides=args.overrides if args.resume else (), init=args.init)
    if not main:
        return 0
    print(f"trained {res['iterations']} iterations in {res['seconds']:.0f} s "
          f"({res['iterations_per_second']:.2f} it/s, {res['frames_per_second']:.2f} frames/s"
          f"{', %d processes' % res['world_size'] if res['world_size'] > 1 else ''}); checkpoint: {args.out}/last.pt")
    for row in res["val"]:
        print("validation: " + ", ".join(f"{k} {v}" for k, v in row.items()))
    return 0


def _plan(cfg, args, main: bool):
    """With ``--minutes``: the schedule sized on this machine (tlnet.budget.train_plan), set
    into ``cfg``; None without it, or where an explicit train.stage_iters wins."""
    from ..errors import TLNetError

    if args.minutes is None:
        return None
    if args.minutes <= 0:
        raise TLNetError(f"--minutes must be > 0, got {args.minutes}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # every rank would probe on its own
        raise TLNetError("--minutes plans a one-process run; under torchrun give train.stage_iters")
    if any(o.strip().startswith("train.stage_iters") for o in args.overrides):
        if main:
            print("--minutes: train.stage_iters is given and wins; no plan")
        return None
    if (Path(args.out) / "last.pt").exists():
        raise TLNetError("run folder already holds a checkpoint; pass --resume to continue it or choose another --out",
                         args.out)
    from ..budget import train_plan

    plan = train_plan(cfg, args.data, args.split, args.minutes)
    cfg.train.stage_iters = plan["stage_iters"][cfg.model.mode]
    if main:
        print(f"plan for {args.minutes:g} minutes: {plan['line']}")
    return plan
