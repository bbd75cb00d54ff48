"""One's own stereo rig: an OpenCV stereo calibration -> KITTI calibration, rectification
maps and a ground plane.

OpenCV's ``cv2.stereoCalibrate`` gives each camera's intrinsics (K1, D1, K2, D2) and the
pose of the second camera in the first one's frame (R, T: x2 = R x1 + T). tlnet, like
KITTI, works in the *rectified* left camera frame: ``cv2.stereoRectify`` rotates both
cameras (R1, R2) so that their image rows align, and gives their new projections, which
become KITTI's P2 (left, P2[0, 3] = 0: the rectified left camera is the reference frame,
so R0_rect is the identity) and P3 (right, P3[0, 3] = -f * baseline). Boxes are then
expressed in the rectified left camera's frame, which is R1 times the raw left camera's.

Reading needs OpenCV (``pip install -e '.[opencv]'``); files as ``cv2.FileStorage``
writes them (YAML, JSON or XML), the matrices named K1, D1, K2, D2, R, T (or OpenCV's
sample names M1, M2) and the image size as ``image_width`` / ``image_height`` or
``image_size`` / ``imageSize`` ([width, height]).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TLNetError

_NAMES = {"K1": ("K1", "M1", "cameraMatrix1"), "D1": ("D1", "distCoeffs1"), "K2": ("K2", "M2", "cameraMatrix2"),
          "D2": ("D2", "distCoeffs2"), "R": ("R",), "T": ("T",)}
MAPS_SUFFIX = "_rectify.npz"  # calib.txt -> calib_rectify.npz beside it


def cv2_module():
    try:
        import cv2
    except ImportError:
        raise TLNetError("this needs OpenCV: pip install -e '.[opencv]' (opencv-python-headless)") from None
    return cv2


@dataclass
class StereoRig:
    """A raw (unrectified) stereo pair as OpenCV calibrates it; ``size`` (width, height)."""
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    size: tuple


@dataclass
class Rectified:
    """``cv2.stereoRectify`` of a rig: KITTI's P2, P3 (3, 4), the rotations R1, R2 (3, 3)
    from each raw camera to its rectified one, and the image size."""
    P2: np.ndarray
    P3: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    size: tuple

    @property
    def baseline(self) -> float:
        return float(-self.P3[0, 3] / self.P3[0, 0])


def _node_array(node):
    if node.isMap():
        m = node.mat()
        return None if m is None else np.asarray(m, dtype=np.float64)
    if node.isSeq():
        return np.array([_node_array(node.at(i)) for i in range(node.size())], dtype=np.float64)
    if node.isReal() or node.isInt():
        return np.float64(node.real())
    return None


def read_opencv_stereo(path) -> StereoRig:
    """The rig of an OpenCV stereo calibration file; one-line errors naming the file for a
    missing or malformed file, a missing matrix (e.g. no T) or a matrix of the wrong size."""
    cv2 = cv2_module()
    path = Path(path)
    if not path.is_file():
        raise TLNetError("calibration file not found" if not path.exists() else "not a file", path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError) as exc:  # OpenCV's parser errors surface as either
        raise TLNetError(f"not a readable OpenCV calibration (YAML, JSON or XML as cv2.FileStorage writes): "
                         f"{(str(exc).strip().splitlines() or [type(exc).__name__])[-1][:120]}", path) from None
    if not ok:
        raise TLNetError("not a readable OpenCV calibration (YAML, JSON or XML as cv2.FileStorage writes)", path)
    try:
        return _read_nodes(fs, path)
    except (cv2.error, ValueError, TypeError, SystemError) as exc:  # a node of another shape or type
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:100]
        raise TLNetError(f"malformed OpenCV calibration ({first})", path) from None
    finally:
        fs.release()


def _read_nodes(fs, path: Path) -> StereoRig:
    """The matrices and the image size of an opened ``cv2.FileStorage``, checked."""
    found = {}
    for key, names in _NAMES.items():
        for name in names:
            node = fs.getNode(name)
            if not node.empty():
                found[key] = _node_array(node)
                break
        if found.get(key) is None:
            raise TLNetError(f"no {key} in the calibration ({' or '.join(names)}): it needs K1, D1, K2, D2, "
                             "R and T (cv2.stereoCalibrate's outputs)", path)
    size = None
    w, h = fs.getNode("image_width"), fs.getNode("image_height")
    if not w.empty() and not h.empty():
        size = (w.real(), h.real())
    else:
        for name in ("image_size", "imageSize", "size"):
            node = fs.getNode(name)
            if not node.empty():
                a = _node_array(node)
                size = tuple(np.ravel(a)) if a is not None else None
                break
    if size is None or len(size) != 2 or not all(math.isfinite(v) and v >= 1 and v == int(v) for v in size):
        raise TLNetError("no image size (image_width and image_height, or image_size: [width, height])", path)
    shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3), "T": (3,)}
    for key, shape in shapes.items():
        a = found[key]
        if a.size != int(np.prod(shape)):
            raise TLNetError(f"{key} has {a.size} values, needs {int(np.prod(shape))}", path)
        found[key] = a.reshape(shape)
    for key in ("D1", "D2"):
        a = found[key].ravel()
        if a.size not in (4, 5, 8, 12, 14):
            raise TLNetError(f"{key} has {a.size} distortion coefficients (OpenCV takes 4, 5, 8, 12 or 14)", path)
        found[key] = a
    if not all(np.isfinite(v).all() for v in found.values()):
        raise TLNetError("the calibration has NaN or infinite values", path)
    if abs(np.linalg.det(found["R"]) - 1) > 1e-3:
        raise TLNetError("R is not a rotation (its determinant is not 1)", path)
    baseline = float(np.linalg.norm(found["T"]))
    if not 0.01 <= baseline <= 5.0:
        raise TLNetError(f"the baseline |T| is {baseline:g}: tlnet needs metres, from 0.01 to 5 (a calibration in "
                         "millimetres: divide T by 1000)", path)
    return StereoRig(size=(int(size[0]), int(size[1])), **found)


def rectify(rig: StereoRig, alpha: float = 0.0) -> Rectified:
    """``cv2.stereoRectify`` with zero disparity at infinity; ``alpha`` as OpenCV's (0: only
    valid pixels, 1: every raw pixel kept)."""
    cv2 = cv2_module()
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.size, rig.R, rig.T.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=float(alpha))
    if abs(P2[1, 3]) > 1e-6 * max(1.0, abs(P2[0, 3])):
        raise TLNetError("the cameras are stacked vertically; tlnet needs a left/right (horizontal) pair")
    if P2[0, 3] >= 0:
        raise TLNetError("camera 2 is left of camera 1: pass the left camera as camera 1 (K1, D1)")
    return Rectified(P2=np.asarray(P1, np.float64), P3=np.asarray(P2, np.float64), R1=np.asarray(R1, np.float64),
                     R2=np.asarray(R2, np.float64), size=tuple(rig.size))


def rectify_maps(rig: StereoRig, rect: Rectified) -> dict:
    """``cv2.initUndistortRectifyMap`` of both cameras: {"left_x", "left_y", "right_x",
    "right_y"}, each (H, W) float32: the raw pixel every rectified pixel reads."""
    cv2 = cv2_module()
    out = {}
    for side, K, D, R, P in (("left", rig.K1, rig.D1, rect.R1, rect.P2), ("right", rig.K2, rig.D2, rect.R2, rect.P3)):
        mx, my = cv2.initUndistortRectifyMap(K, D, R, P[:, :3], rig.size, cv2.CV_32FC1)
        out[f"{side}_x"], out[f"{side}_y"] = mx, my
    return out


def remap_pair(left: np.ndarray, right: np.ndarray, maps: dict) -> tuple:
    """Rectified (H, W, 3) uint8 images of a raw pair (``cv2.remap``, bilinear); a pair of
    another size than the calibration's is refused."""
    cv2 = cv2_module()
    want = maps["left_x"].shape
    for img in (left, right):
        if img.shape[:2] != want:
            raise TLNetError(f"a raw image is {img.shape[1]}x{img.shape[0]} but the stereo calibration is for "
                             f"{want[1]}x{want[0]}")
    return tuple(cv2.remap(img, maps[f"{side}_x"], maps[f"{side}_y"], cv2.INTER_LINEAR)
                 for img, side in ((left, "left"), (right, "right")))


def ground_plane(camera_height: float, pitch_deg: float = 0.0) -> np.ndarray:
    """(a, b, c, d) of the road for a camera ``camera_height`` metres above it, pitched down
    by ``pitch_deg`` degrees: a x + b y + c z + d = 0 in the camera frame (x right, y down,
    z forward), the normal pointing up (b < 0), as KITTI's planes files."""
    if not (math.isfinite(camera_height) and camera_height > 0):
        raise TLNetError(f"--camera-height must be a positive number of metres, got {camera_height}")
    if not (math.isfinite(pitch_deg) and abs(pitch_deg) < 45):
        raise TLNetError(f"--pitch must be within +-45 degrees, got {pitch_deg}")
    t = math.radians(pitch_deg)
    # the world's up vector seen from a camera looking down by t
    return np.array([0.0, -math.cos(t), -math.sin(t), float(camera_height)])


def maps_path(calib_path) -> Path:
    p = Path(calib_path)
    return p.with_name(p.stem + MAPS_SUFFIX)


def read_rig_size(calib_path):
    """(width, height) recorded beside a calib.txt by ``tlnet calib`` (its rectification
    maps' file), or None."""
    p = maps_path(calib_path)
    if not p.is_file():
        return None
    try:
        with np.load(p) as z:
            return tuple(int(v) for v in z["size"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        raise TLNetError("unreadable rectification maps (written by tlnet calib?)", p) from None


__all__ = ["MAPS_SUFFIX", "Rectified", "StereoRig", "ground_plane", "maps_path", "read_opencv_stereo",
           "read_rig_size", "rectify", "rectify_maps", "remap_pair"]
