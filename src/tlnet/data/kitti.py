"""KITTI object-benchmark files: labels, calibration, ground planes, splits, images.

Layout under a dataset root (real KITTI or ``tlnet synth`` output)::

    ROOT/
      ImageSets/{train,val,trainval,test}.txt   frame ids, one per line (e.g. 000042)
      training/
        image_2/ID.png    left colour image
        image_3/ID.png    right colour image (stereo only)
        calib/ID.txt      P0..P3, R0_rect, Tr_velo_to_cam, ...
        label_2/ID.txt    objects, 15 fields per line
        planes/ID.txt     ground plane (optional: DEFAULT_PLANE when the folder is absent)

Split files may also sit directly in ROOT (``ROOT/train.txt``), the layout of the
3DOP/AVOD downloads. The standard train1/val1 split (3712/3769 frames) comes from
the 3DOP authors (Chen et al., NIPS 2015); it is distributed with 3DOP, MV3D, AVOD
and most stereo detectors as ``train.txt``/``val.txt``. tlnet never downloads it:
copy those two files into ``ROOT/ImageSets/``.

Every reader raises :class:`tlnet.errors.TLNetError` naming the file (and line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..errors import TLNetError
from ..geometry.plane import normalize_plane

# Types of the KITTI object benchmark; other strings are accepted but warned about nowhere.
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")


@dataclass
class Objects:
    """The objects of one label (or result) file, as parallel arrays.

    Attributes:
        types: list of N type strings ("Car", "DontCare", ...).
        truncated: (N,) float fraction outside the image (-1 for DontCare).
        occluded: (N,) int 0..3 (-1 for DontCare or results).
        alpha: (N,) observation angle, radians (-10 when unknown).
        box2d: (N, 4) ``(x1, y1, x2, y2)`` pixels in the left image.
        boxes: (N, 7) 3D boxes ``(x, y, z, h, w, l, ry)``, see tlnet.geometry.boxes.
        score: (N,) detection scores, or None for ground truth.
    """

    types: list = field(default_factory=list)
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0))
    occluded: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    score: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.types)

    def select(self, mask) -> "Objects":
        """The subset given by a boolean mask or an index array."""
        idx = np.arange(len(self))[np.asarray(mask)] if len(self) else np.zeros(0, dtype=np.int64)
        return Objects(
            types=[self.types[i] for i in idx],
            truncated=self.truncated[idx],
            occluded=self.occluded[idx],
            alpha=self.alpha[idx],
            box2d=self.box2d[idx],
            boxes=self.boxes[idx],
            score=None if self.score is None else self.score[idx],
        )

    def of_type(self, *types: str) -> "Objects":
        """Objects whose type is one of ``types``."""
        return self.select(np.array([t in types for t in self.types], dtype=bool))


@dataclass
class Calib:
    """Calibration of one frame. Matrices are float64 numpy arrays.

    Attributes:
        P: dict "P0".."P3" -> (3, 4) projection matrices of the rectified cameras.
        R0_rect: (3, 3) rectifying rotation (identity when absent).
        Tr_velo_to_cam: (3, 4) LiDAR -> camera 0 transform, or None.
        path: the file it came from.
    """

    P: dict
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray | None
    path: str = ""

    @property
    def P2(self) -> np.ndarray:
        return self.P["P2"]

    @property
    def P3(self) -> np.ndarray:
        if "P3" not in self.P:
            raise TLNetError("no P3 (right camera) in calibration file; stereo needs it", self.path)
        return self.P["P3"]

    @property
    def has_p3(self) -> bool:
        return "P3" in self.P


def _read_text(path) -> list[str]:
    path = Path(path)
    try:
        return path.read_text().splitlines()
    except FileNotFoundError:
        raise TLNetError("file not found", path) from None
    except UnicodeDecodeError:
        raise TLNetError("not a text file", path) from None
    except OSError as exc:
        raise TLNetError(f"cannot read: {exc.strerror}", path) from None


def _floats(tokens, path, line_no, what="number"):
    try:
        vals = [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise TLNetError(f"{bad!r} is not a {what}", path, line_no) from None
    return vals


def _is_float(t) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def read_labels(path, allow_score: bool = True, require_score: bool = False) -> Objects:
    """Read a KITTI label (15 fields) or result (16 fields, score last) file.

    Line layout: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]``.

    Args:
        path: the .txt file.
        allow_score: accept 16-field lines (results, or ground truth with a score column).
        require_score: every line must have 16 fields (result files).

    Returns:
        :class:`Objects`; ``score`` is set when every line had a score column.

    Raises:
        TLNetError: on a missing file, a wrong field count, a non-number, NaN or
        infinity, or a negative size, naming the file and line.
    """
    lines = _read_text(path)
    types, rows, scores = [], [], []
    for k, raw in enumerate(lines, start=1):
        tok = raw.split()
        if not tok:
            continue
        counts = (16,) if require_score else ((15, 16) if allow_score else (15,))
        if len(tok) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise TLNetError(f"expected {want} fields, found {len(tok)}", path, k)
        vals = _floats(tok[1:], path, k)
        if not all(math.isfinite(v) for v in vals):
            raise TLNetError("NaN or infinite value", path, k)
        if tok[0] != "DontCare" and min(vals[7:10]) < 0:
            raise TLNetError(f"negative box size h w l = {vals[7:10]}", path, k)
        types.append(tok[0])
        rows.append(vals[:14])
        if len(tok) == 16:
            scores.append(vals[14])
    arr = np.array(rows, dtype=np.float64).reshape(-1, 14)
    boxes = np.concatenate([arr[:, 10:13], arr[:, 7:10], arr[:, 13:14]], axis=1)
    return Objects(
        types=types,
        truncated=arr[:, 0],
        occluded=arr[:, 1].astype(np.int64),
        alpha=arr[:, 2],
        box2d=arr[:, 3:7],
        boxes=boxes,
        score=np.array(scores) if scores and len(scores) == len(types) else None,
    )


def format_label_line(typ, truncated, occluded, alpha, box2d, box, score=None) -> str:
    """One KITTI label line from a box ``(x, y, z, h, w, l, ry)`` (file order h w l x y z ry)."""
    x, y, z, h, w, l, ry = (float(v) for v in box)
    x1, y1, x2, y2 = (float(v) for v in box2d)
    line = (
        f"{typ} {float(truncated):.2f} {int(occluded)} {float(alpha):.2f} "
        f"{x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {h:.2f} {w:.2f} {l:.2f} "
        f"{x:.2f} {y:.2f} {z:.2f} {ry:.2f}"
    )
    if score is not None:
        line += f" {float(score):.4f}"
    return line


def write_labels(path, objects: Objects) -> None:
    """Write ``objects`` as a KITTI label file (16 fields when ``objects.score`` is set).

    Written atomically (temporary file + rename), so an interrupted run never leaves a
    half-written file. Values are rounded to 2 decimals (score to 4), as KITTI does.
    """
    for name, arr in (("box2d", objects.box2d), ("boxes", objects.boxes), ("alpha", objects.alpha)):
        if len(objects) and not np.isfinite(arr).all():
            raise TLNetError(f"refusing to write non-finite {name}", path)
    if objects.score is not None and len(objects) and not np.isfinite(objects.score).all():
        raise TLNetError("refusing to write non-finite score", path)
    lines = [
        format_label_line(
            objects.types[i], objects.truncated[i], objects.occluded[i], objects.alpha[i],
            objects.box2d[i], objects.boxes[i], None if objects.score is None else objects.score[i],
        )
        for i in range(len(objects))
    ]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


_CALIB_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
                 "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}
_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo",
                  # KITTI raw's calib_cam_to_cam.txt: the rectified projections of cameras 0-3, and
                  # the rotation into rectified camera 0 (its other keys are skipped)
                  "P_rect_00": "P0", "P_rect_01": "P1", "P_rect_02": "P2", "P_rect_03": "P3", "R_rect_00": "R0_rect"}


def read_calib(path) -> Calib:
    """Read a KITTI object calibration file, parsing lines by key (``KEY: v1 v2 ...``).

    Known keys: P0..P3 (12 values), R0_rect (9), Tr_velo_to_cam (12), Tr_imu_to_velo
    (12); unknown keys are ignored. KITTI raw's ``calib_cam_to_cam.txt`` reads too: its
    P_rect_02 / P_rect_03 are P2 / P3 and R_rect_00 is R0_rect. P2 is required; P3 is checked when used
    (:attr:`Calib.P3`), since mono needs only P2.
    """
    mats = {}
    for k, raw in enumerate(_read_text(path), start=1):
        if not raw.strip():
            continue
        if ":" not in raw:
            raise TLNetError(f"expected 'KEY: values', found {raw.strip()[:40]!r}", path, k)
        key, _, rest = raw.partition(":")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        if key not in _CALIB_SHAPES:
            continue
        vals = _floats(rest.split(), path, k)
        shape = _CALIB_SHAPES[key]
        if len(vals) != shape[0] * shape[1]:
            raise TLNetError(f"{key} needs {shape[0] * shape[1]} values, found {len(vals)}", path, k)
        if not all(math.isfinite(v) for v in vals):
            raise TLNetError(f"{key} has NaN or infinite values", path, k)
        mats[key] = np.array(vals, dtype=np.float64).reshape(shape)
    if "P2" not in mats:
        raise TLNetError("no P2 (left colour camera) in calibration file", path)
    P = {key: mats[key] for key in ("P0", "P1", "P2", "P3") if key in mats}
    return Calib(P=P, R0_rect=mats.get("R0_rect", np.eye(3)), Tr_velo_to_cam=mats.get("Tr_velo_to_cam"),
                 path=str(path))


def format_calib(P: dict, R0_rect=None, Tr_velo_to_cam=None, Tr_imu_to_velo=None) -> str:
    """Text of a KITTI calibration file (same keys, order and number format as KITTI)."""
    def row(key, m):
        return f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64).ravel())
    lines = [row(k, P[k]) for k in ("P0", "P1", "P2", "P3")]
    lines.append(row("R0_rect", np.eye(3) if R0_rect is None else R0_rect))
    lines.append(row("Tr_velo_to_cam", np.zeros((3, 4)) if Tr_velo_to_cam is None else Tr_velo_to_cam))
    lines.append(row("Tr_imu_to_velo", np.zeros((3, 4)) if Tr_imu_to_velo is None else Tr_imu_to_velo))
    return "\n".join(lines) + "\n\n"


def read_plane(path) -> np.ndarray:
    """Read an AVOD/3DOP plane file; returns ``(a, b, c, d)`` with a unit normal, b < 0.

    Format: optional header lines (``# Matrix``, ``WIDTH 4``, ``HEIGHT 1``) then one
    line of 4 numbers. For a missing ``planes/`` folder use ``DEFAULT_PLANE``
    (``KittiDataset`` does this); a missing file inside an existing folder is an error.
    """
    lines = _read_text(path)
    for k, raw in enumerate(lines, start=1):
        tok = raw.split()
        if not tok or raw.lstrip().startswith("#") or tok[0] in ("WIDTH", "HEIGHT"):
            continue
        if len(tok) != 4:
            raise TLNetError(f"expected 4 plane coefficients, found {len(tok)} fields", path, k)
        vals = _floats(tok, path, k)
        try:
            return normalize_plane(vals)
        except ValueError as exc:
            raise TLNetError(str(exc), path, k) from None
    raise TLNetError("no plane coefficients found", path)


def format_plane(plane) -> str:
    """Text of a plane file in the AVOD layout."""
    a, b, c, d = (float(v) for v in plane)
    return f"# Matrix\nWIDTH 4\nHEIGHT 1\n{a:.6e} {b:.6e} {c:.6e} {d:.6e}\n"


def read_split(path) -> list[str]:
    """Frame ids of a split file (one id per line; blank lines ignored)."""
    ids = []
    for k, raw in enumerate(_read_text(path), start=1):
        tok = raw.split()
        if not tok:
            continue
        if len(tok) != 1 or not tok[0].isdigit():
            raise TLNetError(f"expected one numeric frame id, found {raw.strip()[:40]!r}", path, k)
        ids.append(tok[0])
    if not ids:
        raise TLNetError("split file lists no frames", path)
    return ids


def load_image(path) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB; corrupt or truncated files raise TLNetError."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise TLNetError("image not found", path)
    try:
        with Image.open(path) as im:
            im.load()  # forces decoding so truncated files fail here, not later
            return np.asarray(im.convert("RGB"))
    except UnidentifiedImageError:
        raise TLNetError("not a readable image (corrupt or unknown format)", path) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise TLNetError(f"corrupt or truncated image ({exc})", path) from None
