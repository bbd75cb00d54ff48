"""``tlnet export``: a checkpoint's networks as ONNX graphs, for onnxruntime."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("export", help="write a checkpoint's networks as ONNX graphs (tlnet detect/infer --runtime onnx)",
                       description="Writes OUT/backbone.onnx, OUT/rpn.onnx, OUT/refine.onnx at the checkpoint's input "
                                   "size and OUT/export.json (config, input size, normalisation, anchor sizes, format "
                                   "version). Anchors, RoIAlign, NMS and the alignment stay in tlnet's code. Needs "
                                   "pip install -e '.[onnx]'.")
    p.add_argument("--checkpoint", required=True, help="a .pt file written by tlnet train (mono or stereo)")
    p.add_argument("--out", required=True, help="export folder (must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="replace an export already in OUT")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..export import export_onnx

    meta = export_onnx(args.checkpoint, args.out, force=args.force)
    sizes = ", ".join(f"{g}.onnx" for g in meta["graphs"])
    w, h = meta["input_size"]
    print(f"{meta['mode']} model {args.checkpoint} (iteration {meta['iteration']}) at {w}x{h}: {sizes}, "
          f"export.json -> {args.out}")
    return 0
