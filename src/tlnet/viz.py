"""Pictures: 3D boxes drawn on the stereo images, a bird's-eye view, the coherence figure.

All functions write PNG files with matplotlib's Agg backend (no display needed).
Ground truth is drawn in green, predictions in orange (the paper's colours).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .geometry import bev_corners, box3d_corners, project_points
from .geometry.camera import BOX_EDGES, NEAR_Z

GT_COLOUR = "#2ca02c"
PRED_COLOUR = "#ff7f0e"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def box_edges_2d(boxes: np.ndarray, P: np.ndarray) -> list:
    """Projected edge segments of 3D boxes: a list of ((u0, v0), (u1, v1)), near-plane clipped."""
    segs = []
    for corners in box3d_corners(boxes):
        for a, b in BOX_EDGES:
            p, q = corners[a].copy(), corners[b].copy()
            if p[2] < NEAR_Z and q[2] < NEAR_Z:
                continue
            if p[2] < NEAR_Z or q[2] < NEAR_Z:  # cut the edge where it crosses the near plane
                t = (NEAR_Z - p[2]) / (q[2] - p[2])
                cut = p + t * (q - p)
                p, q = (cut, q) if p[2] < NEAR_Z else (p, cut)
            uv = project_points(np.stack([p, q]), P)
            segs.append((tuple(uv[0]), tuple(uv[1])))
    return segs


def draw_boxes(ax, image: np.ndarray, P: np.ndarray, gt=None, pred=None, scores=None, title: str = "") -> None:
    """Show ``image`` on ``ax`` with ground-truth and predicted 3D boxes projected by P."""
    ax.imshow(image)
    for boxes, colour in ((gt, GT_COLOUR), (pred, PRED_COLOUR)):
        if boxes is None or len(boxes) == 0:
            continue
        for (u0, v0), (u1, v1) in box_edges_2d(np.asarray(boxes), P):
            ax.plot([u0, u1], [v0, v1], color=colour, linewidth=1.0)
    if pred is not None and scores is not None:
        for box, s in zip(np.asarray(pred), scores):
            uv = project_points(box[None, :3] - [[0, box[3], 0]], P)[0]
            # a label outside the image would stretch the figure layout around it
            if np.isfinite(uv).all() and 0 <= uv[0] < image.shape[1] and 0 <= uv[1] < image.shape[0]:
                ax.text(uv[0], uv[1] - 2, f"{s:.2f}", color=PRED_COLOUR, fontsize=6, clip_on=True)
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)


def draw_bev(ax, P2: np.ndarray, image_width: int, gt=None, pred=None, max_depth: float = 70.0) -> None:
    """Bird's-eye view (x right, z up the page) with box footprints and the camera frustum."""
    f, cx = P2[0, 0], P2[0, 2]
    half = max(abs(0 - cx), abs(image_width - cx)) / f * max_depth
    for u in (0, image_width):
        ax.plot([0, (u - cx) / f * max_depth], [0, max_depth], color="0.6", linewidth=0.8, linestyle="--")
    for boxes, colour in ((gt, GT_COLOUR), (pred, PRED_COLOUR)):
        if boxes is None or len(boxes) == 0:
            continue
        for fp in bev_corners(np.asarray(boxes)):
            loop = np.vstack([fp, fp[:1]])
            ax.plot(loop[:, 0], loop[:, 1], color=colour, linewidth=1.0)
            front = fp[:2].mean(axis=0)  # corners 0, 1 are the front face
            ax.plot([fp.mean(axis=0)[0], front[0]], [fp.mean(axis=0)[1], front[1]], color=colour, linewidth=1.0)
    ax.set_xlim(-min(half, 40), min(half, 40))
    ax.set_ylim(0, max_depth)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, linewidth=0.3)


def save_detection_figure(path, left, P2, right=None, P3=None, gt=None, pred=None, scores=None, title="") -> Path:
    """Left (and right) image with boxes, plus the bird's-eye view, as one PNG."""
    plt = _plt()
    rows = 2 if right is not None else 1
    fig = plt.figure(figsize=(14, 3.2 * rows + 0.5))
    grid = fig.add_gridspec(rows, 2, width_ratios=[4, 1])
    draw_boxes(fig.add_subplot(grid[0, 0]), left, P2, gt, pred, scores, title=f"{title} left".strip())
    if right is not None:
        draw_boxes(fig.add_subplot(grid[1, 0]), right, P3, gt, pred, None, title="right")
    draw_bev(fig.add_subplot(grid[:, 1]), P2, left.shape[1], gt, pred)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # creates the folder
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return path


def save_coherence_figure(path, model, inp, channels: int = 6) -> dict:
    """The paper's channel figure for the best proposal of a stereo frame.

    Crops the refinement RoI of the highest-scoring detection (or proposal) from the
    left and right feature maps, and shows a few channels (top row left, bottom row
    right) with their coherence score s_i: the highest, the lowest and some between.
    Returns the scores of all channels and the box used.
    """
    import torch
    from .model.coherence import coherence_scores

    if not model.stereo:
        raise ValueError("the coherence figure needs a stereo model")
    out = model.predict(inp)
    box = out["boxes"][:1] if len(out["boxes"]) else out["proposals"][:1]
    if len(box) == 0:
        raise ValueError("no proposal on this frame")
    with torch.no_grad():
        _, feat, _ = model.features(inp)
        # the crops (on the grid) on which the model measures s_i for refinement: the figure
        # shows the scores the model uses
        left, right = model.roi_crops(feat, box, inp, "refine")
        s = coherence_scores(left, right, model.cfg.coherence)[0].cpu().numpy()
    order = np.argsort(-s)
    active = [c for c in order if left[0, c].abs().sum() > 0]
    pick = np.unique(np.array(active)[np.linspace(0, len(active) - 1, min(channels, len(active))).astype(int)])
    pick = pick[np.argsort(-s[pick])]
    plt = _plt()
    fig, axes = plt.subplots(2, len(pick), figsize=(1.8 * len(pick), 4), squeeze=False)
    for k, c in enumerate(pick):
        for row, crop in enumerate((left, right)):
            ax = axes[row, k]
            ax.imshow(crop[0, c].cpu().numpy(), cmap="viridis")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, k].set_title(f"ch {c}: s={s[c]:.2f}", fontsize=8)
    axes[0, 0].set_ylabel("left", fontsize=8)
    axes[1, 0].set_ylabel("right", fontsize=8)
    fig.suptitle(f"frame {inp.frame_id}: RoI of box at z={box[0, 2]:.1f} m", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # creates the folder
            fig.savefig(tmp, format="png", dpi=120)
    finally:
        plt.close(fig)
    return {"scores": s, "box": box[0], "channels": pick}
