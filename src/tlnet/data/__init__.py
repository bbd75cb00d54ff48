"""Data: KITTI-format files and datasets (real KITTI and synthetic scenes).

``Frame`` and ``KittiDataset`` load lazily (on first access): the evaluator and the
label / calibration I/O in :mod:`tlnet.data.kitti` must be importable without the
dataset code (image decoding, and whatever the dataset grows to need).
"""

from .kitti import Calib, Objects, read_calib, read_labels, read_plane, read_split, write_labels

__all__ = ["Calib", "Frame", "KittiDataset", "Objects", "read_calib", "read_labels", "read_plane",
           "read_split", "write_labels"]

_LAZY = {"Frame": ".dataset", "KittiDataset": ".dataset"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
