"""A KITTI-layout dataset: frame ids of a split -> images, cameras, labels, plane.

The same class reads real KITTI and the output of ``tlnet synth``; nothing downstream
knows which it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TLNetError
from ..geometry.plane import DEFAULT_PLANE
from .kitti import Calib, Objects, load_image, read_calib, read_labels, read_plane, read_split


@dataclass
class Frame:
    """One frame of a dataset.

    Attributes:
        frame_id: e.g. "000042".
        left: (H, W, 3) uint8 RGB left image (image_2).
        right: (H, W, 3) uint8 RGB right image (image_3), or None in mono mode.
        P2: (3, 4) left projection matrix.
        P3: (3, 4) right projection matrix, or None in mono mode.
        labels: ground-truth :class:`Objects` (empty when the split has no labels).
        plane: (4,) ground plane ``(a, b, c, d)``, see tlnet.geometry.plane.
    """

    frame_id: str
    left: np.ndarray
    right: np.ndarray | None
    P2: np.ndarray
    P3: np.ndarray | None
    labels: Objects
    plane: np.ndarray

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the left image."""
        return self.left.shape[1], self.left.shape[0]


def find_split_file(root, split: str) -> Path:
    """Locate ``split`` (a name like "train" or a path to a split file)."""
    root = Path(root)
    cand = Path(split)
    if cand.suffix == ".txt" and cand.is_file():
        return cand
    for p in (root / "ImageSets" / f"{split}.txt", root / f"{split}.txt"):
        if p.is_file():
            return p
    raise TLNetError(f"no split file for '{split}' (looked for ImageSets/{split}.txt and {split}.txt)", root)


class KittiDataset:
    """Frames of one split of a KITTI-layout dataset.

    Args:
        root: dataset root (holding ``training/`` and ``ImageSets/``).
        split: split name ("train", "val", ...), a path to a split file, or a list of
            frame ids.
        stereo: also load ``image_3`` and require P3.
        subset: "training" (labelled) or "testing".
        with_labels: read ``label_2`` (False for unlabelled data).

    Indexing returns a :class:`Frame`. Ids in the split must exist: the constructor
    checks that each frame's left image and calibration file are present (and right
    image in stereo mode), so a broken split fails at once with the missing file.
    """

    def __init__(self, root, split="train", stereo: bool = False, subset: str = "training",
                 with_labels: bool = True):
        self.root = Path(root)
        if not self.root.is_dir():
            raise TLNetError("dataset folder not found", self.root)
        self.base = self.root / subset
        if not self.base.is_dir():
            raise TLNetError(f"no '{subset}' folder in dataset", self.root)
        if isinstance(split, (list, tuple)):
            self.split_file, self.ids = self.root, [str(i) for i in split]
        else:
            self.split_file = find_split_file(self.root, split)
            self.ids = read_split(self.split_file)
        self.stereo = stereo
        self.with_labels = with_labels
        self.planes_dir = self.base / "planes"
        self.use_default_plane = not self.planes_dir.is_dir()
        need = [("image_2", ".png"), ("calib", ".txt")]
        if stereo:
            need.append(("image_3", ".png"))
        if with_labels:
            need.append(("label_2", ".txt"))
        for folder, ext in need:
            d = self.base / folder
            if not d.is_dir():
                raise TLNetError(f"missing folder {folder}/ (needed{' for stereo' if folder == 'image_3' else ''})", self.base)
            present = {p.stem for p in d.iterdir()}
            missing = [i for i in self.ids if i not in present]
            if missing:
                raise TLNetError(
                    f"frame {missing[0]} of the split has no {folder}/{missing[0]}{ext}"
                    + (f" ({len(missing)} frames missing)" if len(missing) > 1 else ""),
                    self.split_file,
                )

    def __len__(self) -> int:
        return len(self.ids)

    def path(self, folder: str, frame_id: str, ext: str = ".txt") -> Path:
        return self.base / folder / f"{frame_id}{ext}"

    def calib(self, frame_id: str) -> Calib:
        return read_calib(self.path("calib", frame_id))

    def labels(self, frame_id: str) -> Objects:
        return read_labels(self.path("label_2", frame_id)) if self.with_labels else Objects()

    def plane(self, frame_id: str) -> np.ndarray:
        if self.use_default_plane:
            return DEFAULT_PLANE.copy()
        return read_plane(self.path("planes", frame_id))

    def __getitem__(self, index: int) -> Frame:
        frame_id = self.ids[index]
        calib = self.calib(frame_id)
        left = load_image(self.path("image_2", frame_id, ".png"))
        right = P3 = None
        if self.stereo:
            P3 = calib.P3
            right = load_image(self.path("image_3", frame_id, ".png"))
            if right.shape != left.shape:
                raise TLNetError(
                    f"right image is {right.shape[1]}x{right.shape[0]} but left is {left.shape[1]}x{left.shape[0]}",
                    self.path("image_3", frame_id, ".png"),
                )
        return Frame(frame_id, left, right, calib.P2, P3, self.labels(frame_id), self.plane(frame_id))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]
