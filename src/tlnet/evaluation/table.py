"""Text tables of evaluation results, laid out like the TLNet paper's tables."""

from __future__ import annotations

from .kitti import DIFFICULTIES

_TITLES = {"bbox": "AP_2D", "aos": "AOS", "bev": "AP_BEV", "3d": "AP_3D", "loc": "AP_LOC"}


def _sorted_keys(metric: str, keys) -> list[str]:
    # the paper orders column groups from the loosest to the strictest criterion
    return sorted(keys, key=lambda k: -float(k) if metric == "loc" else float(k))


def _group_title(metric: str, key: str) -> str:
    return f"<{key}m" if metric == "loc" else f"IoU={key}"


def format_table(result: dict, r40: bool = False) -> str:
    """Per-class tables: one block per metric, column groups per threshold, each with
    Easy / Moderate / Hard (AP in percent).

    Args:
        result: the dict of :func:`tlnet.evaluation.evaluate`.
        r40: show AP|R40 instead of AP|R11 (the 11-point metric of the paper).

    Returns:
        The table text (no trailing newline).
    """
    rule = "R40" if r40 else "R11"
    meta = result.get("meta", {})
    lines = []
    for cls, entry in result.items():
        if cls == "meta":
            continue
        counts = meta.get("classes", {}).get(cls, {})
        n_gt = counts.get("ground_truths", {})
        head = f"{cls}  AP|{rule} (%)"
        if n_gt:
            head += "  valid GT " + " / ".join(f"{n_gt[d]}" for d in DIFFICULTIES) + " (E/M/H)"
        if "detections" in counts:
            head += f", {counts['detections']} detections"
        if meta.get("frames") is not None:
            head += f", {meta['frames']} frames"
        lines.append(head)
        for metric in ("bbox", "aos", "bev", "3d", "loc"):
            if metric not in entry:
                continue
            keys = _sorted_keys(metric, entry[metric].keys())
            cell = 26
            top = f"{_TITLES[metric]:<8}" + "".join(f"| {_group_title(metric, k):<{cell - 2}}" for k in keys)
            sub = f"{'':<8}" + "".join(f"| {'Easy':>7} {'Moderate':>8} {'Hard':>7} " for _ in keys)
            vals = f"{'':<8}" + "".join(
                "| " + " ".join(f"{entry[metric][k][rule][d]:>{w}.2f}" for d, w in zip(DIFFICULTIES, (7, 8, 7))) + " "
                for k in keys)
            lines += ["", top, sub, vals]
        lines.append("")
    if any("loc" in entry for cls, entry in result.items() if cls != "meta"):
        lines.append("AP_LOC: centre distance < threshold (TLNet's metric, not part of the official KITTI devkit).")
    return "\n".join(lines).rstrip("\n")
