"""``tlnet infer``: KITTI result files for every frame of a split."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("infer", help="run a trained checkpoint on a split and write KITTI result files",
                       description="Writes OUT/<frame>.txt (16 fields, score last) for every frame of the split, "
                                   "empty files for frames without detections; then `tlnet eval` reads OUT.")
    p.add_argument("--checkpoint", help="a .pt file written by tlnet train (mono or stereo)")
    p.add_argument("--runtime", choices=("torch", "onnx"), default="torch",
                   help="run the networks in torch (--checkpoint) or in onnxruntime (--model, from tlnet export)")
    p.add_argument("--model", help="with --runtime onnx: the folder tlnet export wrote")
    p.add_argument("--data", required=True, help="dataset root (KITTI layout)")
    p.add_argument("--split", default="val")
    p.add_argument("--out", required=True, help="result folder")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N or mps")
    p.add_argument("--force", action="store_true", help="replace result files already in OUT")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="model.KEY=VALUE",
                   help="change an inference-only setting of the checkpoint (thresholds, caps, NMS, "
                        "model.roi_sampling); repeatable")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..checkpoint import resolve_device
    from ..inference import run_inference

    from ..errors import TLNetError

    if args.runtime == "onnx":
        if not args.model or args.checkpoint:
            raise TLNetError("--runtime onnx runs --model DIR (the folder tlnet export wrote), not --checkpoint")
    else:
        if args.model:
            raise TLNetError("--model is an ONNX export folder: pass --runtime onnx with it")
        if not args.checkpoint:
            raise TLNetError("pass --checkpoint RUN/final.pt (or --runtime onnx --model DIR)")
        resolve_device(args.device, "--device")  # a bad or absent device fails before the checkpoint is read
    res = run_inference(args.checkpoint, args.data, args.split, args.out, args.device, not args.no_progress,
                        overwrite=args.force, overrides=args.overrides,
                        onnx_model=args.model if args.runtime == "onnx" else None)
    print(f"{res['mode']} checkpoint: {res['detections']} detections in {res['frames']} frames, "
          f"{res['seconds_per_frame'] * 1000:.0f} ms/frame -> {args.out}")
    return 0
