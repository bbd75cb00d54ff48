"""KITTI 3D object evaluation: AP_2D, AOS, AP_BEV, AP_3D (R11 and R40) and TLNet's AP_LOC.

In memory (e.g. from the training loop)::

    from tlnet.evaluation import evaluate, format_table
    result = evaluate(gt_objects, det_objects, classes=("Car",))
    print(format_table(result))            # AP|R11; format_table(result, r40=True)
    result["Car"]["3d"]["0.7"]["R40"]["moderate"]

From folders: :func:`evaluate_folders`; command line: ``tlnet eval``. The protocol is
described in ``docs/evaluation.md`` and :mod:`tlnet.evaluation.kitti`.
"""

from .files import evaluate_folders, load_folders, write_json
from .kitti import (
    CLASSES, DEFAULT_THRESHOLDS, DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, NEIGHBOURS,
    evaluate, evaluate_with_curves, in_difficulty, score_thresholds, threshold_key,
)
from .table import format_table

__all__ = [
    "CLASSES", "DEFAULT_THRESHOLDS", "DIFFICULTIES", "MAX_OCCLUSION", "MAX_TRUNCATION", "MIN_HEIGHT", "NEIGHBOURS",
    "evaluate", "evaluate_folders", "evaluate_with_curves", "format_table", "in_difficulty", "load_folders", "score_thresholds",
    "threshold_key", "write_json",
]
