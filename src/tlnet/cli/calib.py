"""``tlnet calib``: one's own stereo rig's OpenCV calibration -> a KITTI calib file."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("calib", help="convert an OpenCV stereo calibration into a KITTI calib file (+ maps, plane)",
                       description="Reads K1, D1, K2, D2, R, T and the image size (cv2.FileStorage YAML/JSON/XML), "
                                   "rectifies with cv2.stereoRectify and writes OUT (KITTI calib: rectified P2 and P3, "
                                   "R0_rect the identity), OUT's stem + _rectify.npz (cv2.initUndistortRectifyMap "
                                   "maps of both cameras, R1, R2, size) and, with --camera-height, OUT's stem + "
                                   "_plane.txt (the road plane in the rectified left camera's frame). Needs "
                                   "pip install -e '.[opencv]'.")
    p.add_argument("--opencv", required=True, metavar="FILE", help="OpenCV stereo calibration (YAML, JSON or XML)")
    p.add_argument("--out", required=True, help="KITTI calib file to write, e.g. calib.txt")
    p.add_argument("--alpha", type=float, default=0.0,
                   help="cv2.stereoRectify's alpha: 0 keeps only valid pixels (default), 1 keeps every raw pixel")
    p.add_argument("--camera-height", type=float, default=None, metavar="H",
                   help="height of the left camera above the road (metres): also write the ground-plane file")
    p.add_argument("--pitch", type=float, default=0.0, metavar="DEG",
                   help="with --camera-height: the rectified camera's pitch down towards the road (degrees, default 0)")
    p.add_argument("--force", action="store_true", help="replace files already there")
    p.set_defaults(func=run)


def outputs(out: Path, plane: bool) -> list:
    from ..data.rig import maps_path

    files = [out, maps_path(out)]
    return files + [out.with_name(out.stem + "_plane.txt")] if plane else files


def run(args) -> int:
    import io

    import numpy as np

    from ..atomic import atomic_path, atomic_write_text
    from ..data.kitti import format_calib, format_plane
    from ..data.rig import ground_plane, read_opencv_stereo, rectify, rectify_maps
    from ..errors import TLNetError

    out = Path(args.out)
    plane = ground_plane(args.camera_height, args.pitch) if args.camera_height is not None else None
    if args.pitch != 0.0 and args.camera_height is None:
        raise TLNetError("--pitch goes with --camera-height (the plane it tilts)")
    if not 0.0 <= args.alpha <= 1.0:
        raise TLNetError(f"--alpha must be within [0, 1], got {args.alpha}")
    files = outputs(out, plane is not None)
    taken = [f for f in files if f.exists()]
    if taken and not args.force:
        raise TLNetError("already exists; pass --force to replace it (and its maps and plane files)", taken[0])
    rig = read_opencv_stereo(args.opencv)
    rect = rectify(rig, args.alpha)
    maps = rectify_maps(rig, rect)
    out.parent.mkdir(parents=True, exist_ok=True)
    # KITTI's layout: P0/P1 (the grey cameras) are the colour ones' here
    P = {"P0": rect.P2, "P1": rect.P3, "P2": rect.P2, "P3": rect.P3}
    buf = io.BytesIO()
    np.savez(buf, R1=rect.R1, R2=rect.R2, P2=rect.P2, P3=rect.P3, size=np.array(rect.size), **maps)
    with atomic_path(files[1]) as tmp:
        Path(tmp).write_bytes(buf.getvalue())
    if plane is not None:
        atomic_write_text(files[2], format_plane(plane))
    atomic_write_text(out, format_calib(P))  # last: the calib file exists only when all is written
    w, h = rect.size
    print(f"{args.opencv}: rectified {w}x{h}, f {rect.P2[0, 0]:.1f} px, baseline {rect.baseline:.4f} m -> "
          + ", ".join(str(f) for f in files))
    return 0
