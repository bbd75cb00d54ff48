"""``tlnet detect``: one stereo pair (or one left image) + calibration in, 3D boxes out."""

from __future__ import annotations

from pathlib import Path

DEMO_CHECKPOINTS = ("runs/demo/stereo/final.pt", "runs/demo/mono/final.pt")


def register(sub) -> None:
    p = sub.add_parser("detect", help="detect 3D objects on a stereo pair, a sequence of pairs or two videos",
                       description="One pair (--left [--right]): writes OUT/<name>.txt (KITTI result format) and "
                                   "OUT/<name>.png (boxes on the images and a bird's-eye view), <name> being the left "
                                   "image's file name without its suffix. A sequence (--left-dir [--right-dir], "
                                   "--drive or --left-video [--right-video]): OUT/<name>.txt for every pair and "
                                   "OUT/detections.mp4 (boxes and bird's-eye view, one frame a pair). Refuses to "
                                   "replace results without --force.")
    src = p.add_argument_group("input (one of)")
    src.add_argument("--left", help="left (camera 2) image")
    src.add_argument("--right", help="right (camera 3) image; required by stereo checkpoints")
    src.add_argument("--left-dir", help="folder of left images (pairs matched by file name with --right-dir)")
    src.add_argument("--right-dir", help="folder of right images")
    src.add_argument("--drive", help="a KITTI raw drive folder (image_02/data, image_03/data; calibration from "
                                     "../calib_cam_to_cam.txt unless --calib)")
    src.add_argument("--left-video", help="left video file (frame i pairs with the right video's frame i)")
    src.add_argument("--right-video", help="right video file")
    p.add_argument("--calib", help="KITTI calibration file (P2, and P3 for stereo), or KITTI raw's "
                                   "calib_cam_to_cam.txt (P_rect_02, P_rect_03)")
    p.add_argument("--rectify", metavar="OPENCV_FILE",
                   help="raw (unrectified) pairs: rectify them with this OpenCV stereo calibration (as tlnet calib "
                        "reads it) before detection; the rectified cameras replace --calib")
    p.add_argument("--alpha", type=float, default=0.0, help="with --rectify: cv2.stereoRectify's alpha (default 0)")
    p.add_argument("--plane", help="ground-plane file; default: flat road 1.65 m below the camera")
    p.add_argument("--checkpoint", help=f"model (default: the demo's, {DEMO_CHECKPOINTS[0]})")
    add_runtime_arguments(p)
    p.add_argument("--out", default="runs/detect", help="output folder (default: runs/detect)")
    p.add_argument("--force", action="store_true", help="replace results already in OUT")
    p.add_argument("--min-score", type=float, default=0.3,
                   help="draw detections scoring at least this (all are written to the .txt; default 0.3)")
    p.add_argument("--no-video", action="store_true", help="a sequence without the MP4")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the MP4 (default 10, KITTI's)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default=None,
                   help="numeric precision of the network (default: the checkpoint's train.precision; fp32 where "
                        "the device has no fast path for it)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="model.KEY=VALUE",
                   help="change an inference-only setting of the checkpoint, e.g. model.stereo_align=true "
                        "(the stereo depth alignment); repeatable")
    p.set_defaults(func=run)


def add_runtime_arguments(p) -> None:
    p.add_argument("--runtime", choices=("torch", "onnx"), default="torch",
                   help="run the networks in torch (a checkpoint) or in onnxruntime (an export of tlnet export, "
                        "given as --model)")
    p.add_argument("--model", help="with --runtime onnx: the folder tlnet export wrote")


def load_runtime(args, overrides):
    """(model, Config, what it is) for --runtime torch (args.checkpoint) or onnx (args.model)."""
    from ..errors import TLNetError

    if args.runtime == "onnx":
        if not args.model:
            raise TLNetError("--runtime onnx needs --model DIR (the folder tlnet export wrote)")
        if args.checkpoint:
            raise TLNetError("--runtime onnx runs --model; leave out --checkpoint")
        from ..export import load_onnx_model

        model, cfg = load_onnx_model(args.model, overrides)
        return model, cfg, f"ONNX export {args.model}"
    if args.model:
        raise TLNetError("--model is an ONNX export folder: pass --runtime onnx with it")
    from ..inference import load_model

    model, cfg = load_model(args.checkpoint, args.device, overrides)
    return model, cfg, args.checkpoint


def _check_out(out: Path, names: list, force: bool) -> None:
    """Fail before any slow work when results of ``names`` (file names) are already in ``out``."""
    from ..errors import TLNetError

    if out.exists() and not out.is_dir():
        raise TLNetError("--out is a file, not a folder", out)
    if force:
        return
    taken = [n for n in names if (out / n).exists()]
    if taken:
        more = f" and {taken[1]}" if len(taken) == 2 else f" and {len(taken) - 1} more" if len(taken) > 2 else ""
        raise TLNetError(f"already holds {taken[0]}{more}; pass --force to replace "
                         f"{'them' if len(taken) > 1 else 'it'} or choose another --out", out)


def _source(args):
    """(kind, frames, count, calib file found beside the source or None) of the input options."""
    from ..errors import TLNetError
    from ..sequence import drive_pairs, folder_pairs, video_frames, video_info

    given = [k for k in ("left", "left_dir", "drive", "left_video") if getattr(args, k)]
    if len(given) != 1:
        raise TLNetError("give one input: --left (one pair), --left-dir, --drive or --left-video"
                         if not given else f"give one input, not {' and '.join('--' + g.replace('_', '-') for g in given)}")
    right_of = {"left": "right", "left_dir": "right_dir", "left_video": "right_video"}
    for k, r in right_of.items():
        if getattr(args, r) and not getattr(args, k):
            raise TLNetError(f"--{r.replace('_', '-')} goes with --{k.replace('_', '-')}")
    if args.left:
        return "pair", [(Path(args.left).stem, args.left, args.right)], 1, None
    if args.left_dir:
        pairs = folder_pairs(args.left_dir, args.right_dir)
        return "sequence", pairs, len(pairs), None
    if args.drive:
        pairs, calib = drive_pairs(args.drive)
        return "sequence", pairs, len(pairs), calib
    (size, count) = video_info(args.left_video)
    if args.right_video:
        (rsize, rcount) = video_info(args.right_video)
        if rsize != size:
            raise TLNetError(f"is {rsize[0]}x{rsize[1]} but the left video is {size[0]}x{size[1]}", args.right_video)
        count = min(count, rcount)
    return "sequence", video_frames(args.left_video, args.right_video), count, None


def run(args) -> int:
    from ..errors import TLNetError

    out = Path(args.out)
    kind, frames, count, found_calib = _source(args)
    names = [f"{frames[0][0]}.txt", f"{frames[0][0]}.png"] if kind == "pair" else \
        ([f"{name}.txt" for name, _, _ in frames] if isinstance(frames, list) else
         [f"{i:06d}.txt" for i in range(count)]) + \
        ([] if args.no_video else ["detections.mp4"])
    # before importing torch and loading the model: a refusal costs nothing and writes nothing
    _check_out(out, names, args.force)
    from ..config import check_inference_overrides

    check_inference_overrides(args.overrides)

    from ..data.dataset import Frame
    from ..data.kitti import Objects, load_image, read_calib, read_plane, write_labels
    from ..geometry import DEFAULT_PLANE
    from ..inference import predict_frame
    from ..viz import save_detection_figure

    maps = None
    if not args.rectify and args.alpha != 0.0:
        raise TLNetError("--alpha goes with --rectify")
    if not 0.0 <= args.alpha <= 1.0:
        raise TLNetError(f"--alpha must be within [0, 1], got {args.alpha}")
    if args.runtime == "onnx" and args.device not in ("auto", "cpu"):
        raise TLNetError(f"--runtime onnx runs on the CPU; leave out --device {args.device}")
    if args.rectify:
        if args.calib:
            raise TLNetError("--rectify makes the calibration from the OpenCV file: leave out --calib")
        from ..data.rig import read_opencv_stereo, rectify, rectify_maps

        rig = read_opencv_stereo(args.rectify)
        rect = rectify(rig, args.alpha)
        maps, P2, P3 = rectify_maps(rig, rect), rect.P2, rect.P3
    else:
        calib_file = args.calib or found_calib
        if calib_file is None:
            raise TLNetError("pass --calib (a KITTI calib file or KITTI raw's calib_cam_to_cam.txt) or --rectify")
        calib = read_calib(calib_file)
        P2, P3 = calib.P2, None
    plane = read_plane(args.plane) if args.plane else DEFAULT_PLANE.copy()

    if args.checkpoint is None and args.runtime == "torch":
        args.checkpoint = next((c for c in DEMO_CHECKPOINTS if Path(c).is_file()), None)
        if args.checkpoint is None:
            raise TLNetError("no --checkpoint given and no demo model found; run `tlnet demo` first "
                             "(it trains one in a few minutes) or pass --checkpoint RUN/final.pt")
    overrides = list(args.overrides) + ([f"train.precision={args.precision}"] if args.precision else [])
    model, cfg, ckpt = load_runtime(args, overrides)
    if model.stereo:
        has_right = bool(args.right or args.right_video) or (isinstance(frames, list) and kind == "sequence"
                                                            and all(r is not None for _, _, r in frames))
        if not has_right:
            missing = {"pair": "--right"}.get(kind, "--right-video" if args.left_video else
                                              "--right-dir" if args.left_dir else "a drive with image_03/data")
            raise TLNetError(f"this is a stereo model: pass {missing} (or use a mono checkpoint)", ckpt)
        if maps is None:
            P3 = calib.P3  # one line naming the file when it has none

    if kind == "sequence":
        from ..sequence import detect_sequence

        res = detect_sequence(model, frames, count, P2, P3, plane, out, video=not args.no_video, maps=maps,
                              progress=not args.no_progress, fps=args.fps, min_score=args.min_score)
        video = "" if args.no_video else f" and {out / 'detections.mp4'}"
        print(f"{cfg.model.mode} model {ckpt}: {res['frames']} pairs, {res['detections']} detections in "
              f"{res['seconds']:.1f} s ({res['fps']:.2f} pairs/s) -> {out}/<name>.txt{video}")
        return 0

    name, left_path, right_path = frames[0]
    left = load_image(left_path)
    right = None
    if model.stereo:
        right = load_image(right_path)
        if right.shape != left.shape:
            raise TLNetError(f"right image is {right.shape[1]}x{right.shape[0]} but left is "
                             f"{left.shape[1]}x{left.shape[0]}", right_path)
    if maps is not None:
        from ..data.rig import remap_pair

        left, right_r = remap_pair(left, right if right is not None else left, maps)
        right = right_r if right is not None else None
    frame = Frame(name, left, right, P2, P3 if model.stereo else None, Objects(), plane)
    objects = predict_frame(model, frame)
    write_labels(out / f"{name}.txt", objects)
    shown = objects.score >= args.min_score
    save_detection_figure(out / f"{name}.png", left, P2, right, P3 if model.stereo else None,
                          pred=objects.boxes[shown], scores=objects.score[shown],
                          title=f"{name} ({cfg.model.mode} model {ckpt})")
    print(f"{cfg.model.mode} model {ckpt}: {len(objects)} detections -> {out / (name + '.txt')}, {out / (name + '.png')}")
    for typ, box, s in zip(objects.types, objects.boxes, objects.score):
        print(f"  {typ} score {s:.2f}  x {box[0]:.1f} y {box[1]:.1f} z {box[2]:.1f} m  "
              f"h w l {box[3]:.2f} {box[4]:.2f} {box[5]:.2f}  ry {box[6]:.2f}")
    return 0

