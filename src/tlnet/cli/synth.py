"""``tlnet synth``: write a synthetic stereo dataset in the KITTI object layout."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "synth", help="generate synthetic stereo street scenes in the KITTI object layout",
        description="Ray-traces street scenes (road, buildings, cars, vans, pedestrians, cyclists, clutter) from "
                    "two KITTI-like rectified cameras and writes ROOT/training/{image_2,image_3,calib,label_2,planes}, "
                    "ROOT/ImageSets/{train,val,trainval}.txt, ROOT/stats.json and ROOT/contact_sheet.png. "
                    "Frame i depends only on (seed, i): re-runs are byte-identical for any --workers.")
    p.add_argument("--out", required=True, help="dataset root to create (must be empty unless --force)")
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--val-fraction", type=float, default=0.5,
                   help="fraction of frames (the last ones) in val.txt (default 0.5)")
    p.add_argument("--width", type=int, default=None, help="image width (default 1242, KITTI)")
    p.add_argument("--height", type=int, default=None, help="image height (default 375, KITTI)")
    p.add_argument("--road-grade", type=float, default=None,
                   help="std of the grade change where the road bends ahead (rise per metre; default 0.0035, "
                        "measured on KITTI): the planes file stays the near road, as KITTI's, so ground contact "
                        "does not give exact depth; 0: flat roads")
    p.add_argument("--plane-error", type=float, default=None,
                   help="std of the height error of the written planes (metres; default 0.095, measured on KITTI's "
                        "planes against its boxes); 0 (with --plane-tilt-error 0): exact planes")
    p.add_argument("--plane-tilt-error", type=float, default=0.0,
                   help="std of the pitch and roll error of the written planes (degrees, default 0)")
    p.add_argument("--baseline", type=float, default=None,
                   help="stereo baseline in metres (default KITTI's 0.5327): moves the right camera only, so left "
                        "images and labels stay the same; 1.6 gives the disparities of a 1248-px-wide image at a "
                        "416-px input")
    p.add_argument("--count", action="append", default=[], metavar="TYPE=MEAN",
                   help="mean objects of TYPE per frame (Poisson), replacing its KITTI-like default (Car 5, Van 0.4, "
                        "Pedestrian 0.7, Cyclist 0.3, Misc 0.4); repeatable, e.g. --count Pedestrian=2.1 "
                        "--count Cyclist=0.9 for more small-class examples")
    p.add_argument("--calib", default=None,
                   help="render through this rectified rig instead of KITTI's cameras: a KITTI calib file (P2, "
                        "P3), e.g. from tlnet calib; the image size comes from the rig's maps beside it "
                        "(tlnet calib writes them) unless --width and --height are given")
    p.add_argument("--camera-height", type=float, default=None, metavar="H",
                   help="with --calib: the rig's camera height above the road (metres, default KITTI's 1.65)")
    p.add_argument("--scenes", choices=("v1", "v2"), default="v1",
                   help="scene style: v1 (default, the original scenes, unchanged) or v2 (streets as in KITTI: "
                        "cars parked in rows along the kerbs, near and border-cut cars, unlabelled occluders "
                        "(poles, trees, hedges, fences), varied car bodies and paints, bright skies, hard shadows "
                        "and a camera with exposure clipping, a response curve, blur and sensor noise)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--force", action="store_true",
                   help="overwrite a non-empty --out (removes only files this command writes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def parse_counts(items) -> dict:
    """``--count TYPE=MEAN`` values -> {type: mean string} (the generator checks them)."""
    from ..errors import TLNetError

    out = {}
    for item in items:
        typ, sep, mean = item.partition("=")
        if not sep or not typ.strip():
            raise TLNetError(f"--count takes TYPE=MEAN (e.g. Pedestrian=2.1), got {item!r}")
        out[typ.strip()] = mean.strip()
    return out


def run(args) -> int:
    from ..data.synth import format_stats, generate_dataset
    from ..data.synth.camera import KITTI_BASELINE
    from ..data.synth.scene import KITTI_PLANE_ERROR, KITTI_ROAD_GRADE

    from ..errors import TLNetError

    counts = parse_counts(args.count)
    rig = None
    width, height = args.width, args.height
    if args.calib:
        from ..data.kitti import read_calib
        from ..data.rig import read_rig_size

        calib = read_calib(args.calib)
        if args.baseline is not None:
            raise TLNetError("--calib gives the rig's own baseline: leave out --baseline")
        if width is None or height is None:
            size = read_rig_size(args.calib)
            if size is None:
                raise TLNetError("no image size for this rig: pass --width and --height (tlnet calib records it "
                                 "beside the calib file it writes)", args.calib)
            width, height = (size[0] if width is None else width), (size[1] if height is None else height)
        rig = {"P2": calib.P2, "P3": calib.P3, "camera_height": 1.65 if args.camera_height is None
               else args.camera_height}
    elif args.camera_height is not None:
        raise TLNetError("--camera-height goes with --calib (the rig it belongs to)")
    width = 1242 if width is None else width
    height = 375 if height is None else height
    stats = generate_dataset(args.out, args.frames, seed=args.seed, val_fraction=args.val_fraction,
                             width=width, height=height, workers=args.workers, force=args.force,
                             progress=not args.no_progress,
                             road_grade=KITTI_ROAD_GRADE if args.road_grade is None else args.road_grade,
                             baseline=KITTI_BASELINE if args.baseline is None else args.baseline,
                             plane_error=KITTI_PLANE_ERROR if args.plane_error is None else args.plane_error,
                             plane_tilt_error=args.plane_tilt_error, counts=counts, rig=rig, scenes=args.scenes)
    print(format_stats(stats))
    print(f"wrote {args.out} (stats.json, contact_sheet.png)")
    return 0
