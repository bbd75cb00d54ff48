"""Data: KITTI-format files and datasets (real KITTI and synthetic scenes)."""

from .dataset import Frame, KittiDataset
from .kitti import Calib, Objects, read_calib, read_labels, read_plane, read_split, write_labels

__all__ = ["Calib", "Frame", "KittiDataset", "Objects", "read_calib", "read_labels", "read_plane",
           "read_split", "write_labels"]
