"""Detection over sequences: folders of pairs, a KITTI raw drive, or two videos -> one KITTI
result file per frame and an MP4 of the boxes and the bird's-eye view.

Sources, each a list (or stream) of (name, left, right) frames, right None for mono:

* two folders, pairs matched by file name (``000012.png`` in both);
* a KITTI raw drive folder (e.g. ``2011_09_26/2011_09_26_drive_0001_sync``: ``image_02/data`` and
  ``image_03/data``; its calibration is ``DATE/calib_cam_to_cam.txt``, one level up);
* two video files, frame i of one with frame i of the other (names 000000, 000001, ...).

Everything that can be checked is checked before the first detection (matched names, equal
sizes, outputs not already there), so a refusal writes nothing. Result files are written
atomically frame by frame; the MP4 goes to a temporary file renamed at the end.
Videos are read and written with imageio-ffmpeg (``pip install -e '.[video]'``).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np

from .errors import TLNetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm")
VIDEO_NAME = "detections.mp4"


def _natural(name: str) -> list:
    """Sort key that orders frame2 before frame10."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", name) if t]


def _images(folder: Path) -> dict:
    if not folder.is_dir():
        raise TLNetError("image folder not found" if not folder.exists() else "not a folder", folder)
    found = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    return {p.stem: p for p in sorted(found, key=lambda p: _natural(p.stem))}


def _size(path: Path) -> tuple:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError):
        raise TLNetError("not a readable image", path) from None


def folder_pairs(left_dir, right_dir=None) -> list:
    """[(name, left path, right path or None)] of two folders, matched by file name (the
    stem); a name in one folder only, an empty folder or a pair of unequal sizes is refused
    (one line naming it)."""
    left = _images(Path(left_dir))
    if not left:
        raise TLNetError(f"no images ({', '.join(IMAGE_SUFFIXES)})", left_dir)
    # each header is read once: every left image the first one's size (the video has one), and
    # every right image its left one's
    first = None
    for path in left.values():
        size = _size(path)
        first = first or size
        if size != first:
            raise TLNetError(f"is {size[0]}x{size[1]} but the sequence's first image is {first[0]}x{first[1]}",
                             path)
    if right_dir is None:
        return [(name, path, None) for name, path in left.items()]
    right = _images(Path(right_dir))
    only_left, only_right = sorted(set(left) - set(right)), sorted(set(right) - set(left))
    if only_left or only_right:
        side, names, folder = ("left", only_left, right_dir) if only_left else ("right", only_right, left_dir)
        raise TLNetError(f"{len(names)} {side} image{'s' if len(names) > 1 else ''} without a partner of the same "
                         f"name here (e.g. {names[0]})", folder)
    pairs = [(name, left[name], right[name]) for name in left]
    for name, lp, rp in pairs:
        rw, rh = _size(rp)
        if (rw, rh) != first:
            raise TLNetError(f"is {rw}x{rh} but its left image is {first[0]}x{first[1]}", rp)
    return pairs


def drive_pairs(drive) -> tuple:
    """(pairs as :func:`folder_pairs`, the drive's calib_cam_to_cam.txt or None) of a KITTI
    raw drive folder."""
    drive = Path(drive)
    left, right = drive / "image_02" / "data", drive / "image_03" / "data"
    if not left.is_dir():
        raise TLNetError("not a KITTI raw drive folder (no image_02/data)", drive)
    calib = drive.parent / "calib_cam_to_cam.txt"
    return folder_pairs(left, right if right.is_dir() else None), (calib if calib.is_file() else None)


def _video_module():
    try:
        import imageio_ffmpeg
    except ImportError:
        raise TLNetError("videos need imageio-ffmpeg: pip install -e '.[video]'") from None
    return imageio_ffmpeg


def video_info(path) -> tuple:
    """((width, height), frame count) of a video file."""
    iio = _video_module()
    path = Path(path)
    if not path.is_file():
        raise TLNetError("video not found" if not path.exists() else "not a file", path)
    try:
        reader = iio.read_frames(str(path))
        meta = reader.__next__()
        reader.close()
        frames, _ = iio.count_frames_and_secs(str(path))
    except (OSError, RuntimeError, StopIteration) as exc:
        raise TLNetError(f"not a readable video ({str(exc).strip().splitlines()[0][:100] if str(exc) else ''})",
                         path) from None
    return tuple(meta["size"]), int(frames)


def video_frames(left_video, right_video=None):
    """Yield (name, left (H, W, 3) uint8, right or None), frame by frame, of one or two
    videos (sizes checked by :func:`video_info` first)."""
    iio = _video_module()
    readers = [iio.read_frames(str(p)) for p in (left_video, right_video) if p is not None]
    sizes = [tuple(r.__next__()["size"]) for r in readers]
    try:
        for i, raw in enumerate(zip(*readers)):
            imgs = [np.frombuffer(b, np.uint8).reshape(s[1], s[0], 3) for b, s in zip(raw, sizes)]
            yield f"{i:06d}", imgs[0], (imgs[1] if len(imgs) > 1 else None)
    finally:
        for r in readers:
            r.close()


class VideoWriter:
    """An MP4 (H.264, yuv420p) written to a temporary file beside ``path`` and moved into place
    by :meth:`close`; :meth:`abort` leaves nothing."""

    def __init__(self, path, fps: float = 10.0):
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.stem}.partial.mp4")
        self.fps = fps
        self.gen = None
        self.shape = None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        if self.gen is not None and frame.shape != self.shape:
            raise TLNetError(f"a video frame of {frame.shape[1]}x{frame.shape[0]} after frames of "
                             f"{self.shape[1]}x{self.shape[0]}", self.path)
        if self.gen is None:
            self.shape = frame.shape
            iio = _video_module()
            h, w = frame.shape[:2]
            self.gen = iio.write_frames(str(self.tmp), (w, h), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p",
                                        macro_block_size=1, quality=7, ffmpeg_log_level="error")
            self.gen.send(None)
        self.gen.send(np.ascontiguousarray(frame))
        self.frames += 1

    def close(self) -> None:
        if self.gen is not None:
            self.gen.close()
            os.replace(self.tmp, self.path)

    def abort(self) -> None:
        if self.gen is not None:
            try:
                self.gen.close()
            finally:
                self.tmp.unlink(missing_ok=True)


def detect_sequence(model, frames, total: int, P2, P3, plane, out, video: bool = True, maps=None,
                    progress: bool = True, fps: float = 10.0, min_score: float = 0.3) -> dict:
    """Run ``model`` (torch or ONNX) on every (name, left, right) of ``frames``: OUT/<name>.txt
    for each and, with ``video``, OUT/detections.mp4 (one frame a pair). ``maps``: the
    rectification maps of :func:`tlnet.data.rig.rectify_maps` for raw pairs. Left/right may
    be paths (read here) or arrays. The MP4 draws the detections scoring at least
    ``min_score``; every detection is written. Returns {"frames", "detections", "seconds", "fps"}."""
    from tqdm import tqdm

    from .data.dataset import Frame
    from .data.kitti import Objects, load_image, write_labels
    from .data.rig import remap_pair
    from .inference import predict_frame
    from .viz import detection_frame

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer = VideoWriter(out / VIDEO_NAME, fps) if video else None
    n_det = 0
    t0 = time.perf_counter()
    n = 0
    try:
        for name, left, right in tqdm(frames, total=total, desc="detect", unit="pair", disable=not progress,
                                      dynamic_ncols=True):
            left = load_image(left) if isinstance(left, (str, Path)) else left
            if model.stereo:
                right = load_image(right) if isinstance(right, (str, Path)) else right
                if right.shape != left.shape:
                    raise TLNetError(f"frame {name}: the right image is {right.shape[1]}x{right.shape[0]} but the "
                                     f"left is {left.shape[1]}x{left.shape[0]}")
            if maps is not None:
                left, right = remap_pair(left, right if right is not None else left, maps)
            objects = predict_frame(model, Frame(name, left, right if model.stereo else None, P2,
                                                 P3 if model.stereo else None, Objects(), plane))
            write_labels(out / f"{name}.txt", objects)
            n_det += len(objects)
            n += 1
            if writer is not None:
                shown = objects.score >= min_score
                writer.write(detection_frame(left, P2, objects.boxes[shown], objects.score[shown],
                                             title=f"{name}: {int(shown.sum())} boxes"))
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    seconds = time.perf_counter() - t0
    return {"frames": n, "detections": n_det, "seconds": seconds, "fps": n / max(seconds, 1e-9)}


__all__ = ["VIDEO_NAME", "VideoWriter", "detect_sequence", "drive_pairs", "folder_pairs", "video_frames",
           "video_info"]
