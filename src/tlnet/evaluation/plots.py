"""Recall-precision curves of an evaluation: CSV (raw 41-point curves) and PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import atomic_path, atomic_write_text
from .kitti import DIFFICULTIES, N_SAMPLE_PTS
from .table import _TITLES, _group_title, _sorted_keys

_FIELDS = ("precision", "precision_raw", "recall", "score", "tp", "fp", "fn")


def _curve_sets(curves: dict):
    """(cls, metric, key, per-difficulty dict, field) for every curve, AOS split out of bbox."""
    for cls, per_metric in curves.items():
        for metric, per_key in per_metric.items():
            for key, per_diff in per_key.items():
                yield cls, metric, key, per_diff
                if metric == "bbox" and "aos" in per_diff[DIFFICULTIES[0]]:
                    yield cls, "aos", key, per_diff


def write_curve_csvs(curves: dict, out_dir) -> list[Path]:
    """One CSV per class, metric and threshold: ``<cls>_<metric>_<thr>.csv``.

    Columns: ``k`` (0..40), ``recall_grid`` (k/40, the recall the AP samples), then
    per difficulty the interpolated ``precision`` (or ``aos``), ``precision_raw``,
    the actual ``recall``, the score ``threshold`` and ``tp``/``fp``/``fn`` at it
    (empty past the last threshold).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for cls, metric, key, per_diff in _curve_sets(curves):
        fields = ("aos",) + _FIELDS[2:] if metric == "aos" else _FIELDS
        header = ["k", "recall_grid"] + [f"{d}_{'threshold' if f == 'score' else f}"
                                         for d in DIFFICULTIES for f in fields]
        rows = [",".join(header)]
        for k in range(N_SAMPLE_PTS):
            vals = [str(k), f"{k / (N_SAMPLE_PTS - 1):.3f}"]
            for d in DIFFICULTIES:
                for f in fields:
                    v = per_diff[d][f][k]
                    vals.append("" if np.isnan(v) else (f"{v:.0f}" if f in ("tp", "fp", "fn") else f"{v:.6f}"))
            rows.append(",".join(vals))
        path = out_dir / f"{cls.lower()}_{metric}_{key}.csv"
        atomic_write_text(path, "\n".join(rows) + "\n")
        written.append(path)
    return written


def write_curve_plots(curves: dict, out_dir) -> list[Path]:
    """One PNG per class and metric (``<cls>_<metric>.png``), one panel per threshold,
    one line per difficulty: the interpolated precision (orientation similarity for
    AOS) on the 41-point recall grid, i.e. exactly the curve the AP averages."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    grouped = {}
    for cls, metric, key, per_diff in _curve_sets(curves):
        grouped.setdefault((cls, metric), {})[key] = per_diff
    grid = np.arange(N_SAMPLE_PTS) / (N_SAMPLE_PTS - 1)
    written = []
    for (cls, metric), per_key in grouped.items():
        keys = _sorted_keys(metric, per_key.keys())
        fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.6), squeeze=False)
        field = "aos" if metric == "aos" else "precision"
        for ax, key in zip(axes[0], keys):
            for d in DIFFICULTIES:
                ax.plot(grid, per_key[key][d][field], label=d.capitalize(), lw=2)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("Recall")
            ax.set_ylabel("Orientation similarity" if metric == "aos" else "Precision")
            ax.set_title(f"{cls} {_TITLES[metric]} ({_group_title(metric, key)})")
            ax.grid(alpha=0.3)
            ax.legend(loc="lower left")
        fig.tight_layout()
        path = out_dir / f"{cls.lower()}_{metric}.png"
        try:
            with atomic_path(path) as tmp:
                fig.savefig(tmp, format="png", dpi=100)
        finally:
            plt.close(fig)
        written.append(path)
    return written
