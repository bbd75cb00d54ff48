"""``tlnet detect``: one stereo pair (or one left image) + calibration in, 3D boxes out."""

from __future__ import annotations

from pathlib import Path

DEMO_CHECKPOINTS = ("runs/demo/stereo/final.pt", "runs/demo/mono/final.pt")


def register(sub) -> None:
    p = sub.add_parser("detect", help="detect 3D objects on one stereo pair (or one image with a mono checkpoint)",
                       description="Writes OUT/<name>.txt (KITTI result format) and OUT/<name>.png (boxes on the "
                                   "images and a bird's-eye view), <name> being the left image's file name without "
                                   "its suffix; refuses to replace them without --force.")
    p.add_argument("--left", required=True, help="left (camera 2) image")
    p.add_argument("--right", help="right (camera 3) image; required by stereo checkpoints")
    p.add_argument("--calib", required=True, help="KITTI calibration file (P2, and P3 for stereo)")
    p.add_argument("--plane", help="ground-plane file; default: flat road 1.65 m below the camera")
    p.add_argument("--checkpoint", help=f"model (default: the demo's, {DEMO_CHECKPOINTS[0]})")
    p.add_argument("--out", default="runs/detect", help="output folder (default: runs/detect)")
    p.add_argument("--force", action="store_true", help="replace OUT/<name>.txt and OUT/<name>.png if they exist")
    p.add_argument("--min-score", type=float, default=0.3,
                   help="draw detections scoring at least this (all are written to the .txt; default 0.3)")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default=None,
                   help="numeric precision of the network (default: the checkpoint's train.precision; fp32 where "
                        "the device has no fast path for it)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="model.KEY=VALUE",
                   help="change an inference-only setting of the checkpoint, e.g. model.stereo_align=true "
                        "(the stereo depth alignment); repeatable")
    p.set_defaults(func=run)


def _check_out(out: Path, name: str, force: bool) -> None:
    """Fail before any slow work when the results of ``name`` are already in ``out``."""
    from ..errors import TLNetError

    if out.exists() and not out.is_dir():
        raise TLNetError("--out is a file, not a folder", out)
    if force:
        return
    taken = [f"{name}{ext}" for ext in (".txt", ".png") if (out / f"{name}{ext}").exists()]
    if taken:
        raise TLNetError(f"already holds {' and '.join(taken)}; pass --force to replace "
                         f"{'them' if len(taken) > 1 else 'it'} or choose another --out", out)


def run(args) -> int:
    out = Path(args.out)
    name = Path(args.left).stem
    # before importing torch and loading the model: a refusal costs nothing and writes nothing
    _check_out(out, name, args.force)
    from ..config import check_inference_overrides

    check_inference_overrides(args.overrides)

    from ..data.dataset import Frame
    from ..data.kitti import Objects, load_image, read_calib, read_plane, write_labels
    from ..errors import TLNetError
    from ..geometry import DEFAULT_PLANE
    from ..inference import load_model, predict_frame
    from ..viz import save_detection_figure

    ckpt = args.checkpoint
    if ckpt is None:
        ckpt = next((c for c in DEMO_CHECKPOINTS if Path(c).is_file()), None)
        if ckpt is None:
            raise TLNetError("no --checkpoint given and no demo model found; run `tlnet demo` first "
                             "(it trains one in a few minutes) or pass --checkpoint RUN/final.pt")
    overrides = list(args.overrides) + ([f"train.precision={args.precision}"] if args.precision else [])
    model, cfg = load_model(ckpt, args.device, overrides)
    calib = read_calib(args.calib)
    left = load_image(args.left)
    right = P3 = None
    if model.stereo:
        if not args.right:
            raise TLNetError("this is a stereo checkpoint: pass --right (or use a mono checkpoint)", ckpt)
        P3 = calib.P3
        right = load_image(args.right)
        if right.shape != left.shape:
            raise TLNetError(f"right image is {right.shape[1]}x{right.shape[0]} but left is "
                             f"{left.shape[1]}x{left.shape[0]}", args.right)
    plane = read_plane(args.plane) if args.plane else DEFAULT_PLANE.copy()
    frame = Frame(name, left, right, calib.P2, P3, Objects(), plane)
    objects = predict_frame(model, frame)
    write_labels(out / f"{name}.txt", objects)
    shown = objects.score >= args.min_score
    save_detection_figure(out / f"{name}.png", left, calib.P2, right, P3, pred=objects.boxes[shown],
                          scores=objects.score[shown],
                          title=f"{name} ({cfg.model.mode} model {ckpt})")
    print(f"{cfg.model.mode} model {ckpt}: {len(objects)} detections -> {out / (name + '.txt')}, {out / (name + '.png')}")
    for name, box, s in zip(objects.types, objects.boxes, objects.score):
        print(f"  {name} score {s:.2f}  x {box[0]:.1f} y {box[1]:.1f} z {box[2]:.1f} m  "
              f"h w l {box[3]:.2f} {box[4]:.2f} {box[5]:.2f}  ry {box[6]:.2f}")
    return 0
